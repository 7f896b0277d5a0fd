"""``scps analyze`` end to end on logs recorded with the tiny model, as a subprocess."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from log_reference import iter_steps

from record.logs.hashing import sha256_file
from record.runner.config import RunConfig, Task, model_suffix, task_path
from record.runner.run import run_tasks

EXPECTED_TABLE_FILES = {f"table{n}.{ext}" for n in (2, 3, 5) for ext in ("md", "csv", "tex")}
EXPECTED_FIGURES = {f"{name}.{ext}" for name in ("fig2_action_rates", "fig3_kl_sweep",
                                                 "cost_breakdown") for ext in ("png", "pdf")}


def analyze(*args: str | Path) -> subprocess.CompletedProcess[str]:
    """Run ``scps analyze ARGS`` in a subprocess."""
    return subprocess.run([sys.executable, "-m", "scps.cli", "analyze", *map(str, args)],
                          capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory, tiny_model: Path, short_env: Path) -> Path:
    """Unsupervised and adaptive, 2 experiments x 3 short episodes, recorded for real."""
    root = tmp_path_factory.mktemp("recorded")
    tasks = []
    for method in ("unsupervised", "adaptive"):
        config = RunConfig(env=str(short_env), model=tiny_model, episodes=3, method=method)
        tasks += [Task(config, k, task_path(root, config, k)) for k in range(2)]
    run_tasks(tasks, progress=False)
    return root


def test_end_to_end(logs: Path, tmp_path: Path, tiny_model: Path) -> None:
    out = tmp_path / "out"
    result = analyze(logs, "--json", out / "report.json", "--tables", out / "tables",
                     "--figures", out / "figures", "--paper", "--profile", "efficient",
                     "--env-in", "short")
    assert result.returncode == 0, result.stderr
    model = model_suffix(sha256_file(tiny_model))  # not the shipped DQN: named by its digest
    assert model == f"__model{sha256_file(tiny_model)[:8]}"
    assert f"short__unsupervised__cautious{model}" in result.stdout
    assert f"short__unsupervised__efficient{model} (re-costed from cautious)" in result.stdout
    # the recorder's folders carry the names analyze labels the configurations by
    assert {p.name for p in logs.iterdir()} == {f"short__unsupervised__cautious{model}",
                                               f"short__adaptive__cautious__delta0.1{model}"}
    written = {p.name for p in (out / "tables").iterdir()}
    assert written == EXPECTED_TABLE_FILES | {"metrics.csv", "claims.md", "claims.csv"}
    assert {p.name for p in (out / "figures").iterdir()} == EXPECTED_FIGURES
    table2 = (out / "tables" / "table2.md").read_text()
    assert "| Unsupervised |" in table2 and "33.07 ± 2.62" in table2
    report = json.loads((out / "report.json").read_text())
    entries = {c["config"].removesuffix(model): c for c in report["configurations"]}
    assert all(c["config"].endswith(model) for c in report["configurations"])
    assert set(entries) == {"short__unsupervised__cautious", "short__unsupervised__efficient",
                            "short__adaptive__cautious__delta0.1"}
    adaptive = entries["short__adaptive__cautious__delta0.1"]
    assert (adaptive["experiments"], adaptive["episodes"]) == (2, 6)
    for metric in ("collision_rate_per_hour", "cost_rate_per_hour", "speed_mps"):
        assert {"mean", "sem", "ci95"} <= set(adaptive[metric])
    assert adaptive["recost"]["profile"] == "efficient"
    assert adaptive["paired_vs_unsupervised"]["baseline"] == f"short__unsupervised__cautious{model}"
    assert report["inputs"]["runs"] == 4 and report["inputs"]["incomplete_episodes"] == 0


def test_rates_equal_the_slow_path(logs: Path, tmp_path: Path) -> None:
    """Collision, cost and speed per experiment recomputed from the step messages one by one."""
    result = analyze(logs, "--json", tmp_path / "r.json")
    assert result.returncode == 0, result.stderr
    entries = {c["config"]: c for c in json.loads((tmp_path / "r.json").read_text())
               ["configurations"]}
    checked = 0
    for path in sorted(logs.rglob("*.mcap")):
        steps = list(iter_steps(path))
        hours = len(steps) * 1.0 / 3600.0
        collisions = sum(s.is_last and s.crashed for s in steps)
        cost = sum(s.cost[s.action] for s in steps)
        speed = sum(s.speed for s in steps) / len(steps)
        entry = entries[path.parent.name]
        experiment = path.stem.removeprefix("exp")
        assert entry["collision_rate_per_hour"]["per_experiment"][experiment] == \
            collisions / hours
        assert entry["cost_rate_per_hour"]["per_experiment"][experiment] == cost / hours
        assert entry["speed_mps"]["per_experiment"][experiment] == pytest.approx(speed,
                                                                                 rel=1e-12)
        checked += 1
    assert checked == 4


def test_truncated_log_reports_incomplete_episodes(logs: Path, tmp_path: Path) -> None:
    source = next(logs.rglob("exp0.mcap"))
    data = source.read_bytes()
    torn = tmp_path / "torn" / "exp0.mcap.partial"
    torn.parent.mkdir()
    torn.write_bytes(data[: int(len(data) * 0.6)])
    result = analyze(torn.parent, "--json", tmp_path / "r.json")
    assert result.returncode == 0, result.stderr
    assert "truncated log with" in result.stdout
    assert "of 3 planned; 1 incomplete episode(s) left out" in result.stdout
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["inputs"]["incomplete_episodes"] == 1
    assert 0 < report["inputs"]["episodes"] < 3


def flip_inside_a_chunk(data: bytearray) -> None:
    """Flip one byte in the compressed records of the chunk that holds the file's middle byte.

    Inside a chunk's payload the flip is a CRC (or decompression) failure whatever the layout;
    the middle byte itself may be a record length, which can read as a torn tail instead.
    """
    offset, target = 8, len(data) // 2  # after the magic
    while True:
        opcode, length = data[offset], int.from_bytes(data[offset + 1:offset + 9], "little")
        body = offset + 9
        if opcode == 0x06 and body + length > target:  # Chunk
            compression = int.from_bytes(data[body + 28:body + 32], "little")
            records = body + 32 + compression + 8
            data[(records + body + length) // 2] ^= 0xFF
            return
        offset = body + length


def test_corrupt_file_is_one_clear_error_or_skipped(logs: Path, tmp_path: Path) -> None:
    mixed = tmp_path / "mixed"
    shutil.copytree(logs, mixed)
    victim = next(mixed.rglob("exp1.mcap"))
    data = bytearray(victim.read_bytes())
    flip_inside_a_chunk(data)
    victim.write_bytes(bytes(data))
    result = analyze(mixed)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr
    assert lines[0].startswith("scps analyze: error: ") and str(victim) in lines[0]
    assert "corrupt log" in lines[0]
    skipped = analyze(mixed, "--skip-bad")
    assert skipped.returncode == 0, skipped.stderr
    assert "warning: skipped" in skipped.stderr and str(victim) in skipped.stderr
    assert "Configurations" in skipped.stdout


@pytest.mark.parametrize(("args", "message"), [
    ((), "no log paths given"),
    (("EMPTY",), "no SCPS logs"),
    (("MISSING",), "no such file or directory"),
    (("FOREIGN",), "not a readable MCAP file"),
    (("LOGS", "--profile", "reckless"), "reckless"),
])
def test_bad_input_is_one_clear_line(args: tuple[str, ...], message: str, logs: Path,
                                     tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    (tmp_path / "foreign.mcap").write_text("hello")
    names = {"EMPTY": tmp_path / "empty", "MISSING": tmp_path / "nope",
             "FOREIGN": tmp_path / "foreign.mcap", "LOGS": logs}
    result = analyze(*[names.get(a, a) for a in args])
    assert result.returncode == 2
    assert message in result.stderr and "Traceback" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
