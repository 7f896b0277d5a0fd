"""Throughput of ``scps replay``'s batched re-shaping and re-costing against the per-step path.

Usage::

    python benchmarks/bench_replay.py [LOG] [--states 1000000] [--steps 200000]

Without LOG it records a small log first (5 episodes of 15 s on the in-distribution road, with
an untrained DQN: near-uniform distributions, so almost every state needs the adaptive solver,
the slowest branch). The log's steps are tiled to the requested sizes. Goals: re-shaping at least
1M states/s and re-costing at least 100k steps/s; the ratios compare with calling
``scps.shaping.shape`` / ``record.sim.scenes.recost`` step by step.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from record.logs.logread import read_columns
from record.sim.scenes import recost
from replay.reshape import ReplaySettings, logged_costs, logged_settings, reshape
from replay.selection import Columns, take_steps
from scps.profiles import load_profile
from scps.shaping import shape

RESHAPE_GOAL = 1_000_000
RECOST_GOAL = 100_000


def record_small_log(directory: Path) -> Path:
    """Record 5 x 15 s episodes with an untrained DQN; returns the log."""
    import torch
    from stable_baselines3 import DQN

    from record.runner.config import RunConfig, Task
    from record.runner.run import run_tasks
    from record.sim.envs import make_env, resolve_env

    env_file = directory / "env.json"
    env_file.write_text(json.dumps({"duration": 15}))
    torch.manual_seed(0)
    env = make_env(resolve_env(str(env_file))[1])
    model = directory / "dqn.zip"
    DQN("MlpPolicy", env, policy_kwargs={"net_arch": [16]}, seed=0, device="cpu").save(model)
    env.close()
    log = directory / "bench.mcap"
    run_tasks([Task(RunConfig(env=str(env_file), model=model, episodes=5), 0, log)],
              progress=False)
    return log


def best_rate(count: int, work: Callable[[], object], repeats: int = 3) -> float:
    """``count`` items divided by the best wall time of ``repeats`` runs of ``work``."""
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        work()
        best = min(best, time.perf_counter() - start)
    return count / best


def tiled(columns: Columns, count: int) -> Columns:
    """The log's steps repeated up to ``count`` steps (ragged scene columns included)."""
    return take_steps(columns, np.resize(np.arange(len(columns["step"])), count))


def bench_reshape(columns: Columns, settings: ReplaySettings, states: int,
                  per_step: int) -> tuple[float, float]:
    """States/s of one batched call over ``states`` states and of per-state calls."""
    many = tiled(columns, states)
    costs = logged_costs(many)
    base = many["probs_base"]
    batched = best_rate(states, lambda: reshape(base, costs, settings))

    def step_by_step() -> None:
        for i in range(per_step):
            shape(base[i], cost=costs.cost[i], violation=costs.violation[i],
                  method=settings.method, delta=settings.delta, beta=settings.beta,
                  filter=settings.filter)

    return batched, best_rate(per_step, step_by_step, repeats=1)


def bench_recost(columns: Columns, profile_name: str, steps: int,
                 per_step: int) -> tuple[float, float]:
    """Steps/s of one batched recost over ``steps`` steps and of per-step calls."""
    profile = load_profile(profile_name)
    many = tiled(columns, steps)
    batched = best_rate(steps, lambda: recost(many, profile))
    singles = [take_steps(many, [i]) for i in range(per_step)]

    def step_by_step() -> None:
        for one in singles:
            recost(one, profile)

    return batched, best_rate(per_step, step_by_step, repeats=1)


def main() -> None:
    """Run both benchmarks and print rates and ratios."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("log", nargs="?", type=Path, help="an SCPS log (default: record one)")
    parser.add_argument("--states", type=int, default=1_000_000, help="states to re-shape")
    parser.add_argument("--steps", type=int, default=200_000, help="steps to re-cost")
    parser.add_argument("--per-step", type=int, default=2_000, help="steps of the per-step path")
    parser.add_argument("--profile", default="efficient", help="profile to re-cost with")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        log = args.log or record_small_log(Path(tmp))
        contents, columns = read_columns(log)
    settings = logged_settings(contents.metadata)
    branches = np.bincount(columns["branch"], minlength=7).tolist()
    print(f"log: {log} ({len(columns['step'])} steps, method {settings.method}, "
          f"delta {settings.delta:g}, logged branch counts {branches})")
    fast, slow = bench_reshape(columns, settings, args.states, args.per_step)
    print(f"re-shaping: {fast:,.0f} states/s batched ({args.states:,} states, one call), "
          f"{slow:,.0f} states/s per step, ratio {fast / slow:,.0f}x "
          f"(goal {RESHAPE_GOAL:,}: {'met' if fast >= RESHAPE_GOAL else 'NOT met'})")
    fast, slow = bench_recost(columns, args.profile, args.steps, min(args.per_step, 500))
    print(f"re-costing: {fast:,.0f} steps/s batched ({args.steps:,} steps, profile "
          f"{args.profile}), {slow:,.0f} steps/s per step, ratio {fast / slow:,.0f}x "
          f"(goal {RECOST_GOAL:,}: {'met' if fast >= RECOST_GOAL else 'NOT met'})")


if __name__ == "__main__":
    main()
