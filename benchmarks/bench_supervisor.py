"""scps.Supervisor speed: decide latency, decide_batch throughput, overhead in a user's loop.

Run from the repository root: ``python benchmarks/bench_supervisor.py``. Prints

* ``decide`` latency per state (one state per call) on the shipped fixture's scenes;
* ``decide_batch`` throughput at B = 64 and B = 1024, as a ratio against the per-state rate;
* the supervision overhead in a user loop (``scene_from_env`` + the agent + ``decide``) as a share
  of one highway-fast-v0 step (in-distribution config, the shipped DQN), both measured in the same
  loop, interleaved, with highway-env as it comes (``--fastsim``: with ``record.sim.fastsim``
  installed, which makes env.step about 1.8x faster and so the share larger). Goal: at most 5 %.

Each arm checks that it computes what it claims (batched rows equal per-state decisions in every
field; the loop's three timed parts give ``SupervisedPolicy.act``'s decision, whose action the
environment executes). Per step, the best round's supervision (split into the three parts) is
set against the best round's env.step.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from timing import best_times_interleaved  # benchmarks/timing.py (the script's directory)

from record.agents.policy import load_agent
from record.logs.logread import read_columns
from record.runner.config import DEFAULT_MODEL
from record.runner.supervised import SupervisedPolicy
from record.sim import fastsim
from record.sim.envs import IN_DISTRIBUTION, make_env
from record.sim.scenes import scene_from_env, scenes_from_columns
from scps.scene import SceneBatch
from scps.supervisor import Decision, Supervisor

FIXTURE = Path(__file__).resolve().parents[1] / "tests" / "fixtures" / \
    "in-distribution_adaptive_cautious_3ep.mcap"


def _tile(scenes: SceneBatch, q: np.ndarray, size: int) -> tuple[SceneBatch, np.ndarray]:
    index = np.arange(size) % len(scenes)
    return scenes.take(index), q[index]


def _same_decision(a: Decision, b: Decision) -> bool:
    """Every field of two single decisions equal (NaN where NaN)."""
    for field in dataclasses.fields(Decision):
        x, y = getattr(a, field.name), getattr(b, field.name)
        pairs = [(x[k], y[k]) for k in x] if isinstance(x, dict) else [(x, y)]
        if isinstance(x, dict) and list(x) != list(y):
            return False
        if not all(np.array_equal(u, v, equal_nan=True) for u, v in pairs):
            return False
    return True


def bench_decide(supervisor: Supervisor, repeats: int) -> None:
    """Per-state latency and batched throughput on logged scenes."""
    _, columns = read_columns(FIXTURE)
    scenes, q = scenes_from_columns(columns), np.asarray(columns["q_values"])
    one = [scenes[t] for t in range(len(scenes))]
    batches = {b: _tile(scenes, q, b) for b in (64, 1024)}
    # each arm computes what it claims: a batch's rows are the per-state decisions, every field
    per_state = [supervisor.decide(one[t], q_values=q[t]) for t in range(len(one))]
    for size, (batch_scenes, batch_q) in batches.items():
        batch = supervisor.decide_batch(batch_scenes, q_values=batch_q)
        assert len(batch) == size
        assert all(_same_decision(batch[t], per_state[t % len(one)]) for t in range(size))

    def decide_all() -> None:
        for t in range(len(one)):
            supervisor.decide(one[t], q_values=q[t])

    def batched(size: int) -> Callable[[], object]:
        batch_scenes, batch_q = batches[size]
        return lambda: supervisor.decide_batch(batch_scenes, q_values=batch_q)

    arms: dict[str, Callable[[], object]] = {"decide": decide_all}
    for size in batches:
        arms[f"decide_batch B={size}"] = batched(size)
    best = best_times_interleaved(arms, repeats)
    per_state_rate = len(one) / best["decide"]
    print(f"decide: {best['decide'] / len(one) * 1e6:.0f} us per state "
          f"({per_state_rate:.0f} states/s, {len(one)} logged states)")
    for size in batches:
        rate = size / best[f"decide_batch B={size}"]
        print(f"decide_batch B={size}: {rate:.0f} states/s = {rate / per_state_rate:.1f}x "
              "the per-state rate")


PARTS = ("scene_from_env", "agent", "decide")


def bench_loop(supervisor: Supervisor, steps: int, rounds: int) -> None:
    """Supervision time against highway-fast-v0 step time, in the same loop.

    The loop runs :meth:`SupervisedPolicy.act`'s three parts one after the other, timing each;
    every step it checks that they give act's decision and that the env executes its action.
    """
    env = make_env(IN_DISTRIBUTION)
    agent = load_agent(DEFAULT_MODEL)
    policy = SupervisedPolicy(agent, supervisor)
    best_env, best_parts = float("inf"), dict.fromkeys(PARTS, float("inf"))
    for round_index in range(rounds):
        env_s, part_s = 0.0, dict.fromkeys(PARTS, 0.0)
        obs, _ = env.reset(seed=round_index)
        taken = 0
        for _ in range(steps):
            marks = [time.perf_counter()]
            scene = scene_from_env(env)
            marks.append(time.perf_counter())
            output = agent(obs)
            marks.append(time.perf_counter())
            decision = (supervisor.decide(scene, q_values=output) if agent.output == "q_values"
                        else supervisor.decide(scene, probs=output))
            marks.append(time.perf_counter())
            obs_before = obs
            obs, _, terminated, truncated, _ = env.step(decision.action)
            marks.append(time.perf_counter())
            for part, start, end in zip(PARTS, marks, marks[1:], strict=False):
                part_s[part] += end - start
            env_s, taken = env_s + marks[-1] - marks[-2], taken + 1
            # the parts are SupervisedPolicy.act (re-run on the state before the step)
            assert _same_decision(decision, policy.decide(obs_before, scene))
            if terminated or truncated:
                obs, _ = env.reset(seed=1000 + round_index * steps + taken)
        best_env = min(best_env, env_s / taken)
        if sum(part_s.values()) / taken < sum(best_parts.values()):
            best_parts = {part: part_s[part] / taken for part in PARTS}
    supervision = sum(best_parts.values())
    split = ", ".join(f"{part} {best_parts[part] * 1e3:.2f}" for part in PARTS)
    print(f"user loop: env.step {best_env * 1e3:.2f} ms, supervision {supervision * 1e3:.2f} ms "
          f"({split} ms) = {supervision / best_env * 100:.1f} % of a step (goal <= 5 %)")


def main() -> None:
    """Run both benchmarks."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--fastsim", action="store_true",
                        help="time the loop with record.sim.fastsim installed (a faster env.step, so "
                             "a larger share for supervision); default: highway-env as it comes")
    args = parser.parse_args()
    supervisor = Supervisor("cautious", method="adaptive", delta=0.1)
    bench_decide(supervisor, args.repeats)
    with fastsim.patched(args.fastsim):
        assert fastsim.installed() == args.fastsim
        assert fastsim.highway_env_own() != args.fastsim
        print(f"highway-env {'with' if args.fastsim else 'without'} record.sim.fastsim")
        bench_loop(supervisor, args.steps, args.rounds)


if __name__ == "__main__":
    main()
