"""The C++ CPU kernels of :mod:`vg3s.ops`: built on first use, cached, loaded with ctypes.

``csrc/*.cpp`` (splatting, deformable sampling, sparse convolution, farthest point sampling, dropout) are
plain C++ with a C ABI: no torch headers, so a build takes a few seconds with the system compiler (``$CXX``,
default ``c++``). The library goes to ``$VG3S_CACHE_DIR/kernels`` (default ``~/.cache/vg3s/kernels``),
keyed by the sources, the flags, the compiler version and the CPU's feature flags (``-march=native``),
so a shared cache never serves a foreign build; it is compiled to a private temp file and renamed, so
concurrent builders never see half a file.

The ops (:mod:`vg3s.ops.splat`, :mod:`~vg3s.ops.deform`, :mod:`~vg3s.ops.spconv`, :mod:`~vg3s.ops.fps`,
:mod:`~vg3s.ops.dropout`) declare their entry points (:class:`vg3s.ops.abi.CFunction`, the C parameter list
as the source writes it) and call them by parameter name through :func:`vg3s.ops.abi.call`;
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

from . import OP_MODULES

__all__ = ["load_library", "available", "library_error", "KernelState", "entry_point"]

_CSRC = Path(__file__).with_name("csrc")
_SOURCES = tuple(_CSRC / f"{name}_cpu.cpp" for name in OP_MODULES)
_HEADERS = (_CSRC / "threads.h", _CSRC / "simd.h")


class KernelState:
    """The process-wide compiled library: built (or found in the cache) at most once per process."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.tried = False
        self.lib: ctypes.CDLL | None = None
        self.error = ""
        #: entry points whose argument types are set (:func:`vg3s.ops.abi.call` binds each on first use)
        self.bound: dict[str, ctypes._CFuncPtr] = {}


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


def load_library() -> ctypes.CDLL | None:
    """The compiled library, or ``None`` (with one ``RuntimeWarning`` per process) when it cannot be built."""
    with _STATE.lock:
        if not _STATE.tried:
            _STATE.tried = True
            try:
                _STATE.lib = ctypes.CDLL(str(_build()))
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


def entry_point(symbol: str, argtypes: list, restype: type | None) -> ctypes._CFuncPtr:
    """The library's function ``symbol`` with its argument and result types set (ctypes would otherwise pass
    64-bit ints as C ints); set once per loaded library. The library must be there (:func:`available`)."""
    fn = _STATE.bound.get(symbol)
    if fn is None:
        lib = load_library()
        if lib is None:
            raise RuntimeError(f"{symbol}: the C++ CPU kernels could not be built ({library_error()})")
        fn = getattr(lib, symbol)
        fn.argtypes, fn.restype = argtypes, restype
        _STATE.bound[symbol] = fn
    return fn
