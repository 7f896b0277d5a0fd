"""Training throughput on the batch simulator against highway-env.

Usage::

    python benchmarks/bench_train.py [--ppo-timesteps 8192] [--baseline-timesteps 512]
                                     [--n-envs 64] [--dqn-timesteps 600] [--skip-dqn]

Part 1, SB3 PPO, environment steps per second of ``PPO.learn`` (collection and updates, the
same PPO settings per environment): our :class:`record.sim.vecenv.BatchHighwayVecEnv` with
``--n-envs`` environments in this one process against ``SubprocVecEnv`` over highway-env with 2
processes (the machine's cores), plain highway-env as a user installs it. Goal: >= 20x.

Part 2, the paper's DQN (``scps train``'s defaults, Table 4, n_envs = 1): wall time of
``--dqn-timesteps`` steps of training with the batch simulator against highway-env, with and
without record.sim.fastsim (``scps train --sim highway-env`` installs it). The three runs must
give the same model (asserted: they train on the same transitions).

Each arm is checked to run what it claims before its number is printed (the environment class
behind each VecEnv, the process count, fastsim installed or not).
"""

from __future__ import annotations

import argparse
import tempfile
import time
import zipfile
from pathlib import Path
from typing import Any

from record.sim import fastsim
from record.sim.envs import IN_DISTRIBUTION

PPO_SETTINGS: dict[str, Any] = {"n_epochs": 1, "device": "cpu", "seed": 0, "verbose": 0}


def _highway_env() -> Any:
    from record.sim.envs import make_env

    return make_env(IN_DISTRIBUTION)


def ppo_steps_per_s(env: Any, timesteps: int, n_steps: int) -> float:
    """Environment steps per second of ``PPO.learn(timesteps)`` on ``env``."""
    from stable_baselines3 import PPO

    model = PPO("MlpPolicy", env, n_steps=n_steps, batch_size=min(256, n_steps * env.num_envs),
                **PPO_SETTINGS)
    start = time.perf_counter()
    model.learn(total_timesteps=timesteps)
    elapsed = time.perf_counter() - start
    assert model.num_timesteps >= timesteps
    return model.num_timesteps / elapsed


def part_ppo(args: argparse.Namespace) -> None:
    from stable_baselines3.common.vec_env import SubprocVecEnv

    from record.sim.vecenv import BatchHighwayVecEnv

    ours = BatchHighwayVecEnv(args.n_envs, config=IN_DISTRIBUTION)
    assert type(ours.rows.sim).__name__ == "BatchHighway" and ours.num_envs == args.n_envs
    baseline = SubprocVecEnv([_highway_env, _highway_env])
    kinds = {type(u).__name__ for u in baseline.get_attr("unwrapped")}
    assert baseline.num_envs == 2 and len(baseline.processes) == 2 and kinds == {"HighwayEnvFast"}, \
        "the baseline does not run highway-env in 2 processes"
    assert baseline.env_method("__getattribute__", "spec")[0].id == "highway-fast-v0"
    ours_rate = ppo_steps_per_s(ours, args.ppo_timesteps, n_steps=max(1, 2048 // args.n_envs))
    base_rate = ppo_steps_per_s(baseline, args.baseline_timesteps, n_steps=64)
    baseline.close()
    print(f"PPO env steps/s: BatchHighwayVecEnv x{args.n_envs} (1 process) {ours_rate:,.0f}; "
          f"SubprocVecEnv x2 over highway-env {base_rate:,.1f}; ratio {ours_rate / base_rate:,.1f}x "
          f"(goal >= 20x)")


def _weights(model: Path) -> bytes:
    with zipfile.ZipFile(model) as archive:
        return archive.read("policy.pth")


def part_dqn(args: argparse.Namespace) -> None:
    from record.agents.train import TrainConfig, train

    times: dict[str, float] = {}
    weights: dict[str, bytes] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for arm, sim, patched in (("batch", "batch", False), ("highway-env + fastsim", "highway-env", True),
                                  ("highway-env", "highway-env", False)):
            config = TrainConfig(out=Path(tmp) / arm.replace(" ", ""), timesteps=args.dqn_timesteps,
                                 checkpoint_every=10 * args.dqn_timesteps)
            assert config.n_envs == 1
            with fastsim.patched(patched):
                assert fastsim.installed() == patched
                start = time.perf_counter()
                weights[arm] = _weights(train(config, sim=sim))
                times[arm] = time.perf_counter() - start
    assert len(set(weights.values())) == 1, "the arms did not train the same model"
    base = times["batch"]
    print(f"DQN (Table 4, n_envs=1, {args.dqn_timesteps} timesteps, same model in every arm): "
          + "; ".join(f"{arm} {t:.1f} s ({t / base:.2f}x the batch)" for arm, t in times.items()))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ppo-timesteps", type=int, default=8192)
    parser.add_argument("--baseline-timesteps", type=int, default=512)
    parser.add_argument("--n-envs", type=int, default=64)
    parser.add_argument("--dqn-timesteps", type=int, default=600)
    parser.add_argument("--skip-dqn", action="store_true")
    args = parser.parse_args()
    part_ppo(args)
    if not args.skip_dqn:
        part_dqn(args)


if __name__ == "__main__":
    main()
