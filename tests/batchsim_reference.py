"""highway-env itself as the reference of :mod:`record.sim.batchsim`: frame-by-frame comparisons.

:func:`compare_episodes` runs highway-env (one environment object per batch row) and a
:class:`record.sim.batchsim.BatchHighway` side by side, one simulation frame at a time, and reports the
first difference of any vehicle's position, heading, speed, lane, target lane, crashed flag, or of
the observation, reward, terminated or truncated (compared with ``==``, NaN-free).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from record.sim.batchsim import BatchHighway


def make_reference(env_id: str, overrides: dict[str, Any]) -> Any:
    """A highway-env environment, unwrapped (highway-env as the caller has it: it is stepped
    with record.sim.fastsim only inside :func:`compare_episodes`)."""
    import gymnasium as gym
    import highway_env  # noqa: F401

    return gym.make(env_id, config=dict(overrides)).unwrapped


def reference_state(env: Any) -> dict[str, np.ndarray]:
    """The per-vehicle state of a highway-env environment, (V,) arrays."""
    vs = env.road.vehicles
    return {
        "x": np.array([v.position[0] for v in vs]), "y": np.array([v.position[1] for v in vs]),
        "heading": np.array([v.heading for v in vs], dtype=np.float64),
        "speed": np.array([v.speed for v in vs], dtype=np.float64),
        "lane": np.array([v.lane_index[2] for v in vs]),
        "target_lane": np.array([v.target_lane_index[2] for v in vs]),
        "crashed": np.array([v.crashed for v in vs]),
    }


def batch_state(sim: BatchHighway, b: int) -> dict[str, np.ndarray]:
    """The same fields of batch row ``b``."""
    return {"x": sim.x[b], "y": sim.y[b], "heading": sim.heading[b], "speed": sim.speed[b],
            "lane": sim.lane[b], "target_lane": sim.target_lane[b], "crashed": sim.crashed[b]}


def load_scene(sim: BatchHighway, b: int, env: Any) -> None:
    """Copy a (possibly hand-constructed) highway-env scene into batch row ``b``.

    Args:
        sim: the batch simulator; its vehicle count must equal ``len(env.road.vehicles)``.
        b: the row.
        env: an unwrapped highway-env environment, ego first in ``road.vehicles``.
    """
    vs = env.road.vehicles
    if len(vs) != sim.n_vehicles:
        raise ValueError(f"scene has {len(vs)} vehicles, the batch {sim.n_vehicles}")
    for slot, v in enumerate(vs):
        sim.x[b, slot], sim.y[b, slot] = v.position
        sim.heading[b, slot], sim.speed[b, slot] = v.heading, v.speed
        sim.lane[b, slot], sim.target_lane[b, slot] = v.lane_index[2], v.target_lane_index[2]
        sim.target_speed[b, slot] = v.target_speed
        sim.delta[b, slot] = getattr(v, "DELTA", sim.delta[b, slot])
        sim.timer[b, slot] = getattr(v, "timer", 0.0)
        sim.crashed[b, slot] = v.crashed
        sim.has_impact[b, slot] = v.impact is not None
        sim.impact[b, slot] = v.impact if v.impact is not None else 0.0
        sim.steering[b, slot] = v.action["steering"]
        sim.acceleration[b, slot] = v.action["acceleration"]
    sim.speed_index[b] = env.vehicle.speed_index
    sim.time[b], sim.steps[b] = env.time, env.steps


def step_both(sim: BatchHighway, refs: list[Any], actions: list[int]) -> None:
    """One policy step in the batch and in each reference env; raise on the first difference."""
    sim.time = sim.time + 1 / sim.config["policy_frequency"]
    for env in refs:
        env.time += 1 / env.config["policy_frequency"]
    for frame in range(sim.frames):
        sim.frame(np.asarray(actions))
        for b, env in enumerate(refs):
            if env.steps % sim.frames == 0:
                env.action_type.act(actions[b])
            env.road.act()
            env.road.step(1 / env.config["simulation_frequency"])
            env.steps += 1
            _check(first_difference(reference_state(env), batch_state(sim, b)), b, -1, 0, frame)
    obs_b, reward_b = sim.observe(), sim.reward()
    for b, env in enumerate(refs):
        want = {"obs": env.observation_type.observe(), "reward": np.float64(env._reward(actions[b])),
                "on_road": env.vehicle.on_road, "terminated": bool(env._is_terminated())}
        got = {"obs": obs_b[b], "reward": reward_b[b], "on_road": sim.on_road()[b],
               "terminated": bool(sim.crashed[b, 0] | (bool(sim.config["offroad_terminal"])
                                                        & ~sim.on_road()[b]))}
        _check(first_difference(want, got), b, -1, 0, sim.frames)


def first_difference(ref: dict[str, np.ndarray], got: dict[str, np.ndarray]) -> str | None:
    """The first field that is not bit-identical (``==`` elementwise, same shape), or None."""
    for name, want in ref.items():
        have = np.asarray(got[name])
        want = np.asarray(want)
        if want.shape != have.shape or not np.array_equal(want, have):
            bad = (np.flatnonzero(want.ravel() != have.ravel()) if want.shape == have.shape
                   else np.zeros(0, dtype=np.int64))
            where = f" at {bad[:5].tolist()}" if len(bad) else ""
            first = (f": {want.ravel()[bad[0]]!r} vs {have.ravel()[bad[0]]!r}"
                     if len(bad) else f": shapes {want.shape} vs {have.shape}")
            return f"{name}{where}{first}"
    return None


def compare_episodes(env_id: str, overrides: dict[str, Any], seeds: list[int],
                     choose: Callable[[int, int, np.ndarray], int],
                     max_steps: int | None = None) -> dict[str, int]:
    """Run ``len(seeds)`` episodes in highway-env and in one batch; raise on the first difference.

    highway-env runs with record.sim.fastsim installed for the call (it is bit-exact with the
    original, ``tests/test_fastsim.py``); the state before the call is restored after it.

    Args:
        env_id: ``highway-fast-v0`` or ``highway-v0``.
        overrides: the config overrides.
        seeds: one reset seed per batch row.
        choose: ``choose(row, step, observation) -> action`` (the same for both simulators).
        max_steps: stop after this many policy steps (default: until every episode ended).

    Returns:
        Counts: ``frames`` and ``steps`` compared, ``crashes`` and ``lane_changes`` seen.

    Raises:
        AssertionError: naming the row, seed, step, frame and field of the first difference.
    """
    from record.sim import fastsim

    with fastsim.patched():
        return _compare(env_id, overrides, seeds, choose, max_steps)


def _compare(env_id: str, overrides: dict[str, Any], seeds: list[int],
             choose: Callable[[int, int, np.ndarray], int],
             max_steps: int | None) -> dict[str, int]:
    sim = BatchHighway(overrides, len(seeds), env_id=env_id)
    refs = [make_reference(env_id, overrides) for _ in seeds]
    obs_b = sim.reset(seeds)
    counts = {"frames": 0, "steps": 0, "crashes": 0, "lane_changes": 0}
    for b, (env, seed) in enumerate(zip(refs, seeds, strict=True)):
        obs, _ = env.reset(seed=seed)
        _check(first_difference(reference_state(env), batch_state(sim, b)), b, seed, 0, -1)
        _check(first_difference({"obs": obs}, {"obs": obs_b[b]}), b, seed, 0, -1)
    alive = np.ones(len(seeds), dtype=bool)
    step = 0
    while alive.any() and (max_steps is None or step < max_steps):
        actions = np.array([choose(b, step, obs_b[b]) for b in range(len(seeds))])
        sim.time = sim.time + 1 / sim.config["policy_frequency"]
        for env in refs:
            env.time += 1 / env.config["policy_frequency"]
        for frame in range(sim.frames):
            sim.frame(actions)
            for b, env in enumerate(refs):
                if not alive[b]:
                    continue
                before = [v.target_lane_index for v in env.road.vehicles]
                if env.steps % sim.frames == 0:
                    env.action_type.act(actions[b])
                env.road.act()
                env.road.step(1 / env.config["simulation_frequency"])
                env.steps += 1
                counts["frames"] += 1
                counts["lane_changes"] += sum(
                    a != v.target_lane_index for a, v in zip(before, env.road.vehicles, strict=True))
                _check(first_difference(reference_state(env), batch_state(sim, b)),
                       b, seeds[b], step, frame)
        obs_b = sim.observe()
        reward_b = sim.reward()
        terminated_b = sim.crashed[:, 0] | (bool(sim.config["offroad_terminal"]) & ~sim.on_road())
        truncated_b = sim.time >= sim.config["duration"]
        for b, env in enumerate(refs):
            if not alive[b]:
                continue
            obs = env.observation_type.observe()
            want = {"obs": obs, "reward": np.float64(env._reward(actions[b])),
                    "terminated": bool(env._is_terminated()), "truncated": bool(env._is_truncated())}
            got = {"obs": obs_b[b], "reward": reward_b[b], "terminated": bool(terminated_b[b]),
                   "truncated": bool(truncated_b[b])}
            _check(first_difference(want, got), b, seeds[b], step, sim.frames)
            counts["steps"] += 1
            if want["terminated"] or want["truncated"]:
                alive[b] = False
                counts["crashes"] += int(env.vehicle.crashed)
        step += 1
    return counts


def _check(difference: str | None, row: int, seed: int, step: int, frame: int) -> None:
    if difference is not None:
        raise AssertionError(f"row {row} seed {seed} step {step} frame {frame}: {difference}")


def random_actions(seeds: list[int]) -> Callable[[int, int, np.ndarray], int]:
    """Uniform random DiscreteMetaAction indexes, seeded per (episode seed, step)."""
    return lambda row, step, obs: int(np.random.default_rng([seeds[row], step]).integers(5))


def dqn_actions(model: str) -> Callable[[int, int, np.ndarray], int]:
    """The arg-max action of an SB3 DQN zip (``record.agents.policy``) on each observation."""
    from record.agents.policy import load_policy

    policy = load_policy(model)
    return lambda row, step, obs: int(np.argmax(policy.q_values(obs)))


def main(argv: list[str] | None = None) -> int:
    """Compare highway-env and the batch simulator on many seeded episodes (slow; see --help)."""
    import argparse
    import time

    from record.sim.envs import ENV_ID, resolve_env

    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--env", default="in-distribution")
    parser.add_argument("--env-id", default=ENV_ID)
    parser.add_argument("--policy", default="random", help="'random' or the path of a DQN zip")
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--batch", type=int, default=10, help="episodes compared per batch")
    args = parser.parse_args(argv)
    _, overrides = resolve_env(args.env)
    totals: dict[str, int] = {}
    start = time.perf_counter()
    for first in range(args.first_seed, args.first_seed + args.episodes, args.batch):
        seeds = list(range(first, min(first + args.batch, args.first_seed + args.episodes)))
        choose = random_actions(seeds) if args.policy == "random" else dqn_actions(args.policy)
        counts = compare_episodes(args.env_id, overrides, seeds, choose)
        for key, value in counts.items():
            totals[key] = totals.get(key, 0) + value
        print(f"seeds {seeds[0]}..{seeds[-1]}: identical {counts}", flush=True)
    print(f"{args.env_id} {args.env} policy={args.policy} episodes={args.episodes} "
          f"first_seed={args.first_seed}: all identical, {totals} "
          f"({time.perf_counter() - start:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
