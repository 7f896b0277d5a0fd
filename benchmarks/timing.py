"""Timing helper shared by the benchmark scripts (run them from the repository root)."""

from __future__ import annotations

import time
from collections.abc import Callable


def best_time_s(func: Callable[[], object], repeats: int) -> float:
    """Smallest wall-clock time of ``repeats`` calls of ``func`` [s] (the machine is noisy)."""
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        func()
        best = min(best, time.perf_counter() - start)
    return best


def best_times_interleaved(funcs: dict[str, Callable[[], object]], repeats: int) -> dict[str, float]:
    """Smallest wall-clock time of each function [s], the functions called in turn ``repeats``
    times (A B C A B C ...), so that a slow phase of the machine hits all of them alike."""
    best = dict.fromkeys(funcs, float("inf"))
    for _ in range(repeats):
        for name, func in funcs.items():
            start = time.perf_counter()
            func()
            best[name] = min(best[name], time.perf_counter() - start)
    return best
