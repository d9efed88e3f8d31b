"""The ops' tests: each op's implementations (``impl``: torch / C++ / Triton) against its reference; the Triton
ones on CUDA tensors when a GPU is present, else under Triton's interpreter on CPU tensors.

``TRITON_INTERPRET=1`` must be set before Triton is first imported (``torch._dynamo`` imports it too), so
the root ``tests/conftest.py`` sets it when there is no GPU, before any test module is collected.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass

import pytest
import torch

CUDA = torch.cuda.is_available()


@pytest.fixture(scope="session")
def device() -> torch.device:
    """Where the kernels run: the GPU when there is one, else the CPU (interpreter)."""
    if not CUDA:
        from triton.runtime.interpreter import InterpretedFunction

        from vg3s.ops.triton import dropout

        if not isinstance(dropout._dropout_kernel, InterpretedFunction):
            pytest.fail("vg3s.ops.triton was imported before tests/conftest.py set TRITON_INTERPRET=1, so its "
                        "kernels were built for a GPU this machine lacks; run these tests in a fresh process")
    return torch.device("cuda" if CUDA else "cpu")


@pytest.fixture(scope="session")
def triton_path(device: torch.device) -> Callable[[], contextlib.AbstractContextManager]:
    """A context in which the public ops of :mod:`vg3s.ops` run their Triton custom-op path: on CUDA the one
    ``kernels.backend=native`` picks, on CPU the forced one (the interpreter), so the custom op's argument
    marshalling, fake and autograd registration are exercised either way."""
    from vg3s.ops import kernel_backend
    from vg3s.ops.dispatch import forced_impl

    return (lambda: kernel_backend("native")) if device.type == "cuda" else (lambda: forced_impl("triton"))


# --------------------------------------------------------------------------- implementations of an op
#: every implementation an op has: its PyTorch reference, its C++ kernel (CPU), its Triton kernel (CUDA, or
#: the interpreter on CPU tensors)
IMPLS = ("torch", "cpp", "triton")


@dataclass(frozen=True)
class Impl:
    """One implementation of an op, as a test runs it: the public functions of :mod:`vg3s.ops` called inside
    :meth:`run` on tensors moved with :meth:`to` take it (``torch``: ``kernels.backend=torch``; ``cpp``:
    ``native`` on CPU tensors; ``triton``: the ``triton_path`` fixture on its ``device``)."""

    name: str
    device: torch.device
    run: Callable[[], contextlib.AbstractContextManager]

    def to(self, *tensors: torch.Tensor) -> list[torch.Tensor]:
        return [t.to(self.device) for t in tensors]


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "impls(*names, dtype=torch.float32): the implementations a test with an "
                                       "`impl` argument runs (default: every one of its module's OP taking dtype)")


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    """A test taking ``impl`` runs once per implementation of its module's ``OP`` (``vg3s.ops.<op>.OP``) that
    takes the dtype of its ``impls`` mark (float32 by default), restricted to the names the mark lists."""
    if "impl" not in metafunc.fixturenames:
        return
    op = metafunc.module.OP
    mark = metafunc.definition.get_closest_marker("impls")
    names = (mark.args if mark else ()) or IMPLS
    dtype = mark.kwargs.get("dtype", torch.float32) if mark else torch.float32
    takes = {"torch": True, "cpp": dtype in op.cpp_dtypes, "triton": dtype in op.triton_dtypes}
    params = [pytest.param(n, marks=[pytest.mark.triton, pytest.mark.gpu] if n == "triton" else [], id=n)
              for n in names if takes[n]]
    metafunc.parametrize("impl", params, indirect=True)


@pytest.fixture
def impl(request: pytest.FixtureRequest) -> Impl:
    from vg3s.ops import cpu, kernel_backend

    name = request.param
    if name == "triton":
        pytest.importorskip("triton", reason="triton is not installed (pip install vg3s[gpu]): the Triton kernel "
                                             "tests need it")
        return Impl(name, request.getfixturevalue("device"), request.getfixturevalue("triton_path"))
    if name == "cpp" and not cpu.available():
        pytest.fail(f"the C++ kernels did not build here: {cpu.library_error()}")
    return Impl(name, torch.device("cpu"), lambda: kernel_backend("native" if name == "cpp" else "torch"))
