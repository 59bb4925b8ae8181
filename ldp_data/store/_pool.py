"""The process's decode threads (zarr-free: ingest workers use them to inflate source chunks)."""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

_THREADS: tuple[str | None, int] | None = None  # (LDP_DATA_READ_THREADS as last seen, threads)


def read_threads() -> int:
    """Decode threads: ``LDP_DATA_READ_THREADS``, else 2-4 by the CPU count (asked once: it cost
    ~15 us, a tenth of a one-camera window's read)."""
    global _THREADS
    env = os.environ.get("LDP_DATA_READ_THREADS")
    if _THREADS is None or _THREADS[0] != env:
        _THREADS = (env, max(1, int(env)) if env else max(2, min(4, os.cpu_count() or 1)))
    return _THREADS[1]


_POOL: tuple[int, ThreadPoolExecutor] | None = None


def decode_pool() -> ThreadPoolExecutor:
    """The process's pool for GIL-free decoding — the store's chunk reads, a source's inflating —
    (a new one after a fork: a parent's threads do not exist there)."""
    global _POOL
    if _POOL is None or _POOL[0] != os.getpid():
        _POOL = (os.getpid(), ThreadPoolExecutor(max_workers=read_threads(), thread_name_prefix="ldp-read"))
    return _POOL[1]
