"""Norms with memory through recording and back: ``scps record`` (highway-env and the batch
simulator, byte-identical), the user's loop (SupervisedPolicy, SupervisedEnv, LogRecorder), and
``verify``, ``replay --profile`` and ``analyze --profile`` re-running the logged history to the
online values bit for bit."""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from record import LogRecorder, SupervisedEnv, SupervisedPolicy
from record.logs.logfile import EpisodeRecord
from record.logs.logread import episode_records, read_columns, read_log
from record.logs.verify import verify_log
from record.runner.config import RunConfig, Task, episode_seed
from record.runner.run import run_tasks
from record.sim.envs import make_env, resolve_env
from record.sim.scenes import history
from scps import Supervisor
from scps.profiles import load_profile
from scps.terms import CostTermError

PROFILE_PATH = Path(str(resources.files("scps.examples") / "stateful.toml"))
PROFILE = load_profile(PROFILE_PATH)
NAMES = ("LaneChangeCooldownNorm", "SustainedTailgatingNorm", "ReturnRightNorm")
STATE_COLUMNS = ("LaneChangeCooldownNorm.since_change_s", "SustainedTailgatingNorm.tailgating_s",
                 "ReturnRightNorm.since_overtake_s")


@pytest.fixture(scope="module")
def env_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """12 s episodes (12 decisions): long enough for the norms' memory to matter."""
    path = tmp_path_factory.mktemp("env") / "twelve.json"
    path.write_text(json.dumps({"duration": 12, "vehicles_count": 8}))
    return path


@pytest.fixture(scope="module")
def stateful_logs(tmp_path_factory: pytest.TempPathFactory, tiny_model: Path,
                  env_file: Path) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("stateful")
    config = RunConfig(env=str(env_file), model=tiny_model, episodes=3, profile=str(PROFILE_PATH),
                       sample=True)
    out = {}
    for sim in ("highway-env", "batch"):
        out[sim] = folder / f"{sim}.mcap"
        run_tasks([Task(config, 0, out[sim])], progress=False, sim=sim)
    return out


def test_record_logs_state_by_name_identically_in_both_simulators(
        stateful_logs: dict[str, Path]) -> None:
    assert stateful_logs["batch"].read_bytes() == stateful_logs["highway-env"].read_bytes()
    contents, columns = read_columns(stateful_logs["batch"])
    n = len(columns["step"])
    for name in NAMES:
        assert columns[name].shape == (n, 5)
    for name in STATE_COLUMNS:
        assert columns[name].shape == (n,) and columns[name].dtype == np.float64
    # each episode starts afresh: no lane change yet, no streak, no overtake pending
    first = columns["step"] == 0
    assert first.sum() == 3
    assert np.isinf(columns[STATE_COLUMNS[0]][first]).all()
    assert (columns[STATE_COLUMNS[1]][first] == 0).all()
    assert np.isinf(columns[STATE_COLUMNS[2]][first]).all()
    # the memory did something: a lane change 1 s after another was costed
    assert columns["LaneChangeCooldownNorm"].any()
    assert np.isfinite(columns[STATE_COLUMNS[0]]).any()
    terms = {t["name"]: t for t in json.loads(contents.metadata["terms"])}
    assert terms["LaneChangeCooldownNorm"]["params"] == {"cooldown_s": 2.0}


def test_verify_reruns_the_history_bit_for_bit(stateful_logs: dict[str, Path],
                                               tmp_path: Path) -> None:
    path = stateful_logs["batch"]
    report = verify_log(path, PROFILE)
    assert report.ok, report.mismatches
    with pytest.raises(CostTermError, match="never run from the log"):
        verify_log(path)
    contents, columns = read_columns(path)
    rerun = history(columns, PROFILE, 1.0)
    for name in NAMES:
        assert rerun.costs.norms[name].tobytes() == columns[name].tobytes()
    for name in STATE_COLUMNS:
        assert rerun.states[name].tobytes() == columns[name].tobytes()
    # a log whose state column was altered in one step fails verification on that column
    records = episode_records(path)
    changed = dict(records[1].columns)
    column = changed[STATE_COLUMNS[1]].copy()
    column[2] += 1.0
    changed[STATE_COLUMNS[1]] = column
    records[1] = EpisodeRecord(changed, records[1].summary)
    from synthetic_logs import write_log

    bad = write_log(tmp_path / "bad.mcap", contents.metadata, records)
    report = verify_log(bad, PROFILE)
    assert set(report.mismatches) == {STATE_COLUMNS[1]}
    assert report.first[STATE_COLUMNS[1]] == (1, 2)


def test_replay_and_analyze_rerun_the_logged_history(stateful_logs: dict[str, Path],
                                                     recorded_log: Path, tmp_path: Path) -> None:
    from rerun.chunk import RrdReader

    from analyze.load import recost_arrays
    from replay.reshape import logged_settings, override_settings, recomputed_costs, replay
    from scps.cli import main

    # the stateful log re-costed under its own profile, forced: the logged values again
    contents, columns = read_columns(stateful_logs["batch"])
    logged = logged_settings(contents.metadata)
    assert logged.dt_s == 1.0
    again = recomputed_costs(columns, PROFILE, logged.dt_s)
    assert again.cost.tobytes() == columns["cost"].tobytes()
    assert set(again.states) == set(STATE_COLUMNS)
    own = replay(columns, logged, override_settings(logged, method="fixed"))
    assert not own.costs.recomputed and set(own.costs.states) == set(STATE_COLUMNS)
    executed = recost_arrays(columns, PROFILE, 1.0)
    rows = np.arange(len(columns["step"]))
    assert np.array_equal(executed["LaneChangeCooldownNorm_exec"],
                          columns["LaneChangeCooldownNorm"][rows, columns["action"]])
    # a log recorded without memory, replayed under the stateful profile: Rerun shows the
    # norms by name, with the values of the logged history
    out = tmp_path / "memory.rrd"
    assert main(["replay", str(recorded_log), "--profile", str(PROFILE_PATH), "--save",
                 str(out)]) == 0
    _, plain = read_columns(recorded_log)
    expected = history(plain, PROFILE, 1.0).costs.norms
    rows = np.arange(len(plain["step"]))
    store = RrdReader(out).stream().collect()
    for name in NAMES:
        table = store.reader(index="step", contents=f"/series/norms/{name}"
                             ).to_arrow_table().sort_by("step")
        column = next(n for n in table.column_names if n.endswith("Scalars:scalars"))
        values = [row[0] for row in table.column(column).to_pylist()]
        values = [v for v in values if v == v]  # the NaN rows that break lines between episodes
        np.testing.assert_array_equal(values, expected[name][rows, plain["action"]])
    assert main(["analyze", str(recorded_log), "--profile", str(PROFILE_PATH)]) == 0


def test_users_loop_keeps_the_episode_state(tiny_model: Path, env_file: Path,
                                            stateful_logs: dict[str, Path],
                                            tmp_path: Path) -> None:
    config = RunConfig(env=str(env_file), model=tiny_model, episodes=3, profile=str(PROFILE_PATH),
                       sample=True)
    supervisor = Supervisor(PROFILE)
    env = make_env(resolve_env(str(env_file))[1])
    watched = SupervisedEnv(env, supervisor)
    path = tmp_path / "mine.mcap"
    seeds = [episode_seed(config.base_seed, 0, e) for e in range(3)]
    recorder = LogRecorder(watched, path, policy=SupervisedPolicy(tiny_model, supervisor),
                           episodes=3, sample=True)
    policy = recorder.policy
    for episode, seed in enumerate(seeds):
        policy.rng = np.random.default_rng([config.base_seed, 0, episode])
        obs, info = recorder.reset(seed=seed)
        done = False
        while not done:
            action, decision = policy.act(obs, recorder)
            assert decision.state is not None and policy.state is not None
            # SupervisedEnv keeps the same state as the policy (each its own copy)
            assert info["scps"]["state"] == {k: v[0] for k, v in decision.state.columns().items()}
            obs, _, terminated, truncated, info = recorder.step(action)
            done = terminated or truncated
    recorder.close()
    assert verify_log(path, PROFILE).ok
    mine, logged = read_columns(path)[1], read_columns(stateful_logs["highway-env"])[1]
    for name in (*NAMES, *STATE_COLUMNS, "action", "cost"):
        assert mine[name].tobytes() == logged[name].tobytes(), name
    assert read_log(path).metadata["profile_toml"] == read_log(
        stateful_logs["batch"]).metadata["profile_toml"]


def test_deciding_twice_in_a_step_decides_from_that_step(tiny_model: Path, env_file: Path) -> None:
    supervisor = Supervisor(PROFILE)
    env = make_env(resolve_env(str(env_file))[1])
    policy = SupervisedPolicy(tiny_model, supervisor)
    with pytest.raises(ValueError, match="call reset"):
        obs, _ = env.reset(seed=1)
        from record.sim.scenes import scene_from_env

        policy.decide(obs, scene_from_env(env))
    for _ in range(2):  # the second reset starts a fresh episode state
        obs, _ = env.reset(seed=1)
        first_action, first = policy.act(obs, env)
        again_action, again = policy.act(obs, env)
        assert first.state is not None and again.state is not None
        assert again_action == first_action and again.state.equals(first.state)
        assert first.state.equals(supervisor.initial_state(dt_s=1.0))
        obs, *_ = env.step(first_action)
        _, after = policy.act(obs, env)
        assert after.state is not None and first.next_state is not None
        assert after.state.equals(first.next_state)
