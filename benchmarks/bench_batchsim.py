"""Policy steps/s per core of record.sim.batchsim at B = 1, 16, 64, 256 against highway-env.

Usage::

    python benchmarks/bench_batchsim.py [--env in-distribution|zero-shot|both] [--steps 60]
                                        [--repeats 2] [--batches 1,16,64,256]

Arms, interleaved in each repeat so that all see the same machine load (one process, one core):
highway-env unpatched, highway-env with record.sim.fastsim, and BatchHighway at each B. Every arm
runs ``--steps`` policy steps per environment row of random actions (a fixed generator) on
episodes seeded from 0 on; a finished episode is reset with the next seed, and resets are timed
(they are part of recording). Reported: the best rate of each arm and its ratio to both
highway-env arms, then the simulation time of the paper grid estimated from the rates and the
grid's step counts in results/metrics.csv. Before timing, each arm is checked to run what it
claims: fastsim installed or not, and the batch's first step equal to highway-env's.
"""

from __future__ import annotations

import argparse
import csv
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np

from record.sim import fastsim
from record.sim.batchsim import BatchHighway
from record.sim.envs import ENV_ID, NAMED_ENVS, make_env

METRICS = Path(__file__).resolve().parents[1] / "results" / "metrics.csv"


def time_highway_env(config: dict, steps: int, patched: bool) -> float:
    """Wall-clock time [s] of ``steps`` policy steps of one highway-env environment, with
    record.sim.fastsim installed (``patched``) or highway-env's own methods in place."""
    with fastsim.patched(patched):
        assert fastsim.installed() == patched and fastsim.highway_env_own() != patched, \
            "the arm does not run what it claims"
        env = make_env(config)
        rng = np.random.default_rng(0)
        seed = 0
        start = time.perf_counter()
        env.reset(seed=seed)
        for _ in range(steps):
            _, _, terminated, truncated, _ = env.step(int(rng.integers(5)))
            if terminated or truncated:
                seed += 1
                env.reset(seed=seed)
        elapsed = time.perf_counter() - start
        env.close()
    return elapsed


def time_batch(config: dict, steps: int, batch: int) -> float:
    """Wall-clock time [s] of ``steps`` policy steps in each of ``batch`` environments."""
    sim = BatchHighway(config, batch, env_id=ENV_ID)
    rng = np.random.default_rng(0)
    next_seed = batch
    start = time.perf_counter()
    sim.reset(list(range(batch)))
    for _ in range(steps):
        _, _, terminated, truncated, _ = sim.step(rng.integers(5, size=batch))
        done = np.flatnonzero(terminated | truncated)
        if len(done):
            sim.reset(list(range(next_seed, next_seed + len(done))), done)
            next_seed += len(done)
    return time.perf_counter() - start


def check_batch_matches(config: dict) -> None:
    """The batch arm simulates the same environment: the first step equals highway-env's."""
    env = make_env(config)
    obs, _ = env.reset(seed=0)
    sim = BatchHighway(config, 1, env_id=ENV_ID)
    assert np.array_equal(sim.reset([0])[0], obs), "batch reset differs from highway-env"
    want = env.step(3)
    got = sim.step([3])
    assert np.array_equal(got[0][0], want[0]) and got[1][0] == want[1], "batch step differs"
    env.close()


def grid_steps() -> dict[str, float]:
    """Policy steps of the paper grid per environment, from results/metrics.csv."""
    totals: dict[str, float] = {}
    with METRICS.open() as handle:
        for row in csv.DictReader(handle):
            if row["metric"] == "steps":
                env = row["config"].split("__")[0]
                totals[env] = totals.get(env, 0.0) + float(row["mean"]) * int(row["n"])
    return totals


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", choices=[*sorted(NAMED_ENVS), "both"], default="both")
    parser.add_argument("--steps", type=int, default=60, help="policy steps per row per timing")
    parser.add_argument("--repeats", type=int, default=2, help="interleaved repeats (best is kept)")
    parser.add_argument("--batches", default="1,16,64,256")
    args = parser.parse_args()
    batches = [int(b) for b in args.batches.split(",")]
    envs = sorted(NAMED_ENVS) if args.env == "both" else [args.env]
    rates: dict[str, dict[str, float]] = {}
    for env_name in envs:
        config = NAMED_ENVS[env_name]
        check_batch_matches(config)
        arms: dict[str, Callable[[], float]] = {
            "highway-env": partial(time_highway_env, config, args.steps, False),
            "highway-env+fastsim": partial(time_highway_env, config, args.steps, True)}
        for b in batches:
            arms[f"batch B={b}"] = partial(time_batch, config, args.steps, b)
        rows = {"highway-env": 1, "highway-env+fastsim": 1, **{f"batch B={b}": b for b in batches}}
        best = dict.fromkeys(arms, float("inf"))
        for _ in range(args.repeats):
            for name, arm in arms.items():
                best[name] = min(best[name], arm())
        rates[env_name] = {name: args.steps * rows[name] / best[name] for name in arms}
        plain, fast = rates[env_name]["highway-env"], rates[env_name]["highway-env+fastsim"]
        print(f"{env_name}: {args.steps} policy steps per environment, best of {args.repeats}")
        for name, rate in rates[env_name].items():
            print(f"  {name:<22} {rate:9.1f} steps/s   x{rate / plain:6.1f} vs highway-env   "
                  f"x{rate / fast:6.1f} vs fastsim")
    if set(envs) == set(NAMED_ENVS) and METRICS.exists():
        steps = grid_steps()
        print("paper grid, simulation only (one core):")
        for name in ("highway-env", "highway-env+fastsim", *(f"batch B={b}" for b in batches)):
            hours = sum(steps[e] / rates[e][name] for e in envs) / 3600
            print(f"  {name:<22} {hours:7.2f} h")


if __name__ == "__main__":
    main()
