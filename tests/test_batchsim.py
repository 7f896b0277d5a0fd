"""record.sim.batchsim against highway-env itself: == on every vehicle, frame, observation and reward.

The default suite runs a small seeded subset; the 200-episodes-per-environment comparison is
``python tests/batchsim_reference.py --env {in-distribution,zero-shot} --policy {random,DQN zip}``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from batchsim_reference import (
    batch_state,
    compare_episodes,
    dqn_actions,
    first_difference,
    load_scene,
    make_reference,
    random_actions,
    reference_state,
    step_both,
)
from highway_env import utils
from highway_env.vehicle.objects import RoadObject

from record.runner.config import DEFAULT_MODEL, RunConfig, Task
from record.runner.run import run_tasks, uses_batch
from record.sim.batchsim import (
    BatchHighway,
    UnsupportedConfigError,
    polygons_intersecting,
    unsupported_reason,
)
from record.sim.envs import IN_DISTRIBUTION, ZERO_SHOT
from scps.errors import FieldError, ScpsError

MODEL = str(DEFAULT_MODEL)


# ------------------------------------------------------------------ the machine facts relied on
@pytest.mark.parametrize("name", ["sin", "cos", "tan", "arctan", "arcsin", "sqrt", "exp"])
def test_vectorised_ufunc_equals_scalar_call(name: str) -> None:
    """highway-env calls these on scalars, the batch on arrays: both must round identically."""
    x = np.random.default_rng(0).uniform(-1, 1, 20000)
    if name in ("sqrt",):
        x = np.abs(x) * 100
    func = getattr(np, name)
    assert np.array_equal(func(x), np.array([func(v) for v in x]))


def test_power_remainder_clip_round_vectorised_equal_scalar() -> None:
    rng = np.random.default_rng(1)
    base, exponent = rng.uniform(0, 3, 20000), rng.uniform(3.5, 4.5, 20000)
    assert np.array_equal(np.power(base, exponent),
                          np.array([np.power(a, b) for a, b in zip(base, exponent, strict=True)]))
    assert np.array_equal(np.power(base * 50, 2), np.array([np.power(a, 2) for a in base * 50]))
    angle = rng.uniform(-20, 20, 20000)
    assert np.array_equal(angle % (2 * np.pi), np.array([float(a) % (2 * np.pi) for a in angle]))
    assert np.array_equal(np.clip(angle, -1, 1), np.array([np.clip(a, -1, 1) for a in angle]))
    assert np.array_equal(np.round(angle), np.array([np.round(a) for a in angle]))


def test_two_vector_dot_and_norm_are_unfused() -> None:
    """np.dot / np.linalg.norm of 2-vectors = a0*b0 + a1*b1 (no FMA) on this machine."""
    rng = np.random.default_rng(2)
    a, b = rng.normal(size=(5000, 2)) * 30, rng.normal(size=(5000, 2))
    assert all(np.dot(p, q) == p[0] * q[0] + p[1] * q[1] for p, q in zip(a, b, strict=True))
    assert all(np.linalg.norm(p) == np.sqrt(p[0] * p[0] + p[1] * p[1]) for p in a)


def test_polygons_intersecting_equals_highway_env() -> None:
    rng = np.random.default_rng(3)
    n, dt = 3000, 1 / 15
    x1, y1 = rng.uniform(0, 1000, n), rng.uniform(0, 12, n)
    x2, y2 = x1 + rng.uniform(-8, 8, n), y1 + rng.uniform(-4, 4, n)
    h1, h2 = rng.normal(0, 0.2, n), rng.normal(0, 0.2, n)
    s1, s2 = rng.uniform(0, 35, n), rng.uniform(0, 35, n)

    def box(x: Any, y: Any, h: Any, s: Any) -> tuple[Any, ...]:
        return x, y, np.cos(h), np.sin(h), s * np.cos(h) * dt, s * np.sin(h) * dt

    got = polygons_intersecting(box(x1, y1, h1, s1), box(x2, y2, h2, s2))
    hits = 0
    for k in range(n):
        shapes = []
        for x, y, h, s in ((x1[k], y1[k], h1[k], s1[k]), (x2[k], y2[k], h2[k], s2[k])):
            vehicle = type("V", (), {"LENGTH": 5.0, "WIDTH": 2.0, "heading": h,
                                     "position": np.array([x, y])})()
            shapes.append((RoadObject.polygon(vehicle),
                           s * np.array([np.cos(h), np.sin(h)]) * dt))
        want = utils.are_polygons_intersecting(shapes[0][0], shapes[1][0], shapes[0][1], shapes[1][1])
        assert (want[0], want[1]) == (got[0][k], got[1][k]), k
        if want[1]:
            hits += 1
            assert np.array_equal(want[2], got[2][k]), k
    assert 500 < hits < n  # both outcomes exercised


# ------------------------------------------------------------------ seeded episodes
def test_in_distribution_random_episodes_identical() -> None:
    seeds = [11, 12, 13]
    counts = compare_episodes("highway-fast-v0", IN_DISTRIBUTION, seeds, random_actions(seeds))
    assert counts["steps"] > 10 and counts["lane_changes"] > 0


def test_in_distribution_dqn_episode_identical() -> None:
    counts = compare_episodes("highway-fast-v0", IN_DISTRIBUTION, [21], dqn_actions(MODEL),
                              max_steps=8)
    assert counts["steps"] == 8


def test_zero_shot_and_highway_v0_identical() -> None:
    seeds = [31, 32]
    compare_episodes("highway-fast-v0", ZERO_SHOT, seeds, random_actions(seeds), max_steps=4)
    small = {**IN_DISTRIBUTION, "vehicles_count": 12, "lanes_count": 3}
    compare_episodes("highway-v0", small, seeds, random_actions(seeds), max_steps=4)


def test_other_frequencies_and_truncation_identical() -> None:
    config = {**IN_DISTRIBUTION, "simulation_frequency": 10, "policy_frequency": 3, "duration": 2,
              "vehicles_count": 10, "vehicles_density": 1.5, "initial_lane_id": 2}
    counts = compare_episodes("highway-fast-v0", config, [41, 42], lambda r, s, o: 1)
    assert counts["steps"] >= 6  # truncated at 2 s = 6 steps unless crashed


def test_roads_with_fewer_vehicles_than_observed_rows_identical() -> None:
    """One to three other vehicles (the observation's missing rows are zeros, as highway-env
    pads them); this crashed the batch simulator before (#24 item 11)."""
    for count in (1, 3):
        config = {**IN_DISTRIBUTION, "vehicles_count": count, "duration": 6}
        counts = compare_episodes("highway-fast-v0", config, [51, 52], random_actions([51, 52]))
        assert counts["steps"] >= 6


def test_batch_rows_are_independent_and_deterministic() -> None:
    config = {**IN_DISTRIBUTION, "vehicles_count": 10}
    runs = []
    for batch_seeds in ([5, 6, 7], [6], [6]):
        sim = BatchHighway(config, len(batch_seeds))
        obs = [sim.reset(batch_seeds)]
        for step in range(4):
            obs.append(sim.step(np.full(len(batch_seeds), (step % 5)))[0])
        runs.append(np.stack(obs)[:, batch_seeds.index(6)])
    assert np.array_equal(runs[0], runs[1]) and np.array_equal(runs[1], runs[2])


# ------------------------------------------------------------------ constructed scenes
def _scene(env_id: str, config: dict[str, Any], vehicles: list[tuple[float, float, float]],
           **extra: Any) -> tuple[BatchHighway, Any]:
    """A reference env with vehicles placed at (x, y, speed), ego first, and a batch copy of it.

    ``extra`` sets per-slot attributes: ``targets`` {slot: lane}, ``timers`` {slot: s}.
    """
    config = {**config, "vehicles_count": len(vehicles) - 1}
    env = make_reference(env_id, config)
    env.reset(seed=0)
    for slot, (v, (x, y, speed)) in enumerate(zip(env.road.vehicles, vehicles, strict=True)):
        v.position = np.array([x, y], dtype=np.float64)
        v.heading, v.speed = 0.0, speed
        v.on_state_update()
        v.target_lane_index = v.lane_index
        if slot:
            v.target_speed = speed + 5.0
            v.timer = extra.get("timers", {}).get(slot, 1.5)
    for slot, lane in extra.get("targets", {}).items():
        v = env.road.vehicles[slot]
        v.target_lane_index = (*v.lane_index[:2], lane)
    sim = BatchHighway(config, 1, env_id=env_id)
    load_scene(sim, 0, env)
    return sim, env


def _run(sim: BatchHighway, env: Any, actions: list[int]) -> None:
    for action in actions:
        step_both(sim, [env], [action])


def test_ties_in_position_identical() -> None:
    """Equal coordinates: the front is the last listed, the rear the first (highway-env's loop)."""
    vehicles = [(100.0, 4.0, 25.0), (130.0, 4.0, 20.0), (130.0, 4.0, 22.0), (100.0, 8.0, 24.0),
                (70.0, 8.0, 26.0), (70.0, 8.0, 23.0), (70.0, 0.0, 25.0), (130.0, 0.0, 21.0)]
    for env_id in ("highway-fast-v0", "highway-v0"):
        sim, env = _scene(env_id, {**IN_DISTRIBUTION, "lanes_count": 3}, vehicles)
        _run(sim, env, [1, 3, 1])


def _conflict(order: list[int]) -> tuple[BatchHighway, Any]:
    # slot a: lane 0 behind a slow vehicle, about to choose lane 1 by MOBIL;
    # slot b: lane 2, already changing into lane 1, 10 m behind slot a
    placed = {1: (200.0, 0.0, 25.0), 2: (190.0, 8.0, 25.0)}
    vehicles = [(100.0, 12.0, 25.0), placed[order[0]], placed[order[1]], (212.0, 0.0, 12.0)]
    changing = 1 + order.index(2)
    return _scene("highway-fast-v0", IN_DISTRIBUTION, vehicles, targets={changing: 1},
                  timers={changing: 0.2, 3: 0.2})


def test_conflicting_lane_changes_follow_highway_env_order() -> None:
    """The abort test reads targets set earlier in the same frame: the slot order matters."""
    outcomes = []
    for order in ([1, 2], [2, 1]):
        sim, env = _conflict(order)
        sim.frame(np.array([1]))  # one frame, then whole steps
        env.action_type.act(1)
        env.road.act()
        env.road.step(1 / env.config["simulation_frequency"])
        env.steps += 1
        assert first_difference(reference_state(env), batch_state(sim, 0)) is None
        outcomes.append(env.road.vehicles[1 + order.index(2)].target_lane_index[2])
        _run(sim, env, [1, 1])
    assert outcomes[0] != outcomes[1]  # the constructed case exercises the order dependence


def test_collisions_identical() -> None:
    vehicles = [(100.0, 4.0, 30.0), (108.0, 4.0, 5.0), (104.0, 8.0, 25.0), (140.0, 4.0, 10.0),
                (141.0, 4.5, 10.0)]
    for env_id in ("highway-fast-v0", "highway-v0"):
        sim, env = _scene(env_id, {**IN_DISTRIBUTION, "lanes_count": 3}, vehicles)
        _run(sim, env, [3, 2])
        assert env.vehicle.crashed and sim.crashed[0, 0]
        if env_id == "highway-v0":
            assert env.road.vehicles[3].crashed


def test_leaving_the_road_identical() -> None:
    """Off the lanes (lateral, end of the road) and the offroad_terminal option."""
    vehicles = [(9960.0, -2.5, 30.0), (9990.0, 0.0, 30.0), (10003.0, 4.0, 20.0),
                (10006.0, 0.0, 20.0), (9975.0, 4.0, 28.0)]
    for config in ({**IN_DISTRIBUTION, "lanes_count": 2},
                   {**IN_DISTRIBUTION, "lanes_count": 2, "offroad_terminal": True}):
        sim, env = _scene("highway-fast-v0", config, vehicles)
        assert not env.vehicle.on_road and not sim.on_road()[0]
        _run(sim, env, [0, 3])


# ------------------------------------------------------------------ configurations
def test_unsupported_configurations_named() -> None:
    assert unsupported_reason("highway-fast-v0", IN_DISTRIBUTION) is None
    assert "observation" in str(unsupported_reason(
        "highway-fast-v0", {"observation": {"type": "OccupancyGrid"}}))
    assert "merge-v0" in str(unsupported_reason("merge-v0", {}))
    with pytest.raises(UnsupportedConfigError, match="controlled_vehicles"):
        BatchHighway({"controlled_vehicles": 2}, 4)


# ------------------------------------------------------------------ scps record integration
@pytest.mark.slow  # records every configuration of a small grid with both simulators
def test_record_logs_byte_identical_whatever_the_simulator(tiny_model: Path, short_env: Path,
                                                           tmp_path: Path) -> None:
    zero_shot_short = tmp_path / "zs.json"
    zero_shot_short.write_text(json.dumps({"lanes_count": 6, "vehicles_count": 50, "duration": 2}))
    configs = [RunConfig(env=str(short_env), model=tiny_model, episodes=3, method="fixed"),
               RunConfig(env=str(short_env), model=tiny_model, episodes=2, sample=True),
               RunConfig(env=str(zero_shot_short), model=tiny_model, episodes=1)]
    outputs: dict[str, list[bytes]] = {}
    for sim, workers in (("highway-env", 1), ("batch", 1), ("auto", 2)):
        tasks = [Task(c, k, tmp_path / sim / f"{n}-exp{k}.mcap")
                 for n, c in enumerate(configs) for k in range(2 if n == 0 else 1)]
        run_tasks(tasks, workers=workers, progress=False, sim=sim)
        outputs[sim] = [t.path.read_bytes() for t in tasks]
    assert outputs["batch"] == outputs["highway-env"]
    assert outputs["auto"] == outputs["highway-env"]
    assert len(set(outputs["batch"])) == len(outputs["batch"])  # distinct tasks, distinct logs


def test_sim_option_falls_back_or_refuses(tmp_path: Path) -> None:
    other = tmp_path / "aggressive.json"
    other.write_text(json.dumps(
        {"other_vehicles_type": "highway_env.vehicle.behavior.AggressiveVehicle"}))
    assert uses_batch("in-distribution", "auto") and uses_batch("zero-shot", "batch")
    assert not uses_batch("in-distribution", "highway-env")
    assert not uses_batch(str(other), "auto")
    with pytest.raises(ScpsError, match="other_vehicles_type must be IDMVehicle"):
        uses_batch(str(other), "batch")
    with pytest.raises(FieldError, match="^sim must be one of auto, batch, highway-env, got 'fast'$"):
        uses_batch("in-distribution", "fast")
