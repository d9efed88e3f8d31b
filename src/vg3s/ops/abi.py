"""The C ABI of the C++ kernels: each entry point declared once, by its C parameter list, and called by name.

An op declares the entry points of its ``csrc/<op>_cpu.cpp`` as :class:`CFunction` s whose ``params`` is the
parameter list exactly as the source writes it (``tests/ops/test_cpu.py`` compares the two), so a
parameter added, removed or retyped on one side fails a test instead of shifting every later argument.
:func:`call` takes the arguments by parameter name, sets the ctypes argument types from the declaration
and checks every tensor argument against the pointer type it is passed as (device, dtype, contiguity):
the kernels read raw pointers, so a wrong tensor would otherwise be read as garbage.
"""

from __future__ import annotations

import ctypes
import re
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import torch
from torch import Tensor

from vg3s.interfaces import ContractError

from . import cpu

__all__ = ["CFunction", "Param", "call", "FLOATS"]

#: the entry-point suffix of each dtype a kernel is instantiated for (``VG3S_DEFINE(f32, float)``)
SUFFIXES = {torch.float32: "f32", torch.float64: "f64", torch.bfloat16: "bf16"}
#: the dtypes of the float kernels (``T`` = float, double)
FLOATS = (torch.float32, torch.float64)
#: scalar C types -> ctypes
_SCALARS = {"int": ctypes.c_int, "int64_t": ctypes.c_int64, "uint64_t": ctypes.c_uint64,
            "uint32_t": ctypes.c_uint32, "double": ctypes.c_double}
_RESULTS = {"void": None, "int64_t": ctypes.c_int64}
#: element dtype of a pointer parameter's tensor (``T``: the entry point's dtype)
_POINTEES = {"float": torch.float32, "double": torch.float64, "int64_t": torch.int64, "int32_t": torch.int32}


def _dtype_name(dtype: torch.dtype) -> str:
    return str(dtype).removeprefix("torch.")


@dataclass(frozen=True)
class Param:
    """One C parameter: its name and its type as written (``const T* const*``)."""

    name: str
    ctype: str

    @property
    def pointer(self) -> bool:
        return "*" in self.ctype

    @property
    def pointee(self) -> str:
        """The element type of a pointer (``T``, ``int64_t``, ...), the pointer-to-pointer's innermost one."""
        return self.ctype.replace("const", "").replace("*", "").strip()


@dataclass(frozen=True)
class CFunction:
    """A C entry point: ``symbol`` (plus ``_<suffix>`` per dtype of ``dtypes``, none when empty), its C
    parameter list as the source writes it and its C result type."""

    symbol: str
    params: str
    dtypes: tuple[torch.dtype, ...] = ()
    restype: str = "void"

    @cached_property  # parsed once: a kernel call reads it twice (~130 calls per demo step)
    def parameters(self) -> tuple[Param, ...]:
        out = []
        for part in self.params.split(","):
            m = re.fullmatch(r"\s*(.*?[\s*])(\w+)\s*", part)
            if m is None:
                raise ValueError(f"{self.symbol}: cannot read the C parameter {part!r}")
            out.append(Param(m.group(2), " ".join(m.group(1).split())))
        return tuple(out)

    def symbol_for(self, dtype: torch.dtype | None) -> str:
        return f"{self.symbol}_{SUFFIXES[dtype]}" if self.dtypes else self.symbol

    def bind(self, dtype: torch.dtype | None) -> ctypes._CFuncPtr:
        """The library's entry point for ``dtype`` with the declared ctypes argument and result types."""
        types = [ctypes.c_void_p if p.pointer else _SCALARS[p.ctype] for p in self.parameters]
        return cpu.entry_point(self.symbol_for(dtype), types, _RESULTS[self.restype])


def _tensor(who: str, name: str, t: Tensor, dtype: torch.dtype) -> int:
    if t.device.type != "cpu" or t.dtype != dtype:
        raise ContractError(f"{who}: {name} must be a {_dtype_name(dtype)} CPU tensor, got {_dtype_name(t.dtype)} "
                            f"on {t.device}")
    if not t.is_contiguous():
        raise ContractError(f"{who}: {name} must be contiguous (the C++ kernel reads it as a flat array)")
    return t.data_ptr()


def _argument(who: str, p: Param, value: Any, dtype: torch.dtype | None) -> Any:
    """``value`` as the ctypes argument of parameter ``p``: a tensor's data pointer (checked), a C array of a
    list of tensors' pointers or of a list of floats (``const double*``), or the scalar itself."""
    if not p.pointer:
        return value
    want = dtype if p.pointee == "T" else _POINTEES[p.pointee]
    if isinstance(value, Tensor):
        return _tensor(who, p.name, value, want)
    if all(isinstance(v, Tensor) for v in value):  # T* const*: one pointer per tensor
        return (ctypes.c_void_p * len(value))(*[_tensor(who, f"{p.name}[{i}]", v, want) for i, v in enumerate(value)])
    return (ctypes.c_double * len(value))(*value)


def call(fn: CFunction, who: str, dtype: torch.dtype | None = None, **args: Any) -> Any:
    """Run entry point ``fn`` (its variant for ``dtype``, the dtype of its ``T`` tensors) with the arguments by
    parameter name; ``nthreads``, when the function takes it, defaults to ``torch.get_num_threads()``.

    Raises a :class:`~vg3s.interfaces.ContractError` naming ``who`` (the op) when a tensor is not what its
    parameter declares, and a ``TypeError`` when the names are not the declared ones.
    """
    params = fn.parameters
    names = [p.name for p in params]
    if "nthreads" in names:
        args.setdefault("nthreads", torch.get_num_threads())
    if set(args) != set(names):
        raise TypeError(f"{fn.symbol}: missing arguments {sorted(set(names) - set(args))}, unexpected "
                        f"{sorted(set(args) - set(names))}")
    if fn.dtypes and dtype not in fn.dtypes:
        raise ContractError(f"{who}: the C++ kernel takes {', '.join(map(_dtype_name, fn.dtypes))} CPU tensors, "
                            f"got {_dtype_name(dtype) if dtype is not None else 'no dtype'}")
    values = [_argument(who, p, args[p.name], dtype) for p in params]  # held until the call returns
    return fn.bind(dtype)(*values)
