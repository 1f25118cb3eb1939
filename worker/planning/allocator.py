"""Keep freed memory in the process while IPOPT runs (glibc's malloc and MUMPS).

MUMPS allocates its factorisation workspace for every numerical factorisation (IPOPT's
``mumps_mem_percent`` 1000 % of its estimate: ~80 MB on A.1's fine grid) and frees it
afterwards. glibc's defaults hand such memory back to the kernel at once: blocks above
``M_MMAP_THRESHOLD`` are unmapped, and a free top of the heap larger than
``M_TRIM_THRESHOLD`` is trimmed. The next factorisation then faults every page in again,
zeroed by the kernel: A.1 took 16-24 % longer for it, B.1 35 % (bench/HISTORY.md, fifteenth
session). With ``M_MMAP_MAX`` 0 and a huge ``M_TRIM_THRESHOLD`` the freed memory
stays in the heap and is reused; the peak memory is the same (the workspace is needed at
its peak either way) and the numbers are bit-identical.

``retained_heap()`` sets both for the process (once; glibc only: elsewhere it does
nothing) and, when the outermost solve ends, ``malloc_trim(0)`` gives the free memory back,
so a long-lived worker does not keep a finished plan's peak. ``ECPLAN_RETAIN_HEAP=0`` in the
environment switches it off. If the heap cannot grow, glibc still falls back to ``mmap``
(and threads' arenas do so above their heap size), so no allocation fails for it.
"""

from __future__ import annotations

import contextlib
import ctypes
import threading
from collections.abc import Iterator

from worker.planning import env

M_TRIM_THRESHOLD = -1  # glibc's <malloc.h>
M_MMAP_MAX = -4
TRIM_THRESHOLD = 2**31 - 1  # bytes (mallopt takes an int): no trim while a solve runs

_libc: ctypes.CDLL | None = None
_looked_up = False
_applied = False  # both settings taken (once per process)
_depth = 0  # solves running (nested: a coarse grid inside; or in several threads)
_lock = threading.Lock()


def _glibc() -> ctypes.CDLL | None:
    global _libc, _looked_up
    if not _looked_up:
        _looked_up = True
        try:
            libc = ctypes.CDLL("libc.so.6")
            libc.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
            libc.mallopt.restype = ctypes.c_int
            libc.malloc_trim.argtypes = [ctypes.c_size_t]
            libc.malloc_trim.restype = ctypes.c_int
            _libc = libc
        except (OSError, AttributeError):  # not glibc (musl, macOS): leave malloc alone
            _libc = None
    return _libc


def enabled() -> bool:
    return env.flag("ECPLAN_RETAIN_HEAP", True)


def retain_freed_memory() -> bool:
    """Keep freed memory in this process from now on; True if glibc took both settings."""
    global _applied
    libc = _glibc()
    if libc is None or not enabled():
        return False
    if not _applied:
        ok_mmap = libc.mallopt(M_MMAP_MAX, 0) == 1
        ok_trim = libc.mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1
        _applied = ok_mmap and ok_trim
    return _applied


def release_freed_memory() -> bool:
    """``malloc_trim(0)``: return the heap's free memory to the kernel."""
    libc = _glibc()
    if libc is None or not _applied:
        return False
    return libc.malloc_trim(0) == 1


@contextlib.contextmanager
def retained_heap() -> Iterator[bool]:
    """Freed memory stays in the process inside; the outermost exit trims the heap (with
    solves in several threads: when the last one ends)."""
    global _depth
    with _lock:
        applied = retain_freed_memory()
        _depth += 1
    try:
        yield applied
    finally:
        with _lock:
            _depth -= 1
            if _depth == 0:
                release_freed_memory()
