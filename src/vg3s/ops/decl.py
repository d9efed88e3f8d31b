"""One declaration per op: what :mod:`torch.library`, the dispatch, the C ABI binding and the tests read.

An op of :mod:`vg3s.ops` is one :class:`OpDecl` ``OP`` in its module: its name, the pure-PyTorch reference,
the dtypes of its two native kernels (what :func:`vg3s.ops.dispatch.resolve` decides with), the C entry
points of its C++ kernel (:class:`~vg3s.ops.abi.CFunction`) and its custom ops, one :class:`Kernel` per
direction (forward, backward): the schema, written once, with the C++ and the Triton implementation, the
fake and the autograd formula. :func:`register` turns the kernels into ``torch.library`` custom ops
``vg3s::<name>``: the CPU implementation runs the C++ one (or, for ``impl="triton"``, the Triton one under
the interpreter: the tests' path), the CUDA implementation the Triton one. ``vg3s.ops.declarations()``
lists every op's declaration; the tests (``tests/ops``) iterate it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch.library import CustomOpDef

from .abi import CFunction
from .dispatch import triton_module

__all__ = ["Kernel", "OpDecl", "register", "launcher"]

NAMESPACE = "vg3s"


@dataclass(frozen=True)
class Kernel:
    """One custom op ``vg3s::<name>``: a direction of an op.

    Attributes:
        schema: the ``torch.library`` schema without the name; its last argument is ``str impl``
            (``"cpp"`` / ``"triton"``: which implementation the CPU dispatch key runs).
        cpp, triton: the implementations; they take the schema's arguments but ``impl``.
        fake: the output shapes, dtypes and strides (``torch.compile``); it takes every argument (a saved
            state's layout may depend on ``impl``).
        setup, backward: ``register_autograd``'s ``setup_context`` and backward (the backward calls the
            op's backward kernel); ``None`` for a kernel without gradient.
    """

    name: str
    schema: str
    cpp: Callable[..., Any]
    triton: Callable[..., Any]
    fake: Callable[..., Any]
    setup: Callable[..., None] | None = None
    backward: Callable[..., Any] | None = None


@dataclass(frozen=True)
class OpDecl:
    """An op: ``name`` (its module's, ``tests/ops/test_<name>.py``), ``title`` (in messages and in
    :func:`~vg3s.ops.dispatch.resolve`), the reference, the native kernels' dtypes, its C entry points and
    its custom ops (the forward first)."""

    name: str
    title: str
    reference: Callable[..., Any]
    cpp_dtypes: tuple[torch.dtype, ...]
    triton_dtypes: tuple[torch.dtype, ...]
    c_functions: tuple[CFunction, ...]
    kernels: tuple[Kernel, ...]

    def qualname(self, kernel: Kernel) -> str:
        return f"{NAMESPACE}::{kernel.name}"


def launcher(module: str, name: str) -> Callable[..., Any]:
    """``vg3s.ops.triton.<module>.<name>``, imported on the first call (``triton`` is optional)."""

    def run(*args: Any) -> Any:
        return getattr(triton_module(module), name)(*args)

    run.__name__ = f"triton_{module}_{name}"
    return run


def _define(op: OpDecl, k: Kernel) -> CustomOpDef:
    def cpu_kernel(*args: Any) -> Any:
        *inputs, impl = args
        return (k.triton if impl == "triton" else k.cpp)(*inputs)

    def cuda_kernel(*args: Any) -> Any:
        return k.triton(*args[:-1])

    handle = torch.library.custom_op(op.qualname(k), cpu_kernel, mutates_args=(), device_types="cpu",
                                     schema=k.schema)
    handle.register_kernel("cuda")(cuda_kernel)
    handle.register_fake(k.fake)
    if k.backward is not None:
        handle.register_autograd(k.backward, setup_context=k.setup)
    return handle


def register(op: OpDecl) -> tuple[CustomOpDef, ...]:
    """Define the custom ops of ``op`` (in the order of ``op.kernels``) and return their handles."""
    for k in op.kernels:
        if not k.schema.split(")")[0].rstrip().endswith("str impl"):
            raise ValueError(f"{op.name}: the schema of {k.name} must end with the argument 'str impl'")
    return tuple(_define(op, k) for k in op.kernels)
