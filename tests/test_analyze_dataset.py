"""The results dataset (``analyze.dataset``): the analysis of an exported dataset is the logs'.

The grid (:func:`logs`): in-distribution unsupervised, filter-only, adaptive, projection and
the adaptive no-filter ablation under the cautious profile, adaptive under the efficient one
(unsupervised and filter-only efficient are re-costed stand-ins); zero-shot unsupervised and
adaptive. Three experiments of two short random episodes each, plus a torn fourth experiment of
adaptive (some finished episodes) and of zero-shot unsupervised (none), so the dataset carries
notes, incomplete episodes and an empty run.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shlex
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from synthetic_logs import random_episode, run_metadata, write_grid, write_log

from analyze import tables
from analyze.analysis import Analysis, analyse
from analyze.dataset import (
    SCHEMA_VERSION,
    STEP_COLUMNS,
    file_sha256,
    load_dataset,
    read_manifest,
    reexport,
    write_dataset,
)
from analyze.dataset_layout import EPISODES_FILE, MANIFEST, RUNS_FILE, STEPS_FILE, find_dataset
from analyze.load import Dataset, RecostPlan, load, read_runs
from analyze.paper import load_paper
from analyze.report import to_json_dict
from record.logs.logread import read_log
from record.runner.config import RunConfig, task_path
from record.sim.envs import resolve_env
from scps.errors import ScpsError
from scps.profiles import load_profile, profile_to_toml

SHIPPED = (load_profile("cautious"), load_profile("efficient"))
EFFICIENT = SHIPPED[1]
#: what ``scps analyze`` re-costs while reading logs (with and without ``--export-dataset``)
PLAN = RecostPlan(stand_ins=SHIPPED)
EXPORT = RecostPlan(stand_ins=SHIPPED, export=SHIPPED)
FRAMES = ("configs", "per_experiment", "summary", "paired", "filter_ablation", "action_rates")


def _configs() -> list[RunConfig]:
    base = RunConfig(episodes=2)
    configs = [base.with_(method=m) for m in ("unsupervised", "filter", "adaptive", "projection")]
    configs += [base.with_(method="adaptive", filter=False),
                base.with_(method="adaptive", profile="efficient")]
    return configs + [base.with_(env="zero-shot", method=m) for m in ("unsupervised", "adaptive")]


def _torn(root: Path, config: RunConfig, keep: float) -> Path:
    """Experiment 3 of ``config``, three episodes, cut to ``keep`` of its bytes (a killed run)."""
    rng = np.random.default_rng(11)
    lanes = int(resolve_env(config.env)[1]["lanes_count"])
    records = [random_episode(rng, e, length=6, vehicles=6, lanes_count=lanes,
                              method=config.method) for e in range(3)]
    metadata = run_metadata(method=config.method, env=config.env, experiment=3, episodes=3)
    full = write_log(root / "full.mcap", metadata, records)
    torn = task_path(root, config, 3).with_suffix(".mcap.partial")
    data = full.read_bytes()
    torn.write_bytes(data[: int(len(data) * keep)])
    full.unlink()
    return torn


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The grid of the module docstring, laid out as ``scps record`` does."""
    root = tmp_path_factory.mktemp("logs")
    write_grid(root, _configs(), experiments=3, episodes=2, vehicles=6, seed=5)
    some = _torn(root, RunConfig(method="adaptive"), 0.7)
    none = _torn(root, RunConfig(env="zero-shot", method="unsupervised"), 0.2)
    assert read_log(some).episodes and not read_log(none).episodes
    return root


@pytest.fixture(scope="module")
def exported(logs: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The results dataset of the grid, written as ``--export-dataset`` does."""
    directory = tmp_path_factory.mktemp("results") / "dataset"
    runs, notes = read_runs([logs], recost=EXPORT)
    write_dataset(directory, runs, notes, recost_profiles=SHIPPED, root=logs,
                  command=f"scps analyze {logs} --export-dataset {directory}")
    return directory


@pytest.fixture(scope="module")
def from_logs(logs: Path) -> Dataset:
    return load([logs], recost=PLAN)


def _same_analysis(a: Analysis, b: Analysis) -> None:
    for name in FRAMES:
        pd.testing.assert_frame_equal(getattr(a, name), getattr(b, name), check_exact=True)
    assert a.notes == b.notes


# ----------------------------------------------------------------------------- equality
def test_no_filter_acts_in_unsupervised_runs(exported: Path, from_logs: Dataset) -> None:
    """The recorder flags unsupervised runs filter=true; no filter acts there, so the column is
    false in the frames and in every Parquet file, and only ablations are false otherwise."""
    for frame in (from_logs.steps, from_logs.runs, load_dataset(exported).steps):
        by_method = frame.groupby("method", observed=True)["filter"].unique()
        assert by_method["unsupervised"].tolist() == [False]
        assert by_method["filter"].tolist() == [True]
    for name in (STEPS_FILE, EPISODES_FILE, RUNS_FILE):
        stored = pd.read_parquet(exported / name)
        assert not stored.loc[stored["method"] == "unsupervised", "filter"].any(), name
    assert {log["filter"] for log in read_manifest(exported)["logs"]
            if log["method"] == "unsupervised"} == {False}
    analysis = analyse(from_logs)
    assert "in-distribution__unsupervised__cautious" not in set(
        analysis.filter_ablation.index.get_level_values("config"))
    assert tables.table2(analysis).rows[0][1] is not None  # unsupervised still found


def test_an_old_dataset_reads_unsupervised_as_unfiltered(exported: Path, tmp_path: Path) -> None:
    """Datasets exported before the rule say filter=true for unsupervised: read as false, and a
    re-export writes false."""
    old = tmp_path / "old"
    shutil.copytree(exported, old)
    table = pq.read_table(old / RUNS_FILE)
    flags = pa.array([True if m == "unsupervised" else f for m, f in zip(
        table.column("method").to_pylist(), table.column("filter").to_pylist(), strict=True)])
    table = table.set_column(table.schema.get_field_index("filter"), "filter", flags)
    pq.write_table(table, old / RUNS_FILE)
    _edit_manifest(old, files={**read_manifest(old)["files"], RUNS_FILE: {
        "sha256": file_sha256(old / RUNS_FILE)}})
    steps = load_dataset(old).steps
    assert not steps.loc[steps["method"] == "unsupervised", "filter"].any()
    reexport(old, tmp_path / "new", command="scps analyze old --export-dataset new")
    assert (tmp_path / "new" / RUNS_FILE).read_bytes() == (exported / RUNS_FILE).read_bytes()


def test_reexport_is_the_export_of_the_logs(exported: Path, tmp_path: Path) -> None:
    """A dataset written again from itself is byte-identical (the loader rebuilds exactly the
    runs the logs give), with the re-export's command line added."""
    again = tmp_path / "again"
    manifest = reexport(exported, again, command="scps analyze A --export-dataset B")
    for name in (STEPS_FILE, EPISODES_FILE, RUNS_FILE):
        assert (again / name).read_bytes() == (exported / name).read_bytes(), name
    assert manifest["reexported_by"] == "scps analyze A --export-dataset B"
    written = read_manifest(again)
    del written["reexported_by"]
    assert written == read_manifest(exported)
    with pytest.raises(ScpsError, match="is the dataset being read"):
        reexport(exported, exported, command="x")


def test_a_string_path_loads_like_a_path(exported: Path) -> None:
    a, b = load_dataset(str(exported)), load_dataset(exported)
    pd.testing.assert_frame_equal(a.steps, b.steps, check_exact=True)
    assert read_manifest(str(exported)) == read_manifest(exported)


def test_dataset_holds_the_logs_frames(exported: Path, from_logs: Dataset) -> None:
    dataset = load_dataset(exported)
    assert list(dataset.steps.columns) == [c for c in from_logs.steps.columns
                                           if c in dataset.steps.columns]
    assert set(from_logs.steps.columns) - set(dataset.steps.columns) == {
        "is_first", "is_terminal", "sim_time_s", "seed", "truncated"}  # read by no metric
    assert list(dataset.steps.columns[-len(STEP_COLUMNS):]) == list(STEP_COLUMNS)
    pd.testing.assert_frame_equal(dataset.steps, from_logs.steps[dataset.steps.columns],
                                  check_exact=True)
    pd.testing.assert_frame_equal(dataset.recosted, from_logs.recosted[dataset.recosted.columns],
                                  check_exact=True)
    pd.testing.assert_frame_equal(dataset.episodes, from_logs.episodes, check_exact=True)
    pd.testing.assert_frame_equal(dataset.runs.drop(columns="path"),
                                  from_logs.runs.drop(columns="path"), check_exact=True)
    assert dataset.profiles == from_logs.profiles and dataset.notes == from_logs.notes
    assert any("truncated log" in note for note in dataset.notes)
    assert (dataset.runs["steps"] == 0).any()  # the torn run without a finished episode


def test_tables_and_json_are_identical(exported: Path, from_logs: Dataset) -> None:
    a, b = analyse(from_logs), analyse(load_dataset(exported))
    _same_analysis(a, b)
    paper = load_paper()
    for fmt in ("markdown", "csv", "latex", "text"):
        for build in (tables.table2, tables.table3, tables.table5):
            assert tables.render(build(a, paper), fmt) == tables.render(build(b, paper), fmt)
        assert tables.render(tables.overview(a), fmt) == tables.render(tables.overview(b), fmt)
    assert a.summary.to_csv() == b.summary.to_csv()
    assert json.dumps(to_json_dict(a, paper)) == json.dumps(to_json_dict(b, paper))
    assert "in-distribution__unsupervised__efficient" in b.configs.index  # a stand-in


def test_recost_under_efficient_equals_the_logs(exported: Path, logs: Path) -> None:
    plan = RecostPlan(every_run=EFFICIENT, stand_ins=SHIPPED)
    a = analyse(load([logs], recost=plan), recost_profile="efficient")
    b = analyse(load_dataset(exported, profile=EFFICIENT), recost_profile="efficient")
    _same_analysis(a, b)
    assert a.recost is not None and b.recost is not None and not b.recost.empty
    pd.testing.assert_frame_equal(a.recost, b.recost, check_exact=True)
    assert to_json_dict(a) == to_json_dict(b)


def test_recost_under_another_profile_is_refused(exported: Path) -> None:
    sporty = dataclasses.replace(EFFICIENT, name="sporty")
    with pytest.raises(ScpsError, match="the dataset stores costs under cautious, efficient "
                                        "only; re-cost from the logs"):
        load_dataset(exported, profile=sporty)
    changed = dataclasses.replace(EFFICIENT, speed_limit_mps=33.0)
    with pytest.raises(ScpsError, match="differs from the efficient profile"):
        load_dataset(exported, profile=changed)


# ----------------------------------------------------------------------------- files
def test_manifest(exported: Path, logs: Path, from_logs: Dataset) -> None:
    manifest = json.loads((exported / MANIFEST).read_text())
    assert manifest["format"] == "scps-results-dataset"
    assert manifest["schema_version"] == SCHEMA_VERSION == 2
    assert manifest["command"] == f"scps analyze {logs} --export-dataset {exported}"
    assert Path(manifest["root"]) == logs
    recorded = from_logs.runs[from_logs.runs["recosted_from"].isna()]
    assert len(manifest["logs"]) == len(recorded) == 26
    for entry, (_, run) in zip(manifest["logs"], recorded.iterrows(), strict=True):
        assert logs / entry["path"] == Path(run["path"]) and not Path(entry["path"]).is_absolute()
        assert entry["sha256"] == hashlib.sha256((logs / entry["path"]).read_bytes()).hexdigest()
        for key in ("config", "method", "profile", "filter", "env", "experiment", "steps",
                    "episodes"):
            assert entry[key] == run[key], key
        for key in ("delta", "beta"):
            assert entry[key] == (None if np.isnan(run[key]) else run[key])
    for name in (STEPS_FILE, EPISODES_FILE, RUNS_FILE):
        assert manifest["files"][name]["sha256"] == file_sha256(exported / name)
    assert manifest["files"][STEPS_FILE]["rows"] == len(from_logs.steps)
    assert list(manifest["recost_profiles"]) == ["cautious", "efficient"]
    assert manifest["recost_profiles"]["efficient"] == profile_to_toml(EFFICIENT)
    assert manifest["notes"] == from_logs.notes
    schema = pq.read_schema(exported / STEPS_FILE)
    for name in ("speed", "reward", "kl", "ttc_front", "cost_exec", "cost_exec__efficient"):
        assert schema.field(name).type == pa.float64()
    assert pa.types.is_dictionary(schema.field("config").type)
    assert pq.ParquetFile(exported / STEPS_FILE).metadata.row_group(0).column(0) \
        .compression == "ZSTD"


def _rewrite(directory: Path, name: str, change: Callable[[pa.Table], pa.Table]) -> None:
    """Replace a Parquet file by ``change`` of it, with its sha256 updated in the manifest."""
    path = directory / name
    pq.write_table(change(pq.read_table(path)), path)
    manifest = _manifest(directory)
    manifest["files"][name]["sha256"] = file_sha256(path)
    (directory / MANIFEST).write_text(json.dumps(manifest))


def _manifest(directory: Path) -> dict[str, Any]:
    return dict(json.loads((directory / MANIFEST).read_text()))


def _edit_manifest(directory: Path, **changes: object) -> None:
    (directory / MANIFEST).write_text(json.dumps({**_manifest(directory), **changes}))


def _retype(table: pa.Table, name: str, kind: pa.DataType) -> pa.Table:
    index = table.schema.get_field_index(name)
    return table.set_column(index, name, table.column(name).cast(kind))


DAMAGE: dict[str, tuple[Callable[[Path], object], str]] = {
    "missing file": (lambda d: (d / EPISODES_FILE).unlink(), "episodes.parquet is missing"),
    "no manifest": (lambda d: (d / MANIFEST).unlink(), "manifest.json' does not exist"),
    "manifest not JSON": (lambda d: (d / MANIFEST).write_text("{"), "is not valid JSON"),
    "foreign manifest": (lambda d: (d / MANIFEST).write_text('{"format": "x"}'),
                         "not a results dataset manifest"),
    "schema version": (lambda d: _edit_manifest(d, schema_version=3),
                       "schema version 3; this scps reads versions 1, 2"),
    "manifest key": (lambda d: _edit_manifest(d, logs={}), "'logs' is missing or not a JSON array"),
    "manifest logs": (lambda d: _edit_manifest(d, logs=_manifest(d)["logs"][1:]),
                      "runs.parquet does not list the logs of manifest.json"),
    "changed file": (lambda d: (d / RUNS_FILE).write_bytes((d / RUNS_FILE).read_bytes() + b"x"),
                     "runs.parquet does not match the sha256 in manifest.json"),
    "dropped column": (lambda d: _rewrite(d, STEPS_FILE, lambda t: t.drop_columns(["speed"])),
                       r"steps.parquet does not match schema version 2: lacks column\(s\) speed"),
    "extra column": (lambda d: _rewrite(d, RUNS_FILE, lambda t: t.append_column(
        "colour", pa.array(["red"] * t.num_rows))), r"has unexpected column\(s\) colour"),
    "column type": (lambda d: _rewrite(d, STEPS_FILE,
                                       lambda t: _retype(t, "speed", pa.float32())),
                    r"speed is float \(expected double\)"),
    "rows": (lambda d: _rewrite(d, STEPS_FILE, lambda t: t.slice(0, t.num_rows - 1)),
             "steps.parquet: its rows do not match runs.parquet"),
}


@pytest.mark.parametrize("damage", list(DAMAGE))
def test_bad_dataset_is_one_clear_error(damage: str, exported: Path, tmp_path: Path) -> None:
    broken = tmp_path / "broken"
    shutil.copytree(exported, broken)
    harm, message = DAMAGE[damage]
    harm(broken)
    with pytest.raises(ScpsError, match=message):
        load_dataset(broken)


def test_dataset_paths(exported: Path, logs: Path) -> None:
    assert find_dataset([exported]) == exported
    assert find_dataset([exported / MANIFEST]) == exported
    assert find_dataset([logs]) is None
    with pytest.raises(ScpsError, match="analyse it on its own"):
        find_dataset([exported, logs])
    runs, notes = read_runs([next(logs.rglob("*.mcap"))], recost=EXPORT)
    with pytest.raises(ScpsError, match="holds logs"):
        write_dataset(logs, runs, notes, recost_profiles=SHIPPED, root=logs, command="")
    with pytest.raises(ValueError, match="was not re-costed under cautious"):
        write_dataset(logs.parent / "plain", read_runs([logs], recost=PLAN)[0], [],
                      recost_profiles=SHIPPED, root=logs, command="")


# ----------------------------------------------------------------------------- command line
def analyze(*args: str | Path) -> subprocess.CompletedProcess[str]:
    """Run ``scps analyze ARGS`` in a subprocess."""
    return subprocess.run([sys.executable, "-m", "scps.cli", "analyze", *map(str, args)],
                          capture_output=True, text=True, timeout=300)


def _outputs(out: Path) -> list[str]:
    return ["--tables", str(out / "tables"), "--figures", str(out / "figures"), "--json",
            str(out / "report.json"), "--paper", "--profile", "efficient"]


def test_cli_end_to_end(logs: Path, tmp_path: Path) -> None:
    data = tmp_path / "dataset"
    first = analyze(logs, "--export-dataset", data, *_outputs(tmp_path / "logs"))
    assert first.returncode == 0, first.stderr
    assert f"results dataset written to {data}" in first.stdout
    second = analyze(data, *_outputs(tmp_path / "data"))
    assert second.returncode == 0, second.stderr
    assert f"note: read from the results dataset {data}, not from logs" in second.stdout
    manifest = json.loads((data / MANIFEST).read_text())
    assert manifest["command"] == shlex.join(["scps", "analyze", str(logs), "--export-dataset",
                                              str(data), *_outputs(tmp_path / "logs")])
    for kind in ("tables", "figures"):
        files = sorted(p.name for p in (tmp_path / "logs" / kind).iterdir())
        assert files == sorted(p.name for p in (tmp_path / "data" / kind).iterdir())
        for name in files:
            if not name.endswith(".pdf"):  # a PDF holds its creation time
                assert (tmp_path / "logs" / kind / name).read_bytes() == \
                    (tmp_path / "data" / kind / name).read_bytes(), name
    assert len(files) == 6
    a = json.loads((tmp_path / "logs" / "report.json").read_text())
    b = json.loads((tmp_path / "data" / "report.json").read_text())
    assert b["inputs"].pop("dataset") == {"path": str(data), "logs": 26, "schema_version": 2,
                                          "command": manifest["command"]}
    assert a == b

    def lines(result: subprocess.CompletedProcess[str]) -> list[str]:
        return [line for line in result.stdout.splitlines()
                if str(tmp_path) not in line and "results dataset" not in line]

    assert lines(first) == lines(second)


@pytest.mark.parametrize("case", ["schema version", "other profile"])
def test_cli_bad_dataset_is_one_line(case: str, exported: Path, tmp_path: Path) -> None:
    broken = tmp_path / "broken"
    shutil.copytree(exported, broken)
    if case == "schema version":
        _edit_manifest(broken, schema_version=7)
        result, message = analyze(broken), "schema version 7; this scps reads versions 1, 2"
    else:
        sporty = tmp_path / "sporty.toml"
        sporty.write_text(profile_to_toml(dataclasses.replace(EFFICIENT, name="sporty")))
        result = analyze(broken, "--profile", sporty)
        message = "the dataset stores costs under cautious, efficient only; re-cost from the logs"
    assert result.returncode == 2 and "Traceback" not in result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("scps analyze: error: ") and message in lines[0]
