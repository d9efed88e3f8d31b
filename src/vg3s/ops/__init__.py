"""The kernel layer of vg3s: the five custom ops that the adapters and the occupancy head share.

One module per op, each declaring the op once as an :class:`~vg3s.ops.decl.OpDecl` ``OP`` (its name, the
pure-PyTorch reference, the dtypes of its native kernels, its C entry points and its custom ops: per
direction the schema, the C++ and Triton implementations, the fake for ``torch.compile`` and the autograd
formula), from which :func:`~vg3s.ops.decl.register` makes the ``torch.library`` custom ops (namespace
``vg3s``), and the public function that dispatches:

* :mod:`.splat` (``splat``): Gaussian-to-voxel splatting of one sample;
* :mod:`.deform` (``deformable_sample``): multi-level deformable sampling of (key point, camera) pairs;
* :mod:`.spconv` (``submconv``): sub-manifold sparse convolution over a rulebook;
* :mod:`.fps` (``farthest_point_sampling``): exact farthest point sampling;
* :mod:`.dropout` (``dropout``, ``Dropout``): dropout with a counter-based mask.

:mod:`.dispatch` holds the ``kernels.backend`` setting (:func:`kernel_backend`, :func:`set_kernel_backend`)
and the rule of which implementation runs; :mod:`.cpu` builds and loads the C++ kernels (``csrc/``) and
:mod:`.abi` calls their entry points by parameter name, checked against the declarations;
:mod:`.triton` holds the Triton kernels (an optional dependency, ``pip install vg3s[gpu]``, imported only
when a CUDA op runs); :mod:`.checks` gates the finiteness checks that cost a host synchronisation.
Importing this package imports neither torch nor triton; the names it re-exports (the setting's, and the
op functions whose name is not also their module's) load their module on first use.
"""

from __future__ import annotations

import importlib
from typing import Any

#: values of ``kernels.backend`` (here, torch-free, so the config schema can name them)
BACKENDS = ("auto", "native", "torch")
#: the op modules, each declaring one :class:`~vg3s.ops.decl.OpDecl` ``OP`` (and its C++ source
#: ``csrc/<name>_cpu.cpp``): what :func:`declarations`, the C++ build and the tests iterate
OP_MODULES = ("splat", "deform", "spconv", "fps", "dropout")

_EXPORTS = {
    "deformable_sample": "deform",
    "SamplingLevels": "deform",
    "submconv": "spconv",
    "farthest_point_sampling": "fps",
    "Dropout": "dropout",
    "kernel_backend": "dispatch",
    "set_kernel_backend": "dispatch",
    "get_kernel_backend": "dispatch",
}

__all__ = sorted([*_EXPORTS, "BACKENDS", "OP_MODULES", "declarations"])


def declarations() -> tuple[Any, ...]:
    """Every op's :class:`~vg3s.ops.decl.OpDecl`, in :data:`OP_MODULES` order (importing the op modules)."""
    return tuple(importlib.import_module(f"{__name__}.{name}").OP for name in OP_MODULES)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
