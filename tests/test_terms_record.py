"""Custom terms through recording: logged by name with their params, verified, and a term that
fails mid-recording stops it without a log that looks complete."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from record.logs.logread import logged_terms, read_columns, read_log
from record.logs.verify import verify_log
from record.runner.config import RunConfig, Task
from record.runner.run import record_task
from record.sim.scenes import recost
from scps.costs import NORM_NAMES, describe_terms
from scps.profiles import load_profile, parse_profile
from scps.terms import CostTermError

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "in-distribution_adaptive_cautious_3ep.mcap"

MODULE = """
import numpy as np

CALLS = [0]

def slow_speed(scene, ctx, *, min_speed_mps):
    return (ctx.next_speed_mps < min_speed_mps).astype(np.float64)

def near_front(scene, ctx, *, gap_m):
    return np.where(ctx.front.gap_m < gap_m, 1.0, 0.0)

def fails_late(scene, ctx):
    CALLS[0] += len(scene)  # states seen: the batch simulator decides a frame's rows at once
    if CALLS[0] > 6:
        raise ZeroDivisionError("late failure")
    return np.zeros((len(scene), 5))
"""

PROFILE = """
name = "custom"
[norms]
speed_limit_mps = 25.0
following_distance_m = 15.0
min_ttc_s = 3.0
lane_preference = "right"
[norms.custom.SlowSpeed]
function = "{module}:slow_speed"
weight = 0.5
params = {{ min_speed_mps = 100.0 }}
[constraints.custom.NearFront]
function = "{module}:near_front"
params = {{ gap_m = 3.0 }}
"""


def write_profile(folder: Path, module: str, extra: str = "") -> Path:
    (folder / f"{module}.py").write_text(textwrap.dedent(MODULE))
    path = folder / "custom.toml"
    path.write_text(PROFILE.format(module=module) + extra)
    return path


@pytest.fixture(scope="module")
def custom_log(tmp_path_factory: pytest.TempPathFactory, tiny_model: Path,
               short_env: Path) -> tuple[Path, Path]:
    folder = tmp_path_factory.mktemp("custom")
    profile = write_profile(folder, "record_terms_a")
    path = folder / "custom.mcap"
    record_task(Task(RunConfig(env=str(short_env), model=tiny_model, episodes=2,
                               profile=str(profile)), 0, path))
    return path, profile


def test_every_term_is_logged_by_name_with_params(custom_log: tuple[Path, Path]) -> None:
    path, profile_path = custom_log
    contents, columns = read_columns(path)
    terms = logged_terms(contents.metadata)
    assert terms == json.loads(contents.metadata["terms"])
    assert [t["name"] for t in terms] == ["CollisionConstraint", "LaneChangeCollisionConstraint",
                                          "NearFront", *NORM_NAMES, "SlowSpeed"]
    custom = {t["name"]: t for t in terms if not t["builtin"]}
    assert custom["SlowSpeed"] == {"name": "SlowSpeed", "kind": "norm", "builtin": False,
                                        "function": "record_terms_a:slow_speed",
                                        "weight": 0.5, "params": {"min_speed_mps": 100.0}}
    assert custom["NearFront"]["kind"] == "constraint"
    speed = next(t for t in terms if t["name"] == "SpeedNorm")
    assert speed["params"] == {"speed_limit_mps": 25.0} and speed["builtin"]
    profile = load_profile(profile_path)
    assert parse_profile(contents.metadata["profile_toml"]) == profile
    recomputed = recost(columns, profile)
    for name in ("SlowSpeed", "NearFront"):
        assert columns[name].shape == (len(columns["step"]), 5)
        np.testing.assert_array_equal(columns[name], {**recomputed.norms,
                                                      **recomputed.constraints}[name])
    np.testing.assert_array_equal(columns["cost"], recomputed.cost)
    np.testing.assert_array_equal(columns["violation"], recomputed.violation)


def test_verify_needs_the_profile_file_for_custom_terms(custom_log: tuple[Path, Path]) -> None:
    path, profile_path = custom_log
    with pytest.raises(CostTermError, match=r"constraint 'NearFront' .*--profile FILE"):
        verify_log(path)
    assert verify_log(path, load_profile(profile_path)).ok
    with pytest.raises(ValueError, match="differs from the one the log was recorded with"):
        verify_log(path, load_profile("efficient"))


def test_logs_from_before_terms_metadata_stay_readable() -> None:
    """A record of a writer before the ``terms`` key (and the digest): upgrade() derives it."""
    recorded = read_log(FIXTURE).metadata
    older = {k: v for k, v in recorded.items() if k not in ("terms", "metadata_sha256")}
    terms = logged_terms(older)
    assert terms == describe_terms(load_profile("cautious"))
    assert [t["name"] for t in terms if t["kind"] == "norm"] == list(NORM_NAMES)


def test_a_term_failing_mid_recording_stops_it(tmp_path: Path, tiny_model: Path,
                                               short_env: Path) -> None:
    profile = write_profile(tmp_path, "record_terms_b", '\n[norms.custom.Late]\n'
                            'function = "record_terms_b:fails_late"\n')
    out = tmp_path / "late.mcap"
    result = subprocess.run(
        [sys.executable, "-m", "scps.cli", "record", "--env", str(short_env), "--model",
         str(tiny_model), "--episodes", "3", "--workers", "1", "--profile", str(profile),
         "--out", str(out), "--no-progress"], capture_output=True, text=True, timeout=300)
    assert result.returncode != 0
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr
    assert f"{profile}: norm 'Late' (record_terms_b:fails_late): raised ZeroDivisionError: " \
           "late failure" in lines[0]
    assert not out.exists(), "a recording stopped by a failing term must not look complete"
    partial = out.with_name(out.name + ".partial")
    if partial.exists():  # the finished episodes before the failure, in a file named partial
        assert len(read_log(partial).episodes) < 3


def test_replay_shows_custom_terms_by_name(custom_log: tuple[Path, Path], recorded_log: Path,
                                          tmp_path: Path) -> None:
    from rerun.chunk import RrdReader

    from replay.reshape import logged_settings, override_settings, replay
    from scps.cli import main

    path, profile_path = custom_log
    contents, columns = read_columns(path)
    logged = logged_settings(contents.metadata)
    own = replay(columns, logged, override_settings(logged, delta=0.5))  # runs no user code
    assert not own.costs.recomputed and "SlowSpeed" in own.costs.norms
    np.testing.assert_array_equal(own.costs.norms["SlowSpeed"], columns["SlowSpeed"])
    assert "NearFront" in own.costs.constraints
    # a log recorded without custom terms, re-shaped under the custom profile, in Rerun
    out = tmp_path / "custom.rrd"
    assert main(["replay", str(recorded_log), "--profile", str(profile_path), "--save",
                 str(out)]) == 0
    _, plain_columns = read_columns(recorded_log)
    expected = recost(plain_columns, load_profile(profile_path)).norms["SlowSpeed"]
    rows = np.arange(len(plain_columns["step"]))
    store = RrdReader(out).stream().collect()
    table = store.reader(index="step", contents="/series/norms/SlowSpeed"
                         ).to_arrow_table().sort_by("step")
    name = next(n for n in table.column_names if n.endswith("Scalars:scalars"))
    values = [row[0] for row in table.column(name).to_pylist()]
    np.testing.assert_array_equal(values, expected[rows, plain_columns["action"]])


def test_analyze_reports_custom_terms_by_name(custom_log: tuple[Path, Path],
                                              recorded_log: Path) -> None:
    from matplotlib.container import BarContainer

    from analyze import figures
    from analyze.analysis import analyse
    from analyze.load import RecostPlan, load
    from analyze.report import to_json_dict

    path, profile_path = custom_log
    profile = load_profile(profile_path)
    # the custom log on its own: the logged custom columns, no code run
    own = analyse(load([path]))
    config = own.configs.index[0]
    _, columns = read_columns(path)
    executed = columns["SlowSpeed"][np.arange(len(columns["step"])), columns["action"]]
    hours = len(executed) / 3600.0  # dt = 1 s
    assert executed.any(), "the test needs executed violations of the custom norm"
    assert own.stat(config, "violations_per_hour_SlowSpeed") == pytest.approx(
        (executed > 0).sum() / hours)
    assert own.stat(config, "violation_rate_NearFront") == pytest.approx(
        (columns["NearFront"][np.arange(len(executed)), columns["action"]] > 0).mean())
    assert own.configs.at[config, "weight_SlowSpeed"] == 0.5
    entry = to_json_dict(own, None)["configurations"][0]
    assert "violation_rate_SlowSpeed" in entry["metrics"]
    fig, ax = figures.plot_cost_breakdown(own, [config])
    labels = [c.get_label() for c in ax.containers if isinstance(c, BarContainer)]
    assert labels == [*NORM_NAMES, "SlowSpeed"]
    total = sum(c[0].get_width() for c in ax.containers if isinstance(c, BarContainer))
    assert total == pytest.approx(own.stat(config, "cost_rate_per_hour") / 100)
    # a built-in-only log re-costed under the custom profile (analyze --profile FILE)
    mixed = analyse(load([recorded_log], recost=RecostPlan(every_run=profile)),
                    recost_profile=profile.name)
    _, plain = read_columns(recorded_log)
    rows = np.arange(len(plain["step"]))
    expected = recost(plain, profile).norms["SlowSpeed"][rows, plain["action"]]
    assert expected.any(), "the test needs executed violations of the custom norm"
    entry = to_json_dict(mixed, None)["configurations"][0]
    assert entry["recost"]["profile"] == "custom"
    assert entry["recost"]["metrics"]["violations_per_hour_SlowSpeed"]["mean"] == \
        pytest.approx((expected > 0).sum() / (len(rows) / 3600.0))


def test_recorder_refuses_a_custom_name_that_is_a_log_column(tmp_path: Path) -> None:
    from record.runner.rollout import supervisor_for

    (tmp_path / "record_terms_c.py").write_text(textwrap.dedent(MODULE))
    for name in ("cost", "action", "scene_x_m"):
        path = tmp_path / f"{name}.toml"
        path.write_text(PROFILE.format(module="record_terms_c").replace(
            "[norms.custom.SlowSpeed]", f"[norms.custom.{name}]"))
        with pytest.raises(ValueError, match=rf"custom term '{name}': the name is a log column"):
            supervisor_for(RunConfig(profile=str(path)))
