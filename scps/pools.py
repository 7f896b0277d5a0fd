"""Lazily created thread pools, one per (process, name, size): a forked child never reuses the
pool (and dead threads) of its parent."""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

_POOLS: dict[tuple[int, str, int], ThreadPoolExecutor] = {}


def thread_pool(name: str, workers: int) -> ThreadPoolExecutor:
    """This process's pool of ``workers`` threads named ``name``, created on first use."""
    key = (os.getpid(), name, workers)
    if key not in _POOLS:
        _POOLS[key] = ThreadPoolExecutor(max_workers=workers, thread_name_prefix=name)
    return _POOLS[key]
