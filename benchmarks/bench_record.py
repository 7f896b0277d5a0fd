"""Recording overhead and parallel scaling, measured against baselines in the same run.

1. Overhead: the same episodes (same seeds) driven by the bare greedy DQN (Q-network + env.step,
   nothing else) and by the full recorder (scene extraction, costs, shaping, protobuf + MCAP
   logging). The recorder runs the ``unsupervised`` method, which takes exactly the greedy
   actions, so both drive identical trajectories and the difference is pure overhead. The
   adaptive method's cost per step is printed too (its trajectories differ, so per step).
2. Scaling: episodes/s of ``run_tasks`` with 1 and 2 workers on the same episodes.

Both run highway-env as ``scps record`` does: with ``record.sim.fastsim`` unless ``SCPS_FASTSIM=0``.

Usage: python benchmarks/bench_record.py [--model PATH] [--episodes N]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from record.agents.policy import load_policy
from record.logs.logfile import LogWriter
from record.runner.config import DEFAULT_MODEL, RunConfig, Task, episode_seed
from record.runner.rollout import simulate_episode, supervisor_for
from record.runner.run import run_metadata, run_tasks
from record.sim.envs import IN_DISTRIBUTION, fast_sim_enabled, make_env


def bare_greedy(env: object, policy: object, seeds: list[int]) -> tuple[float, int]:
    """Seconds and steps for the bare greedy DQN over ``seeds``."""
    steps, start = 0, time.perf_counter()
    for seed in seeds:
        obs, _ = env.reset(seed=seed)  # type: ignore[attr-defined]
        done = False
        while not done:
            action = int(np.argmax(policy.q_values(obs)))  # type: ignore[attr-defined]
            obs, _, terminated, truncated, _ = env.step(action)  # type: ignore[attr-defined]
            done, steps = terminated or truncated, steps + 1
    return time.perf_counter() - start, steps


def recorded(env: object, policy: object, config: RunConfig, episodes: int,
             out: Path) -> tuple[float, int]:
    """Seconds and steps for the full recorder (simulation + logging) over the episodes."""
    task = Task(config, 0, out)
    supervisor = supervisor_for(config)
    steps, start = 0, time.perf_counter()
    with LogWriter(out, run_metadata(task, policy.sha256)) as log:  # type: ignore[attr-defined]
        for episode in range(episodes):
            record = simulate_episode(env, policy, supervisor, task, episode)
            log.write_episode(record)
            steps += int(record.summary["length"])
        log.mark_complete()
    return time.perf_counter() - start, steps


def main() -> None:
    """Run both benchmarks (highway-env patched as ``scps record`` has it) and print the ratios."""
    from record.sim import fastsim

    with fastsim.patched(fast_sim_enabled()):
        assert fastsim.installed() == fast_sim_enabled()
        print(f"record.sim.fastsim installed: {fastsim.installed()}")
        _measure()


def _measure() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--scaling-episodes", type=int, default=30,
                        help="episodes for the workers comparison (process start-up included)")
    args = parser.parse_args()
    import torch

    torch.set_num_threads(1)
    env, policy = make_env(IN_DISTRIBUTION), load_policy(args.model)
    config = RunConfig(model=args.model, episodes=args.episodes, method="unsupervised")
    seeds = [episode_seed(config.base_seed, 0, e) for e in range(args.episodes)]
    with tempfile.TemporaryDirectory() as tmp:
        # alternate the two measurements and keep each one's best round: the machine is noisy
        bare_s = full_s = adapt_s = float("inf")
        for round_index in range(args.rounds):
            bare = bare_greedy(env, policy, seeds)
            full = recorded(env, policy, config, args.episodes, Path(tmp) / f"u{round_index}.mcap")
            adapt = recorded(env, policy, config.with_(method="adaptive"), args.episodes,
                             Path(tmp) / f"a{round_index}.mcap")
            bare_s, full_s, adapt_s = min(bare_s, bare[0]), min(full_s, full[0]), min(adapt_s, adapt[0])
            bare_steps, full_steps, adapt_steps = bare[1], full[1], adapt[1]
        assert bare_steps == full_steps, "unsupervised must replay the greedy trajectories"
        print(f"bare greedy DQN      : {bare_steps} steps, {1e3 * bare_s / bare_steps:.2f} ms/step")
        print(f"recorder unsupervised: {full_steps} steps, {1e3 * full_s / full_steps:.2f} ms/step")
        print(f"recorder adaptive    : {adapt_steps} steps, {1e3 * adapt_s / adapt_steps:.2f} ms/step")
        print(f"overhead (same episodes, best of {args.rounds}): "
              f"{100 * (full_s / bare_s - 1):+.1f} % of the bare step")
        print(f"overhead adaptive (per step): "
              f"{100 * ((adapt_s / adapt_steps) / (bare_s / bare_steps) - 1):+.1f} %")
        rates = {}
        for workers in (1, 2):
            scaled = config.with_(method="adaptive", episodes=args.scaling_episodes)
            tasks = [Task(scaled, 0, Path(tmp) / f"w{workers}.mcap")]
            start = time.perf_counter()
            run_tasks(tasks, workers=workers, progress=False)
            rates[workers] = args.scaling_episodes / (time.perf_counter() - start)
            print(f"workers={workers}: {rates[workers]:.2f} episodes/s")
        print(f"scaling 2 workers / 1 worker: {rates[2] / rates[1]:.2f}x")


if __name__ == "__main__":
    main()
