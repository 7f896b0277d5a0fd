"""``scps replay`` without Rerun: selection, re-shaping, re-costing, the summary, sweeps, errors."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from record.logs.logfile import EpisodeRecord, LogWriter
from record.logs.logread import episode_records, read_columns, read_log
from record.sim.scenes import recost, scenes_from_columns
from replay.reshape import (
    logged_settings,
    override_settings,
    replay,
    sweep,
)
from replay.selection import format_episodes, parse_episodes, select_episodes, take_steps
from replay.summary import summarize, sweep_rows
from scps.cli import main
from scps.errors import FieldError, ScpsError
from scps.profiles import load_profile
from scps.shaping import Branch, shape
from scps.supervisor import softmax

SWEEP = (0.01, 0.1, 1.0, 10.0)


# ----------------------------------------------------------------------------- helpers
def write_log(path: Path, metadata: dict[str, str], records: list[EpisodeRecord]) -> Path:
    """Write a complete log of the given episodes."""
    with LogWriter(path, metadata) as log:
        for record in records:
            log.write_episode(record)
        log.mark_complete()
    return path


def tiled_log(source: Path, path: Path, episodes: int) -> Path:
    """A log of ``episodes`` episodes: the source's episodes repeated and renumbered."""
    records = episode_records(source)
    tiled = []
    for number in range(episodes):
        record = records[number % len(records)]
        columns = dict(record.columns)
        columns["episode"] = np.full_like(columns["episode"], number)
        tiled.append(EpisodeRecord(columns, {**record.summary, "episode": number}))
    return write_log(path, read_log(source).metadata, tiled)


def run_replay(*args: str | Path) -> int:
    """``scps replay ARGS`` in this process; returns the exit code."""
    return main(["replay", *(str(a) for a in args)])


@pytest.fixture(scope="module")
def columns(recorded_log: Path) -> dict[str, np.ndarray]:
    return read_columns(recorded_log)[1]


@pytest.fixture(scope="module")
def metadata(recorded_log: Path) -> dict[str, str]:
    return read_log(recorded_log).metadata


# ----------------------------------------------------------------------------- selection
def test_parse_episodes() -> None:
    assert parse_episodes("0,3,5-9") == (0, 3, 5, 6, 7, 8, 9)
    assert parse_episodes(" 4, 1 ,1-2,") == (1, 2, 4)
    assert parse_episodes(None) is None
    assert parse_episodes("all") is None
    for bad in ("", ",", "a", "3-1", "1-", "-2", "1.5", "0;1"):
        with pytest.raises(FieldError, match="^episodes: ") as caught:
            parse_episodes(bad)
        assert caught.value.field == "episodes" and "--" not in str(caught.value)
    assert format_episodes([9, 0, 1, 2, 5, 7, 8]) == "0-2,5,7-9"
    assert parse_episodes(format_episodes([0, 1, 2, 5, 7, 8, 9])) == (0, 1, 2, 5, 7, 8, 9)


def test_take_steps_regathers_ragged_scenes(columns: dict[str, np.ndarray]) -> None:
    rows = [5, 0, 5, 2]
    taken = take_steps(columns, rows)
    assert taken["scene_count"].tolist() == columns["scene_count"][rows].tolist()
    np.testing.assert_array_equal(taken["probs_base"], columns["probs_base"][rows])
    assert scenes_from_columns(taken).equals(scenes_from_columns(columns).take(rows))


def test_select_episodes(columns: dict[str, np.ndarray]) -> None:
    chosen = select_episodes(columns, (2, 0))
    assert chosen["episode"].tolist() == [e for e in columns["episode"].tolist() if e != 1]
    assert select_episodes(columns, None)["step"].shape == columns["step"].shape
    with pytest.raises(ScpsError, match=r"episode\(s\) 3-4 not in the log \(it has 0-2\)"):
        select_episodes(columns, (0, 3, 4))
    with pytest.raises(ScpsError, match="no finished episode"):
        select_episodes({}, None)


# ----------------------------------------------------------------------------- re-shaping
def test_bare_replay_reproduces_the_log(columns: dict[str, np.ndarray],
                                        metadata: dict[str, str]) -> None:
    logged = logged_settings(metadata)
    assert (logged.method, logged.delta, logged.filter) == ("adaptive", 0.1, True)
    out = replay(columns, logged, override_settings(logged))
    assert not out.costs.recomputed
    np.testing.assert_array_equal(out.result.probs, columns["probs_shaped"])
    np.testing.assert_array_equal(out.result.filtered, columns["probs_filtered"])
    np.testing.assert_array_equal(out.result.branch, columns["branch"])
    np.testing.assert_array_equal(out.result.beta, columns["beta"])  # NaN == NaN here
    np.testing.assert_array_equal(out.result.kl, columns["kl"])
    report = summarize(columns, out.costs.cost, out.result)
    assert report.overall.changed == 0
    assert report.overall.cost_logged == report.overall.cost_replay
    assert report.overall.branches == report.overall.logged_branches


def expected_branches(columns: dict[str, np.ndarray], delta: float) -> np.ndarray:
    """Algorithm 1's branch per step, by hand (0/1 costs, so ties are exact)."""
    permissible = columns["violation"] == columns["violation"].min(axis=1, keepdims=True)
    cost = np.where(permissible, columns["cost"], np.inf)
    lowest = cost.min(axis=1, keepdims=True)
    uniform = (np.where(permissible, columns["cost"], lowest) == lowest).all(axis=1)
    filtered = np.where(permissible, columns["probs_base"], 0.0)
    filtered /= filtered.sum(axis=1, keepdims=True)
    projection_kl = -np.log(np.where(cost == lowest, filtered, 0.0).sum(axis=1))
    branch = np.where(projection_kl <= delta, Branch.PROJECTION, Branch.SOLVED)
    return np.where(uniform, Branch.UNIFORM_COST, branch)


@pytest.mark.parametrize("delta", [1e-3, 0.5, 10.0])
def test_changed_delta_takes_the_expected_branches(columns: dict[str, np.ndarray],
                                                   metadata: dict[str, str], delta: float) -> None:
    logged = logged_settings(metadata)
    out = replay(columns, logged, override_settings(logged, delta=delta))
    np.testing.assert_array_equal(out.result.branch, expected_branches(columns, delta))
    solved = out.result.branch == Branch.SOLVED
    np.testing.assert_allclose(np.asarray(out.result.kl)[solved], delta, rtol=1e-9)
    assert np.isnan(np.asarray(out.result.beta)[~solved]).all()
    assert (out.result.kl <= delta * (1 + 1e-9)).all()


def test_changed_profile_recomputes_costs(columns: dict[str, np.ndarray],
                                          metadata: dict[str, str]) -> None:
    logged = logged_settings(metadata)
    out = replay(columns, logged, override_settings(logged, profile="efficient"))
    expected = recost(columns, load_profile("efficient"))
    assert out.costs.recomputed
    np.testing.assert_array_equal(out.costs.cost, expected.cost)
    np.testing.assert_array_equal(out.costs.violation, expected.violation)
    for name, values in expected.norms.items():
        np.testing.assert_array_equal(out.costs.norms[name], values)
    assert not np.array_equal(expected.cost, columns["cost"])  # the profiles do differ here
    reference = shape(columns["probs_base"], cost=expected.cost, violation=expected.violation,
                      method="adaptive", delta=0.1)
    np.testing.assert_array_equal(out.result.probs, reference.probs)


def test_logged_profile_by_name_keeps_logged_costs(columns: dict[str, np.ndarray],
                                                   metadata: dict[str, str]) -> None:
    logged = logged_settings(metadata)
    out = replay(columns, logged, override_settings(logged, profile="cautious"))
    assert not out.costs.recomputed
    assert out.costs.norms.keys() == recost(columns, logged.profile).norms.keys()


def test_other_temperature_uses_q_values(columns: dict[str, np.ndarray],
                                         metadata: dict[str, str]) -> None:
    logged = logged_settings(metadata)
    out = replay(columns, logged, override_settings(logged, temperature=0.25, method="filter"))
    np.testing.assert_array_equal(out.base, softmax(columns["q_values"], 0.25))
    np.testing.assert_allclose(out.result.probs.sum(axis=1), 1.0)


def test_override_validation(metadata: dict[str, str]) -> None:
    logged = logged_settings(metadata)
    invalid: tuple[dict[str, Any], ...] = (
        {"delta": 0.0}, {"delta": -1.0}, {"beta": math.inf}, {"temperature": math.nan})
    for kwargs in invalid:
        with pytest.raises(FieldError, match="finite number > 0") as caught:
            override_settings(logged, **kwargs)
        assert caught.value.field == next(iter(kwargs))
    with pytest.raises(FieldError, match="^method: unknown method 'greedy'; choose one of") \
            as caught:
        override_settings(logged, method="greedy")
    assert caught.value.field == "method"
    with pytest.raises(ScpsError, match="unknown profile"):
        override_settings(logged, profile="reckless")


def test_another_temperature_needs_logged_q_values(columns: dict[str, np.ndarray],
                                                   metadata: dict[str, str]) -> None:
    """A log of a probability agent (no Q-values) cannot be re-tempered: the error names the
    field, the command line says --temperature."""
    from replay.reshape import base_distribution

    logged = logged_settings(metadata)
    probs_only = {**columns, "q_values": np.zeros((len(columns["step"]), 0))}
    assert base_distribution(probs_only, logged, logged) is not None
    with pytest.raises(FieldError, match="^temperature other than the log's re-derives") as caught:
        base_distribution(probs_only, logged, override_settings(logged, temperature=2.0))
    assert caught.value.renamed({"temperature": "--temperature"}).startswith(
        "--temperature other than the log's")


# ----------------------------------------------------------------------------- summary
def nanmean(values: list[float]) -> float:
    known = [v for v in values if not math.isnan(v)]
    return sum(known) / len(known) if known else math.nan


def test_summary_matches_a_hand_computation(columns: dict[str, np.ndarray],
                                            metadata: dict[str, str]) -> None:
    logged = logged_settings(metadata)
    out = replay(columns, logged, override_settings(logged, delta=1.0, profile="efficient"))
    report = summarize(columns, out.costs.cost, out.result)
    cost = recost(columns, load_profile("efficient")).cost
    assert [row.label for row in report.episodes] == ["0", "1", "2"]
    for row in [*report.episodes, report.overall]:
        steps = [t for t in range(len(columns["step"]))
                 if row.label == "all" or columns["episode"][t] == int(row.label)]
        new = out.result.probs
        assert row.steps == len(steps)
        assert row.changed == sum(int(np.argmax(new[t]) != columns["action"][t]) for t in steps)
        by_hand = [sum(columns["probs_shaped"][t][a] * cost[t][a] for a in range(5))
                   for t in steps]
        assert row.cost_logged == pytest.approx(sum(by_hand) / len(steps), rel=1e-12)
        by_hand = [sum(new[t][a] * cost[t][a] for a in range(5)) for t in steps]
        assert row.cost_replay == pytest.approx(sum(by_hand) / len(steps), rel=1e-12)
        for name, values in (("kl_logged", columns["kl"]), ("kl_replay", np.asarray(out.result.kl)),
                             ("beta_logged", columns["beta"]),
                             ("beta_replay", np.asarray(out.result.beta))):
            assert getattr(row, name) == pytest.approx(nanmean([values[t] for t in steps]),
                                                       rel=1e-12, nan_ok=True), name
        for branch in Branch:
            assert row.branches[branch.name] == sum(
                int(np.asarray(out.result.branch)[t] == branch) for t in steps)
    assert sum(report.overall.branches.values()) == report.overall.steps


def test_sweep_rows_one_per_budget_cost_non_increasing(columns: dict[str, np.ndarray],
                                                       metadata: dict[str, str]) -> None:
    logged = logged_settings(metadata)
    out = replay(columns, logged, logged)
    results = sweep(out.base, out.costs, logged, SWEEP)
    rows = sweep_rows(columns, out.costs.cost, SWEEP, results)
    assert [row.label for row in rows] == ["0.01", "0.1", "1", "10"]
    costs = [row.cost_replay for row in rows]
    assert all(b <= a + 1e-12 for a, b in zip(costs, costs[1:], strict=False)), costs
    assert rows[1].changed == 0  # the log's own budget
    with pytest.raises(ScpsError, match="only method 'adaptive'"):
        sweep(out.base, out.costs, override_settings(logged, method="fixed"), SWEEP)


# ----------------------------------------------------------------------------- command line
def test_cli_table_and_json(recorded_log: Path, tmp_path: Path,
                            capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "summary.json"
    assert run_replay(recorded_log, "--json", out, "--episodes", "0,2") == 0
    printed = capsys.readouterr().out
    assert printed.splitlines()[0].split()[:4] == ["episode", "steps", "changed", "changed"]
    assert "both with the costs of profile 'cautious' (as logged)" in printed
    document = json.loads(out.read_text())
    assert document["episodes"] == "0,2"
    assert document["settings"] == document["logged_settings"]
    assert [row["label"] for row in document["per_episode"]] == ["0", "2"]
    assert document["overall"]["changed"] == 0
    assert document["overall"]["beta_logged"] == pytest.approx(document["overall"]["beta_replay"])


def test_cli_sweep_on_a_100_episode_log(recorded_log: Path, tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    log = tiled_log(recorded_log, tmp_path / "hundred.mcap", 100)
    out = tmp_path / "sweep.json"
    start = time.perf_counter()
    assert run_replay(log, "--sweep", ",".join(map(str, SWEEP)), "--json", out) == 0
    elapsed = time.perf_counter() - start
    assert elapsed < 20.0, elapsed  # seconds, not minutes (typically well under 1 s)
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split()[0] == "delta" and len(lines) == 1 + len(SWEEP) + 1
    rows = json.loads(out.read_text())["sweep"]
    assert [row["delta"] for row in rows] == list(SWEEP)
    assert all(row["steps"] == len(read_columns(log)[1]["step"]) for row in rows)
    costs = [row["cost_replay"] for row in rows]
    assert all(b <= a + 1e-12 for a, b in zip(costs, costs[1:], strict=False)), costs


@pytest.fixture(scope="module")
def bad_logs(recorded_log: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A text file, an MCAP that is not an SCPS log, and an SCPS log of schema version 99."""
    from mcap.writer import Writer

    directory = tmp_path_factory.mktemp("bad")
    text = directory / "notes.mcap"
    text.write_text("not a log\n")
    foreign = directory / "foreign.mcap"
    with foreign.open("wb") as stream:
        writer = Writer(stream)
        writer.start()
        writer.finish()
    version = write_log(directory / "v99.mcap",
                        {**read_log(recorded_log).metadata, "schema_version": "99"},
                        episode_records(recorded_log)[:1])
    return {"text": text, "foreign": foreign, "version": version}


BAD_INPUTS: dict[str, tuple[list[str], str]] = {
    "missing file": (["{missing}"], "no such log file"),
    "not mcap": (["{text}"], "not a readable MCAP file"),
    "not an SCPS log": (["{foreign}"], "not an SCPS log"),
    "folder of logs": (["{bad_dir}"], "a folder of 3 logs; replay takes one: "),
    "schema version": (["{version}"], "unsupported SCPS log schema version '99'"),
    "delta zero": (["{log}", "--delta", "0"], "--delta must be a finite number > 0"),
    "delta negative": (["{log}", "--delta", "-0.5"], "--delta must be a finite number > 0"),
    "delta text": (["{log}", "--delta", "big"], "--delta must be a number"),
    "beta inf": (["{log}", "--beta", "inf"], "--beta must be a finite number > 0"),
    "unknown profile": (["{log}", "--profile", "reckless"], "unknown profile 'reckless'"),
    "profile file": (["{log}", "--profile", "{missing}.toml"], "cannot read profile"),
    "unknown method": (["{log}", "--method", "greedy"], "unknown method 'greedy'"),
    "empty selection": (["{log}", "--episodes", ","], "selects no episode"),
    "absent episode": (["{log}", "--episodes", "0,7-8"], "episode(s) 7-8 not in the log"),
    "bad selection": (["{log}", "--episodes", "x"], "cannot parse 'x'"),
    "sweep zero": (["{log}", "--sweep", "0.1,0"], "--sweep must be a finite number > 0"),
    "sweep method": (["{log}", "--sweep", "1", "--method", "fixed"], "only method 'adaptive'"),
    "sweep and save": (["{log}", "--sweep", "1", "--save", "{out}"], "does not make a recording"),
    "save directory": (["{log}", "--save", "{missing}/x.rrd"], "does not exist"),
    "bad connect": (["{log}", "--connect", "localhost"], "not a viewer address"),
    "delta with save": (["{log}", "--delta", "0", "--save", "{out}"], "--delta must be"),
}


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_bad_input_one_line_nonzero_exit(case: str, recorded_log: Path, bad_logs: dict[str, Path],
                                         tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    argv, message = BAD_INPUTS[case]
    names: dict[str, Any] = {"log": recorded_log, "missing": tmp_path / "absent",
                             "out": tmp_path / "out.rrd", "bad_dir": bad_logs["text"].parent,
                             **bad_logs}
    assert run_replay(*(arg.format(**names) for arg in argv)) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("scps replay: error: "), err
    assert message in err
    assert list(tmp_path.iterdir()) == []  # no output, complete or partial


def test_a_folder_with_one_log_replays_that_log(recorded_log: Path, tmp_path: Path) -> None:
    """``scps replay runs/record`` after ``scps record`` (as ``analyze`` and ``verify`` take
    folders): the folder's one log, as if named."""
    import shutil

    folder = tmp_path / "runs" / "config"
    folder.mkdir(parents=True)
    shutil.copy(recorded_log, folder / "exp0.mcap")
    by_file, by_folder = tmp_path / "file.json", tmp_path / "folder.json"
    assert run_replay(str(folder / "exp0.mcap"), "--json", str(by_file)) == 0
    assert run_replay(str(tmp_path / "runs"), "--json", str(by_folder)) == 0
    assert json.loads(by_folder.read_text()) == json.loads(by_file.read_text())


def test_real_command_line_prints_no_traceback(tmp_path: Path) -> None:
    done = subprocess.run([sys.executable, "-m", "scps.cli", "replay", str(tmp_path / "x.mcap")],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert done.stderr == f"scps replay: error: {tmp_path / 'x.mcap'}: no such log file\n"
    assert "Traceback" not in done.stdout + done.stderr
