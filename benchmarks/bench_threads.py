"""How far threads take the batched shaping on this machine, and what limits them.

Usage: ``python benchmarks/bench_threads.py [--n N] [--repeats R]`` (from the repository root).

Prints, each the best of R runs:

* 2-thread scaling of single numpy calls of the sizes the shaping makes on one block (a
  (5, 16384) exp and multiply, an axis-0 sum over the 5 actions, a (16384,) multiply): the time
  of two threads each making the calls, against one thread making them twice over;
* :func:`scps.shape` (adaptive) on N states with SCPS_THREADS=1 and =2;
* two separate processes each shaping the N states with SCPS_THREADS=1 at the same time: their
  combined rate is what the hardware gives when no lock is shared.

If the processes reach about twice the one-thread rate while the threads do not, the limit is
the interpreter lock, which the many short numpy calls of each block hold while dispatching.
No assertions.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import threading
from collections.abc import Callable
from pathlib import Path

import numpy as np
from bench_shape import realistic_inputs, shaping_on  # noqa: E402  (benchmarks/bench_shape.py)
from timing import best_time_s  # noqa: E402  (benchmarks/timing.py)

from scps.shaping import BLOCK_STATES, shape

N_ACTIONS = 5


def numpy_calls() -> dict[str, Callable[[], object]]:
    """One call each of the block-sized numpy operations, on fresh operands."""
    rng = np.random.default_rng(0)
    wide, other = rng.random((N_ACTIONS, BLOCK_STATES)), rng.random((N_ACTIONS, BLOCK_STATES))
    narrow = rng.random(BLOCK_STATES)
    return {
        f"exp ({N_ACTIONS}, {BLOCK_STATES})": lambda: np.exp(wide),
        f"multiply ({N_ACTIONS}, {BLOCK_STATES})": lambda: wide * other,
        f"sum over actions ({N_ACTIONS}, {BLOCK_STATES})": lambda: wide.sum(axis=0),
        f"multiply ({BLOCK_STATES},)": lambda: narrow * narrow,
    }


def thread_scaling(work: Callable[[], object], calls: int, repeats: int) -> float:
    """(2 x one-thread time of ``calls`` calls) / (time of 2 threads making ``calls`` each)."""

    def loop() -> None:
        for _ in range(calls):
            work()

    def two_threads() -> None:
        threads = [threading.Thread(target=loop) for _ in range(2)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()

    return 2.0 * best_time_s(loop, repeats) / best_time_s(two_threads, repeats)


def shape_rate(n_states: int, threads: int, repeats: int) -> float:
    """States/s of adaptive :func:`scps.shape` on ``n_states`` benchmark states."""
    probs, cost, violation = realistic_inputs(n_states, seed=0)
    with shaping_on(threads):
        seconds = best_time_s(
            lambda: shape(probs, cost=cost, violation=violation, method="adaptive"), repeats)
    return n_states / seconds


def two_processes_rate(n_states: int, repeats: int) -> float:
    """Combined states/s of two one-thread processes shaping at the same time."""
    command = [sys.executable, str(Path(__file__).resolve()), "--child", "--n", str(n_states),
               "--repeats", str(repeats)]
    children = [subprocess.Popen(command, stdout=subprocess.PIPE, text=True) for _ in range(2)]
    rates = [float(child.communicate()[0]) for child in children]
    if any(child.returncode for child in children):
        raise SystemExit("a child process failed")
    return sum(rates)


def main(argv: list[str] | None = None) -> None:
    """Run the measurements and print them."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=500_000, help="states per shape call")
    parser.add_argument("--repeats", type=int, default=3, help="runs of each timing (best kept)")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:  # one of the two processes: print its one-thread rate only
        print(shape_rate(args.n, 1, args.repeats))
        return

    print("2-thread scaling of single numpy calls (2.00x would be perfect):")
    for name, call in numpy_calls().items():
        calls = max(1, int(0.2 / best_time_s(call, 5)))  # about 0.2 s of calls per thread
        print(f"  {name:<32} {thread_scaling(call, calls, args.repeats):5.2f}x")
    one = shape_rate(args.n, 1, args.repeats)
    two = shape_rate(args.n, 2, args.repeats)
    both = two_processes_rate(args.n, args.repeats)
    print(f"scps.shape adaptive, N={args.n:,}:")
    print(f"  one thread        {one:12,.0f} states/s")
    print(f"  two threads       {two:12,.0f} states/s  ({two / one:.2f}x)")
    print(f"  two processes     {both:12,.0f} states/s  ({both / one:.2f}x, one thread each)")


if __name__ == "__main__":
    main()
