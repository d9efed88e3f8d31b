"""Process memory policy for CPU runs: keep freed memory for reuse instead of handing it back to the OS.

glibc serves every allocation above its mmap threshold (at most 32 MiB) with a fresh ``mmap`` and
returns it with ``munmap`` on free, so each large temporary tensor is page-faulted in again, one 4 KiB
page at a time, zeroed by the kernel. A CPU training step at paper scale allocates gigabytes of such
temporaries, and on the 2-core machine of ``benchmarks/RESULTS.md`` an element-wise op on a 38 MB
tensor took 18.5 ms with ~18,600 page faults against 5.0 ms with none once freed memory was kept
(``benchmarks/bench_train.py``). The usual remedy is a caching allocator (jemalloc / tcmalloc via
``LD_PRELOAD``, as PyTorch's CPU performance guide suggests); :func:`retain_freed_memory` gets the same
effect from glibc itself, at run time, with ``mallopt``: no ``mmap`` for large blocks
(``M_MMAP_MAX = 0``) and no trimming of the heap below 2 GiB of free space (``M_TRIM_THRESHOLD``).

The cost: the resident size stays near the run's peak instead of shrinking between steps, and
freed blocks can fragment. The engine applies it to CPU runs when ``retain_freed_memory: true``
(the default); ``retain_freed_memory=false`` keeps glibc's defaults.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging

__all__ = ["retain_freed_memory"]

log = logging.getLogger("vg3s")

_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4  # glibc <malloc.h>
_TRIM_THRESHOLD = 2**31 - 1  # the largest value mallopt takes (an int)
_applied = False


def retain_freed_memory() -> bool:
    """Switch this process's glibc ``malloc`` to keep freed memory; ``True`` when it took effect.

    A no-op returning ``False`` where the C library is not glibc (macOS, musl, Windows). Idempotent.
    """
    global _applied
    if _applied:
        return True
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
        gnu_get_libc_version = libc.gnu_get_libc_version  # glibc only
    except (OSError, AttributeError, TypeError):
        return False
    gnu_get_libc_version.restype = ctypes.c_char_p
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    _applied = bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD))
    if _applied:
        log.debug("glibc %s malloc: large blocks from the heap, freed memory kept (retain_freed_memory)",
                  gnu_get_libc_version().decode())
    return _applied
