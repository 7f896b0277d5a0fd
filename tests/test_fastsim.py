"""``record.sim.fastsim`` must not change any simulation result, bit for bit, and is only ever installed
explicitly: by the ``scps record`` / ``scps train`` commands or a caller's ``fastsim.patched()``."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle

from record.runner.config import RunConfig, Task
from record.runner.run import record_task
from record.sim import fastsim
from record.sim.envs import IN_DISTRIBUTION, ZERO_SHOT, fast_sim_installed, make_env
from scps.cli import main

STEPS = 8
SEEDS = (3, 11)


@pytest.fixture(autouse=True)
def _unpatched() -> Iterator[None]:
    fastsim.uninstall()
    yield
    fastsim.uninstall()


def _vehicles(env: Any) -> list[tuple[Any, ...]]:
    """Every vehicle's state: position, speed, heading, lane, target lane, crashed, last command."""
    return [
        (
            v.position.copy(),
            np.float64(v.speed),
            np.float64(v.heading),
            v.lane_index,
            getattr(v, "target_lane_index", None),
            v.crashed,
            np.array([v.action.get("steering", np.nan), v.action.get("acceleration", np.nan)], dtype=float),
        )
        for v in env.unwrapped.road.vehicles
    ]


def _rollout(config: dict[str, Any], seed: int, patched: bool) -> list[dict[str, Any]]:
    """:func:`_steps` in a new environment, with or without the patches."""
    with fastsim.patched(patched):
        assert fastsim.installed() == patched
        return _steps(make_env(config), seed)


def _steps(env: Any, seed: int) -> list[dict[str, Any]]:
    """Reset with ``seed`` and take STEPS seeded random actions; the record after each."""
    obs, _ = env.reset(seed=seed)
    actions = np.random.default_rng(seed).integers(env.action_space.n, size=STEPS)
    records = [{"obs": obs, "vehicles": _vehicles(env)}]
    for action in actions:
        obs, reward, terminated, truncated, info = env.step(int(action))
        records.append(
            {
                "obs": obs,
                "reward": np.float64(reward),
                "done": (terminated, truncated, info["crashed"]),
                "vehicles": _vehicles(env),
            }
        )
        if terminated or truncated:
            break
    env.close()
    return records


def _assert_same(expected: Any, actual: Any) -> None:
    """Exact equality of nested records (arrays: same shape, dtype and values, NaN == NaN)."""
    if isinstance(expected, dict):
        assert expected.keys() == actual.keys()
        for key in expected:
            _assert_same(expected[key], actual[key])
    elif isinstance(expected, list | tuple) and not isinstance(expected, str):
        assert type(expected) is type(actual) and len(expected) == len(actual)
        for e, a in zip(expected, actual, strict=True):
            _assert_same(e, a)
    elif isinstance(expected, np.ndarray | np.floating | float):
        e, a = np.asarray(expected), np.asarray(actual)
        assert e.dtype == a.dtype and np.array_equal(e, a, equal_nan=True), (expected, actual)
    else:
        assert expected == actual


@pytest.mark.parametrize("config", [IN_DISTRIBUTION, ZERO_SHOT], ids=["in-distribution", "zero-shot"])
@pytest.mark.parametrize("seed", SEEDS)
def test_rollouts_are_bit_identical(config: dict[str, Any], seed: int) -> None:
    plain = _rollout(config, seed, patched=False)
    fast = _rollout(config, seed, patched=True)
    assert len(plain) == len(fast) > 1
    _assert_same(plain, fast)


def _tie_road(angle: float) -> Road:
    """A 3-lane road with exact ties: shared coordinates, a duplicate position, lane edges."""
    road = Road(RoadNetwork.straight_road_network(3, angle=angle), np_random=np.random.RandomState(0))
    lane_points = [(50.0, 0), (50.0, 0), (50.0, 1), (60.0, 0), (40.0, 0), (40.0, 2), (60.0, 1), (55.0, 1)]
    for x, lane_id in lane_points:
        lane = road.network.get_lane(("0", "1", lane_id))
        road.vehicles.append(IDMVehicle(road, lane.position(x, 0.0), lane.heading, 20.0))
    for x, y in [(52.0, 2.0), (52.0, 5.0), (45.0, 3.0), (-4.0, 0.0), (10_004.0, 8.0), (70.0, -1.0)]:
        road.vehicles.append(IDMVehicle(road, np.array([x, y]), 0.0, 20.0))  # between/off lanes
    return road


@pytest.mark.parametrize("angle", [0.0, 0.3], ids=["axis-aligned", "rotated-fallback"])
def test_neighbours_and_closest_lane_match_on_ties(angle: float) -> None:
    road = _tie_road(angle)
    lanes = [("0", "1", i) for i in range(3)]
    probes = [(v.position, v.heading) for v in road.vehicles] + [(np.array([5.0, 6.0]), None)]

    def query() -> list[Any]:
        neighbours = [road.neighbour_vehicles(v, lane) for v in road.vehicles for lane in [None, *lanes]]
        closest = [road.network.get_closest_lane_index(p, h) for p, h in probes]
        return [tuple(map(id, pair)) for pair in neighbours] + closest

    expected = query()
    fastsim.install()
    assert query() == expected


PATCHED = [(Road, "neighbour_vehicles"), (Road, "act"), (Road, "step"),
           (RoadNetwork, "get_closest_lane_index"), (ControlledVehicle, "steering_control"),
           (IDMVehicle, "act"), (IDMVehicle, "acceleration")]


def _highway_envs_own() -> bool:
    """Whether every method fastsim replaces is highway-env's own."""
    return all(cls.__dict__[name].__module__.startswith("highway_env.") for cls, name in PATCHED)


def test_importing_and_calling_our_code_leaves_highway_env_alone(tiny_model: Path,
                                                                  short_env: Path) -> None:
    code = ("import importlib, pkgutil, record, analyze, replay, scps\n"
            "for package in (scps, record, analyze, replay):\n"
            "    for info in pkgutil.iter_modules(package.__path__, package.__name__ + '.'):\n"
            "        importlib.import_module(info.name)\n"
            "from highway_env.road.road import Road\n"
            "print(Road.__dict__['act'].__module__)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=300).stdout
    assert out.strip() == "highway_env.road.road"  # record.sim.fastsim imported, nothing installed
    make_env(IN_DISTRIBUTION).close()
    record_task(Task(RunConfig(env=str(short_env), model=tiny_model, episodes=1), 0,
                     Path("one.mcap")))
    assert not fastsim.installed() and _highway_envs_own()


def test_every_path_that_runs_highway_env_leaves_it_alone(tiny_model: Path,
                                                         short_env: Path) -> None:
    """The simulators, training, the Python API and the batch simulator's reference helpers
    run highway-env as they find it and leave it so."""
    from batchsim_reference import compare_episodes, make_reference, random_actions

    from record import LogRecorder, SupervisedEnv, SupervisedPolicy, load_agent, scene_from_env
    from record.agents.train import TrainConfig, train
    from record.runner.run import run_tasks
    from scps import Supervisor

    config = RunConfig(env=str(short_env), model=tiny_model, episodes=1)
    for sim in ("highway-env", "batch"):
        run_tasks([Task(config, 0, Path(f"{sim}.mcap"))], progress=False, sim=sim)
        assert _highway_envs_own(), sim
    for sim in ("highway-env", "batch"):
        train(TrainConfig(out=Path(f"train-{sim}"), timesteps=12, learning_starts=4,
                          checkpoint_every=6, env=str(short_env)), sim=sim)
        assert _highway_envs_own(), sim
    supervisor = Supervisor("cautious")
    policy = SupervisedPolicy(load_agent(tiny_model), supervisor)
    env = LogRecorder(SupervisedEnv(make_env(IN_DISTRIBUTION), supervisor), "api.mcap",
                      policy=policy, episodes=1)
    obs, _ = env.reset(seed=0)
    scene_from_env(env)
    env.step(policy.act(obs, env)[0])
    env.close()
    assert _highway_envs_own()
    make_reference("highway-fast-v0", IN_DISTRIBUTION)
    assert _highway_envs_own()
    with fastsim.patched():  # compare_episodes restores the state it found, either one
        compare_episodes("highway-fast-v0", IN_DISTRIBUTION, [1], random_actions([1]), max_steps=1)
        assert fastsim.installed()
    compare_episodes("highway-fast-v0", IN_DISTRIBUTION, [1], random_actions([1]), max_steps=1)
    assert not fastsim.installed() and _highway_envs_own()


def _fastsim_installed(unit: Any) -> Any:
    """A stand-in for ``record.runner.work.run_unit`` in pool workers: whether the patches are
    in, for each job of the unit."""
    for position, _, _ in unit.jobs:
        yield position, fastsim.installed()


def test_pool_workers_and_training_subprocesses_copy_the_callers_state(
        monkeypatch: pytest.MonkeyPatch, short_env: Path) -> None:
    import pickle

    import record.agents.train as train_module
    from record.runner.executors import ProcessPool
    from record.runner.work import plan_units

    jobs = [(Task(RunConfig(), 0, Path("x.mcap")), e) for e in range(2)]
    units = plan_units(jobs, "highway-env", slots=2, single_size=1)
    with fastsim.patched():
        pool = ProcessPool(2, fast_sim=fast_sim_installed(),
                           runner=f"{__name__}:_fastsim_installed")
        assert sorted(pool.results(units)) == [(0, True), (1, True)]
    factories: list[Any] = []
    monkeypatch.setattr("stable_baselines3.common.env_util.make_vec_env",
                        lambda factory, **kwargs: factories.append((factory, kwargs)))
    config = train_module.TrainConfig(n_envs=2, env=str(short_env))
    for patched in (True, False):
        with fastsim.patched(patched):
            train_module._make_vec_env(config, "highway-env")
    code = ("import pickle, sys\n"
            "from record.sim import fastsim\n"
            "pickle.loads(sys.stdin.buffer.read())().close()\n"
            "print(fastsim.installed(), fastsim.highway_env_own())")
    for (factory, kwargs), patched in zip(factories, (True, False), strict=True):
        assert kwargs["vec_env_cls"].__name__ == "SubprocVecEnv"
        out = subprocess.run([sys.executable, "-c", code], input=pickle.dumps(factory),
                             capture_output=True, check=True, timeout=300).stdout.decode()
        assert out.split() == [str(patched), str(not patched)]  # as a fresh environment process
    assert not fastsim.installed()


def test_patched_restores_the_state_before() -> None:
    assert _highway_envs_own()
    with fastsim.patched():
        assert fastsim.installed() and not _highway_envs_own()
        with fastsim.patched(False):
            assert not fastsim.installed() and _highway_envs_own()
        assert fastsim.installed()
        with pytest.raises(KeyError), fastsim.patched():
            raise KeyError("inside")
        assert fastsim.installed()
    assert not fastsim.installed() and _highway_envs_own()
    assert not fast_sim_installed()
    with fastsim.patched():
        assert fast_sim_installed()


@pytest.mark.parametrize(("command", "target"), [("record", "record.runner.run.run_tasks"),
                                                  ("train", "record.agents.train.train")])
@pytest.mark.parametrize("setting", [None, "0", "1"])
def test_commands_install_it_for_their_run_unless_disabled(
        monkeypatch: pytest.MonkeyPatch, command: str, target: str, setting: str | None) -> None:
    seen: list[bool] = []

    def spy(*args: Any, **kwargs: Any) -> Any:
        seen.append(fastsim.installed())
        return [] if command == "record" else Path("model.zip")

    monkeypatch.setattr(target, spy)
    if setting is None:
        monkeypatch.delenv("SCPS_FASTSIM", raising=False)
    else:
        monkeypatch.setenv("SCPS_FASTSIM", setting)
    assert main([command, "--out", "out"]) == 0
    assert seen == [setting != "0"]
    assert not fastsim.installed()


def test_worker_processes_run_highway_env_as_their_parent() -> None:
    from record.runner.work import init_worker as _init_worker

    _init_worker(True)
    assert fastsim.installed()
    _init_worker(None)  # the driver's own process: left as it is
    assert fastsim.installed()
    _init_worker(False)  # a reused worker of a driver without the patches
    assert not fastsim.installed()


def test_install_is_idempotent_and_uninstall_restores() -> None:
    originals = {
        (cls, name): cls.__dict__[name]
        for cls, name in [
            (Road, "neighbour_vehicles"),
            (Road, "act"),
            (Road, "step"),
            (RoadNetwork, "get_closest_lane_index"),
            (ControlledVehicle, "steering_control"),
            (IDMVehicle, "act"),
            (IDMVehicle, "acceleration"),
        ]
    }
    assert not fastsim.installed()
    fastsim.install()
    patched = {key: key[0].__dict__[key[1]] for key in originals}
    assert all(patched[key] is not originals[key] for key in originals)
    fastsim.install()
    assert fastsim.installed()
    assert all(key[0].__dict__[key[1]] is patched[key] for key in originals)
    fastsim.uninstall()
    assert not fastsim.installed()
    assert all(key[0].__dict__[key[1]] is originals[key] for key in originals)
    fastsim.uninstall()
    assert all(key[0].__dict__[key[1]] is originals[key] for key in originals)
