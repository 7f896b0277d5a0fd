"""Throughput of highway-env policy steps with and without ``record.fastsim``'s patches.

Usage::

    python benchmarks/bench_sim.py [--env zero-shot] [--steps 40] [--repeats 3]

Each repeat runs the same seeded episodes (random actions from a fixed generator) twice, once
unpatched and once patched, interleaved so both see the same machine load; the best time of each
is reported as policy steps/s, with the ratio patched / unpatched. Resets are not timed.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from record import fastsim
from record.envs import NAMED_ENVS, make_env


def time_steps(config: dict, steps: int, patched: bool) -> float:
    """Wall-clock time [s] of ``steps`` policy steps (episodes from seed 0 on, resets untimed)."""
    (fastsim.install if patched else fastsim.uninstall)()
    env = make_env(config)
    rng = np.random.default_rng(0)
    seed = elapsed = 0.0
    done, taken = True, 0
    while taken < steps:
        if done:
            env.reset(seed=int(seed))
            seed += 1
        start = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(int(rng.integers(env.action_space.n)))
        elapsed += time.perf_counter() - start
        done = terminated or truncated
        taken += 1
    env.close()
    fastsim.uninstall()
    return elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", choices=sorted(NAMED_ENVS), default="zero-shot")
    parser.add_argument("--steps", type=int, default=40, help="policy steps per timing")
    parser.add_argument("--repeats", type=int, default=3, help="interleaved repeats (best is kept)")
    args = parser.parse_args()
    config = NAMED_ENVS[args.env]
    best = {False: float("inf"), True: float("inf")}
    for _ in range(args.repeats):
        for patched in (False, True):
            best[patched] = min(best[patched], time_steps(config, args.steps, patched))
    plain, fast = args.steps / best[False], args.steps / best[True]
    print(f"{args.env}: {args.steps} policy steps, best of {args.repeats}")
    print(f"  unpatched {plain:8.2f} steps/s")
    print(f"  patched   {fast:8.2f} steps/s")
    print(f"  ratio     {fast / plain:8.2f}x")


if __name__ == "__main__":
    main()
