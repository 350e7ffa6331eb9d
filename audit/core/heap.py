"""The process heap: how many malloc arenas threads get, and handing freed memory back.

A large audit frees much of what each stage (or each Beam chunk) built; glibc keeps freed
memory in per-thread arenas and the peak RSS then counts it again at the next stage. These
calls do nothing on another C library (musl, macOS)."""

from __future__ import annotations

#: glibc's ``mallopt`` parameter for the number of malloc arenas.
_M_ARENA_MAX = -8


def _glibc():
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c"))
        return libc if hasattr(libc, "malloc_trim") and hasattr(libc, "mallopt") else None
    except (OSError, TypeError):
        return None  # not glibc (musl, macOS): its allocator is left as it is


def bound_arenas(n: int = 2) -> None:
    """At most ``n`` malloc arenas for the threads a worker starts from now on (glibc,
    as ``MALLOC_ARENA_MAX`` would at start-up): each chunk's decode threads otherwise
    take arenas of their own, and the freed memory in them is never handed back."""
    libc = _glibc()
    if libc is not None:
        libc.mallopt(_M_ARENA_MAX, n)


def release_memory() -> None:
    """Hand freed heap back to the system, after a Beam chunk or a launcher's stage:
    Arrow's pool (the shard writer's) and glibc's malloc, whose thread arenas otherwise
    keep what was freed (a worker's RSS grew by about 5 MB per chunk with nothing held)."""
    import pyarrow as pa

    pa.default_memory_pool().release_unused()  # the shard writer's (mimalloc, jemalloc)
    libc = _glibc()
    if libc is not None:
        libc.malloc_trim(0)


def peak_rss_mb() -> float | None:
    """This process's peak resident memory so far, in MiB (None where ``resource`` is
    missing): where a large audit's launcher spends its memory, stage by stage."""
    try:
        import resource
    except ImportError:
        return None
    import sys

    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux, bytes on macOS
    return round(peak / (2 ** 20 if sys.platform == "darwin" else 1024), 1)


class StageUse:
    """What each stage of an audit used: the process's peak RSS after it (MiB; a peak so
    far, so a stage's own peak is where the value rises) and the CPU seconds it took, all
    threads (the launcher's share of a cluster audit, stage by stage). :meth:`done` also
    hands the stage's freed heap back."""

    def __init__(self) -> None:
        import time

        self.peak = {"started": peak_rss_mb()}
        self.cpu: dict[str, float] = {}
        self._clock = time.process_time
        self._last = self._clock()

    def done(self, stage: str) -> None:
        release_memory()
        now = self._clock()
        self.peak[stage], self.cpu[stage] = peak_rss_mb(), round(now - self._last, 3)
        self._last = now

    def record(self) -> dict:
        return {"peak_rss_mb": self.peak, "stage_cpu_s": self.cpu}
