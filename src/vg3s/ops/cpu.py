"""The C++ CPU kernels of :mod:`vg3s.ops`: built on first use, cached, loaded with ctypes.

``csrc/*.cpp`` (splatting, deformable sampling, sparse convolution, farthest point sampling, dropout) are
plain C++ with a C ABI: no torch headers, so a build takes a few seconds with the system compiler (``$CXX``,
default ``c++``). The library goes to ``$VG3S_CACHE_DIR/kernels`` (default ``~/.cache/vg3s/kernels``),
keyed by the sources, the flags, the compiler version and the CPU's feature flags (``-march=native``),
so a shared cache never serves a foreign build; it is compiled to a private temp file and renamed, so
concurrent builders never see half a file.

The ops (:mod:`vg3s.ops.splat`, :mod:`~vg3s.ops.deform`, :mod:`~vg3s.ops.spconv`, :mod:`~vg3s.ops.fps`,
:mod:`~vg3s.ops.dropout`) call these entry points from their CPU custom-op implementations;
:mod:`vg3s.ops.dispatch` asks :func:`load_library` whether the C++ path is there and otherwise takes the
pure-PyTorch path (one warning per process).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import warnings
from pathlib import Path

import torch
from torch import Tensor

from vg3s.interfaces import ContractError

__all__ = ["load_library", "available", "library_error", "require", "dtype_suffix", "pointers", "KernelState"]

_CSRC = Path(__file__).with_name("csrc")
_SOURCES = tuple(_CSRC / f"{name}_cpu.cpp" for name in ("splat", "deform", "spconv", "fps", "dropout"))
_HEADERS = (_CSRC / "threads.h", _CSRC / "simd.h")


class KernelState:
    """The process-wide compiled library: built (or found in the cache) at most once per process."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.tried = False
        self.lib: ctypes.CDLL | None = None
        self.error = ""


_STATE = KernelState()


def _compile_flags() -> list[str]:
    # VG3S_CPU_MARCH: another target than the host (e.g. x86-64-v3 for valgrind, which has no AVX-512)
    march = os.environ.get("VG3S_CPU_MARCH", "native")
    flags = ["-O3", "-std=c++17", "-shared", "-fPIC", "-pthread", f"-march={march}",
             # lets GCC vectorise the float->int step of the exp; unlike -ffast-math it leaves the
             # process's denormal handling alone
             "-fno-trapping-math", "-fno-math-errno", "-fopenmp-simd"]
    if platform.machine().lower() in ("x86_64", "amd64") and march == "native":
        flags.append("-mprefer-vector-width=512")
    return flags


def _cpu_signature() -> str:
    """Identifies the CPU features -march=native compiles for, so a shared cache never serves a foreign build."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    return platform.machine() + platform.processor()


def _cache_dir() -> Path:
    return Path(os.environ.get("VG3S_CACHE_DIR", Path.home() / ".cache" / "vg3s")).expanduser() / "kernels"


def _build() -> Path:
    cxx = os.environ.get("CXX", "c++")
    if shutil.which(cxx) is None:
        raise RuntimeError(f"no C++ compiler {cxx!r} on PATH")
    version = subprocess.run([cxx, "--version"], capture_output=True, text=True, check=True, timeout=60).stdout
    flags = _compile_flags()
    parts = [p.read_bytes() for p in (*_SOURCES, *_HEADERS)]
    key = hashlib.sha256(b"\0".join([*parts, " ".join(flags).encode(), version.encode(),
                                     _cpu_signature().encode()])).hexdigest()[:16]
    target = _cache_dir() / f"vg3s_cpu_{key}.so"
    if target.exists():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=target.parent)
    os.close(fd)
    try:
        res = subprocess.run([cxx, *flags, *map(str, _SOURCES), "-o", tmp], capture_output=True, text=True,
                             timeout=600)
        if res.returncode != 0:
            raise RuntimeError(f"{cxx} failed: {res.stderr.strip()[-2000:]}")
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return target


def _declare(lib: ctypes.CDLL) -> None:
    """Argument types of every exported function (ctypes would otherwise pass 64-bit ints as C ints)."""
    ptr, i64, i32, f64 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_int, ctypes.c_double
    splat_head = [i64, i32, i32, i32, i32, ctypes.POINTER(f64), f64]
    deform_head = [i64, i32, i32, i32, i64, i64]
    for suffix in ("f32", "f64"):
        getattr(lib, f"vg3s_splat_forward_{suffix}").argtypes = splat_head + [ptr] * 7 + [i32]
        getattr(lib, f"vg3s_splat_backward_{suffix}").argtypes = splat_head + [ptr] * 11 + [i32]
        getattr(lib, f"vg3s_deform_forward_{suffix}").argtypes = deform_head + [ptr] * 7 + [i32]
        getattr(lib, f"vg3s_deform_backward_{suffix}").argtypes = deform_head + [ptr] * 10 + [i32]
        getattr(lib, f"vg3s_spconv_apply_{suffix}").argtypes = [i64, i32, i32, i32] + [ptr] * 6 + [i32]
        getattr(lib, f"vg3s_spconv_weight_grad_{suffix}").argtypes = [i32, i32, i32] + [ptr] * 6 + [i32]
        getattr(lib, f"vg3s_spconv_pack_{suffix}").argtypes = [i32, i32, i32, i32, ptr, ptr]
    for suffix in ("f32", "f64", "bf16"):
        getattr(lib, f"vg3s_dropout_{suffix}").argtypes = [ptr, ptr, i64, ctypes.c_uint64, ctypes.c_uint32, f64, i32]
    lib.vg3s_fps.argtypes = [i64, i64, i64, ptr, ptr, ptr, i32]
    lib.vg3s_splat_state_numel.argtypes = [i32, i32, i32, i32]
    lib.vg3s_splat_state_numel.restype = i64


def load_library() -> ctypes.CDLL | None:
    """The compiled library, or ``None`` (with one ``RuntimeWarning`` per process) when it cannot be built."""
    with _STATE.lock:
        if not _STATE.tried:
            _STATE.tried = True
            try:
                lib = ctypes.CDLL(str(_build()))
                _declare(lib)
                _STATE.lib = lib
            except (OSError, RuntimeError, subprocess.SubprocessError) as exc:
                _STATE.error = str(exc)
                warnings.warn(f"vg3s: the compiled CPU kernels are unavailable ({exc}); splatting, deformable "
                              "sampling, sparse convolution, FPS and dropout use their slower pure-PyTorch paths. "
                              "Install a C++ compiler (g++, or set CXX) to speed them up.",
                              RuntimeWarning, stacklevel=3)
        return _STATE.lib


def available() -> bool:
    """Whether the library is there (building it on the first call). Lock-free once tried, so that
    ``torch.compile`` traces the dispatch through it without a graph break."""
    if _STATE.tried:
        return _STATE.lib is not None
    return load_library() is not None


def library_error() -> str:
    """Why the library could not be built (empty when it was, or was never tried)."""
    return _STATE.error


def require(who: str, dtype: torch.dtype, **tensors: Tensor) -> None:
    """Raise a :class:`~vg3s.interfaces.ContractError` unless every tensor is a CPU tensor of ``dtype``: the
    kernels read raw pointers, so a wrong dtype or device would be read as garbage."""
    for name, t in tensors.items():
        if t.device.type != "cpu" or t.dtype != dtype:
            raise ContractError(f"{who}: {name} must be a {str(dtype).removeprefix('torch.')} CPU tensor, got "
                                f"{str(t.dtype).removeprefix('torch.')} on {t.device}")


def dtype_suffix(t: Tensor) -> str:
    """The entry-point suffix (``"f32"`` / ``"f64"``) of a float32 / float64 tensor."""
    return "f64" if t.dtype == torch.float64 else "f32"


def pointers(tensors: list[Tensor]) -> ctypes.Array:
    """A C array of the tensors' data pointers (the kernels' ``const T* const*`` arguments)."""
    return (ctypes.c_void_p * len(tensors))(*[t.data_ptr() for t in tensors])
