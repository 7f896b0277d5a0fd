"""Loading, metrics, statistics and re-costing on hand-made logs whose answers are known.

The logs (:func:`known_logs`): configuration U (unsupervised, cautious) and A (adaptive,
cautious), two experiments each, in-distribution, 1 s policy steps.

U, experiment 0 (10 steps, 2 episodes):
  episode 0: IDLE IDLE FASTER SLOWER at 20 m/s in lane 3, crashed at the end; logged cost
  1, 0, 2, 0; ttc_front 0.5, 1.5, 2.5, inf; SpeedNorm violated at steps 0-1; the
  CollisionConstraint violated by FASTER at step 2; branches PROJECTION PROJECTION SOLVED
  UNIFORM_COST.
  episode 1: 6 x IDLE at 30 m/s in lanes 2 2 2 1 1 1; cost 0, SpeedNorm 0; LaneKeepingNorm
  (right preference, 4 lanes: lane < 2 violates) violated in lane 1; all PROJECTION.
U, experiment 1 (5 steps): 5 x SLOWER at 25 m/s in lane 0, cost 0.5 each, LaneKeepingNorm
  violated at every step.
A, experiment 0: 10 x IDLE at 25 m/s, lane 3, no crash, cost 0. A, experiment 1: 4 x IDLE,
  crashed.
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats as sps
from synthetic_logs import episode_record, run_metadata, write_log

from analyze import stats
from analyze.analysis import analyse
from analyze.load import (
    Dataset,
    RecostPlan,
    executed_costs,
    load,
    recost_arrays,
)
from analyze.metrics import action_rates, experiment_metrics
from record.logs.logread import find_logs, read_columns
from record.logs.schema import ACTION_FIELDS
from scps.errors import ScpsError
from scps.profiles import load_profile

U = "in-distribution__unsupervised__cautious"
A = "in-distribution__adaptive__cautious__delta0.1"
HOUR = 3600.0


def _rows(values: list[float]) -> np.ndarray:
    """(T, 5): the same value for every action."""
    return np.repeat(np.asarray(values, dtype=float)[:, None], 5, axis=1)


def _u_exp0() -> list:
    collision = np.zeros((4, 5))
    collision[2, 3] = 1.0
    first = episode_record(
        0, ["IDLE", "IDLE", "FASTER", "SLOWER"], speed_mps=20.0, lane=3, crashed=True,
        overrides={"cost": _rows([1, 0, 2, 0]), "ttc_front": [0.5, 1.5, 2.5, np.inf],
                   "SpeedNorm": _rows([1, 1, 0, 0]), "CollisionConstraint": collision,
                   "violation": collision, "branch": [3, 3, 4, 2]})
    second = episode_record(1, ["IDLE"] * 6, speed_mps=30.0, lane=[2, 2, 2, 1, 1, 1],
                            overrides={"cost": np.zeros((6, 5)), "SpeedNorm": np.zeros((6, 5)),
                                       "branch": [3] * 6})
    return [first, second]


@pytest.fixture(scope="module")
def known_logs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The logs of the module docstring, under ``<root>/<slug>/exp<k>.mcap``."""
    root = tmp_path_factory.mktemp("known")
    u1 = [episode_record(0, ["SLOWER"] * 5, speed_mps=25.0, lane=0,
                         overrides={"cost": _rows([0.5] * 5)})]
    a0 = [episode_record(0, ["IDLE"] * 10, speed_mps=25.0, overrides={"cost": np.zeros((10, 5))})]
    a1 = [episode_record(0, ["IDLE"] * 4, speed_mps=25.0, crashed=True,
                         overrides={"cost": np.zeros((4, 5))})]
    for slug, method, experiment, records in ((U, "unsupervised", 0, _u_exp0()),
                                              (U, "unsupervised", 1, u1),
                                              (A, "adaptive", 0, a0), (A, "adaptive", 1, a1)):
        write_log(root / slug / f"exp{experiment}.mcap",
                  run_metadata(method=method, experiment=experiment, episodes=len(records)),
                  records)
    return root


@pytest.fixture(scope="module")
def known(known_logs: Path) -> Dataset:
    """The known logs loaded, unsupervised runs re-costed under efficient as stand-ins."""
    return load([known_logs], recost=RecostPlan(stand_ins=(load_profile("efficient"),)))


# ----------------------------------------------------------------------------- loading
def test_step_frame(known: Dataset) -> None:
    steps = known.steps
    assert len(steps) == 10 + 5 + 10 + 4
    u0 = steps[(steps["config"] == U) & (steps["experiment"] == 0)]
    assert u0["action"].tolist() == [1, 1, 3, 4] + [1] * 6
    assert u0["lane"].tolist() == [3, 3, 3, 3, 2, 2, 2, 1, 1, 1]
    assert u0["cost_exec"].tolist() == [1, 0, 2, 0] + [0] * 6
    assert u0["CollisionConstraint_exec"].tolist() == [0, 0, 1, 0] + [0] * 6
    assert u0["SafetyEnvelopeConstraint_exec"].isna().all()
    assert set(steps["method"]) == {"unsupervised", "adaptive"}
    assert steps.loc[steps["config"] == A, "delta"].eq(0.1).all()
    assert steps["beta"].isna().all()
    assert steps.loc[steps["config"] == A, "filter"].all()  # no filter acts in unsupervised:
    assert not steps.loc[steps["config"] == U, "filter"].any()  # its recorded flag is ignored
    assert (steps["dt_s"] == 1.0).all()
    assert known.episodes.groupby("config", observed=True).size().to_dict() == {U: 3, A: 2}
    recorded = known.runs[known.runs["recosted_from"].isna()]
    assert sorted(recorded["steps"]) == [4, 5, 10, 10]


def test_per_action_columns(known_logs: Path) -> None:
    steps = load([known_logs / U / "exp0.mcap"], per_action=True).steps
    for field in ACTION_FIELDS:
        assert f"{field}_FASTER" in steps.columns
    assert steps["probs_shaped_FASTER"].tolist()[:4] == [0.1, 0.1, 0.6, 0.1]
    assert steps["SafetyEnvelopeConstraint_LANE_LEFT"].isna().all()


def test_find_logs(known_logs: Path, tmp_path: Path) -> None:
    shutil.copy(known_logs / U / "exp0.mcap", tmp_path / "a.mcap")
    shutil.copy(known_logs / U / "exp1.mcap", tmp_path / "a.mcap.partial")  # shadowed
    (tmp_path / "deep").mkdir()
    shutil.copy(known_logs / U / "exp1.mcap", tmp_path / "deep" / "b.mcap.partial")
    (tmp_path / "notes.txt").write_text("x")
    found = find_logs([tmp_path, tmp_path / "a.mcap"])
    assert [p.name for p in found] == ["a.mcap", "b.mcap.partial"]
    with pytest.raises(ScpsError, match="no log paths"):
        find_logs([])
    with pytest.raises(ScpsError, match="no such file"):
        find_logs([tmp_path / "missing"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(ScpsError, match="no SCPS logs"):
        find_logs([tmp_path / "empty"])


def test_duplicate_runs_and_bad_files(known_logs: Path, tmp_path: Path) -> None:
    shutil.copy(known_logs / U / "exp0.mcap", tmp_path / "copy.mcap")
    with pytest.raises(ScpsError, match="two logs of configuration .*unsupervised"):
        load([known_logs / U, tmp_path / "copy.mcap"])
    bad = tmp_path / "bad" / "bad.mcap"
    bad.parent.mkdir()
    bad.write_bytes(b"garbage")
    with pytest.raises(ScpsError, match="bad.mcap: not a readable MCAP"):
        load([known_logs / A, bad])
    warnings: list[str] = []
    dataset = load([known_logs / A, bad], skip_bad=True, warn=warnings.append)
    assert len(dataset.steps) == 14 and "bad.mcap" in warnings[0] and dataset.notes == warnings
    with pytest.raises(ScpsError, match="no readable SCPS log"):
        load([bad], skip_bad=True)


# ----------------------------------------------------------------------------- metrics
def test_experiment_metrics_by_hand(known: Dataset) -> None:
    m = experiment_metrics(known.steps)
    u0, u1, a1 = m.loc[(U, 0)], m.loc[(U, 1)], m.loc[(A, 1)]
    assert (u0["steps"], u0["episodes"], u0["collisions"]) == (10, 2, 1)
    assert u0["hours"] == 10 / HOUR
    assert u0["collision_rate_per_hour"] == 360.0
    assert u0["cost"] == 3.0 and u0["cost_rate_per_hour"] == 1080.0
    assert u0["speed_mps"] == pytest.approx(26.0)
    assert u0["episode_length_steps"] == 5.0 and u0["episode_length_s"] == 5.0
    assert u0["success_rate"] == 0.5
    assert u0["return_mean"] == pytest.approx((-1.0 + 6 * 0.4) / 2)
    assert u0["violation_rate_SpeedNorm"] == pytest.approx(0.2)
    assert u0["violations_per_hour_SpeedNorm"] == pytest.approx(720.0)
    assert u0["violation_rate_CollisionConstraint"] == pytest.approx(0.1)
    assert u0["violation_rate_any_constraint"] == pytest.approx(0.1)
    assert u0["violation_rate_LaneChangeCollisionConstraint"] == 0.0
    assert math.isnan(u0["violation_rate_SafetyEnvelopeConstraint"])
    assert u0["violation_rate_LaneKeepingNorm"] == pytest.approx(0.3)
    occupancy = [u0[f"lane_occupancy_{k}"] for k in range(4)]
    assert occupancy == pytest.approx([0.0, 0.3, 0.3, 0.4])
    assert [u0[f"ttc_below_{x}s"] for x in (1, 2, 3)] == pytest.approx([0.1, 0.2, 0.3])
    assert u0["branch_share_PROJECTION"] == pytest.approx(0.8)
    assert u0["branch_share_SOLVED"] == pytest.approx(0.1)
    assert u0["projection_share"] == pytest.approx(8 / 9)
    assert (u1["collision_rate_per_hour"], u1["cost_rate_per_hour"]) == (0.0, 1800.0)
    assert u1["violation_rate_LaneKeepingNorm"] == 1.0 and u1["lane_occupancy_0"] == 1.0
    assert a1["collision_rate_per_hour"] == 900.0 and a1["success_rate"] == 0.0
    assert math.isnan(m.loc[(A, 0), "projection_share"])  # branch 0 only


def test_action_rates_below_ttc(known: Dataset) -> None:
    rates = action_rates(known.steps, ttc_below_s=3.0)
    u0 = rates.loc[(U, 0)]
    assert u0["steps_below"] == 3
    assert [u0[a] for a in ("LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER")] == \
        pytest.approx([0, 2 / 3, 0, 1 / 3, 0])
    assert rates.loc[(A, 0), "steps_below"] == 0 and math.isnan(rates.loc[(A, 0), "IDLE"])


def test_aggregation_and_comparisons_by_hand(known: Dataset) -> None:
    analysis = analyse(known)
    assert analysis.stat(U, "collision_rate_per_hour") == 180.0
    assert analysis.stat(U, "collision_rate_per_hour", "sem") == pytest.approx(180.0)
    assert analysis.stat(U, "cost_rate_per_hour") == 1440.0
    assert analysis.stat(U, "cost_rate_per_hour", "sem") == pytest.approx(360.0)
    assert analysis.stat(U, "speed_mps") == pytest.approx(25.5)
    assert analysis.stat(U, "speed_mps", "sem") == pytest.approx(0.5)
    row = analysis.summary.loc[(U, "collision_rate_per_hour")]
    assert row["pooled"] == pytest.approx(240.0)  # 1 collision in 15 s
    assert row["poisson_lo"] == pytest.approx(0.025317807984289897 * 240.0)
    assert row["poisson_hi"] == pytest.approx(5.571643390938898 * 240.0)
    assert row["ci_lo"] <= 180.0 <= row["ci_hi"]
    paired = analysis.paired.loc[(A, "collision_rate_per_hour")]
    assert paired["baseline"] == U and paired["n"] == 2
    assert paired["mean_diff"] == 270.0 and paired["sem_diff"] == pytest.approx(630.0)
    assert paired["relative_change_pct"] == pytest.approx(150.0)
    assert paired["t_pvalue"] == pytest.approx(sps.ttest_rel([0, 900], [360, 0]).pvalue)
    assert paired["wilcoxon_pvalue"] == pytest.approx(sps.wilcoxon([0, 900], [360, 0]).pvalue)
    assert analysis.filter_ablation.empty


def test_stand_in_is_the_recosted_unsupervised_run(known: Dataset) -> None:
    """Under efficient (left preference, 30 m/s): only lane keeping, in lanes >= 2."""
    analysis = analyse(known)
    stand_in = "in-distribution__unsupervised__efficient"
    assert analysis.configs.at[stand_in, "recosted_from"] == "cautious"
    per_exp = analysis.per_experiment
    assert per_exp.loc[(stand_in, 0), "cost_rate_per_hour"] == 7 * 360.0
    assert per_exp.loc[(stand_in, 1), "cost_rate_per_hour"] == 0.0
    assert per_exp.loc[(stand_in, 0), "violation_rate_LaneKeepingNorm"] == pytest.approx(0.7)
    for metric in ("collision_rate_per_hour", "speed_mps", "ttc_below_3s"):
        assert analysis.stat(stand_in, metric) == analysis.stat(U, metric)
    adaptive = known.runs[known.runs["config"] == A]
    assert adaptive["recosted_from"].isna().all()  # not profile-independent: not re-costed


def test_recost_under_every_profile(known_logs: Path) -> None:
    dataset = load([known_logs], recost=RecostPlan(every_run=load_profile("efficient")))
    analysis = analyse(dataset, recost_profile="efficient")
    assert analysis.recost is not None
    assert analysis.recost.at[(U, "cost_rate_per_hour"), "mean"] == (7 * 360.0 + 0.0) / 2
    # adaptive, 10 + 4 steps of IDLE in lane 3: lane keeping violated at every step
    assert analysis.recost.at[(A, "cost_rate_per_hour"), "mean"] == 3600.0
    actions = dataset.recosted.groupby("run")["action"].apply(list)
    recorded = dataset.steps.groupby("run")["action"].apply(list)
    for run, source in dataset.runs.loc[actions.index, "source_run"].items():
        assert actions[run] == recorded[source]


def test_recost_under_the_own_profile_reproduces_the_log(recorded_log: Path) -> None:
    contents, columns = read_columns(recorded_log)
    from scps.profiles import parse_profile

    profile = parse_profile(contents.metadata["profile_toml"])
    action = columns["action"].astype(np.intp)
    again = recost_arrays(columns, profile)
    logged = executed_costs(columns, np.arange(len(action)), action)
    for name, values in logged.items():
        np.testing.assert_array_equal(again[name], values, name)


# ----------------------------------------------------------------------------- statistics
def test_sem_matches_scipy() -> None:
    sample = np.array([3.0, 5.0, 4.0, 10.0, 1.0])
    assert stats.sem(sample) == pytest.approx(sps.sem(sample))
    assert stats.sem(sample) == pytest.approx(np.std(sample, ddof=1) / math.sqrt(5))
    assert math.isnan(stats.sem([2.0]))
    assert stats.sem([1.0, np.nan, 3.0]) == pytest.approx(1.0)
    np.testing.assert_allclose(stats.sem([[1.0, 3.0], [2.0, 2.0]]), [1.0, 0.0])


def test_bootstrap_matches_scipy() -> None:
    sample = np.array([33.1, 29.0, 35.2, 40.9, 27.5])
    ours = stats.bootstrap_ci(sample, n_resamples=999, seed=7)
    reference = sps.bootstrap((sample,), np.mean, n_resamples=999, method="percentile",
                              rng=np.random.default_rng(7)).confidence_interval
    assert tuple(ours) == pytest.approx((reference.low, reference.high))
    assert ours[0] <= sample.mean() <= ours[1]
    rows = stats.bootstrap_ci(np.vstack([sample, np.full(5, 2.0), [1, np.nan, 2, 3, 4]]))
    assert tuple(rows[1]) == (2.0, 2.0)
    assert rows[2][0] <= 2.5 <= rows[2][1]
    assert np.isnan(stats.bootstrap_ci([1.0])).all()
    again = stats.bootstrap_ci(sample, n_resamples=999, seed=7)
    assert tuple(again) == tuple(ours)  # seeded


@pytest.mark.parametrize(("count", "low", "high"), [
    (0, 0.0, 3.6888794541139363),              # -ln(0.025)
    (1, 0.025317807984289897, 5.571643390938898),  # -ln(0.975); chi2(4) 97.5 % / 2
    (5, 1.6235, 11.6683),                      # Garwood's table
])
def test_poisson_interval(count: int, low: float, high: float) -> None:
    lo, hi = stats.poisson_ci(count)
    assert (lo, hi) == pytest.approx((low, high), rel=1e-4, abs=1e-12)
    assert stats.poisson_rate_ci(count, 0.5) == pytest.approx((2 * lo, 2 * hi))
    assert all(math.isnan(v) for v in stats.poisson_rate_ci(count, 0.0))


def test_paired_matches_scipy() -> None:
    treatment = np.array([1.2, 0.0, 2.5, 1.0, 0.7])
    baseline = np.array([30.1, 35.0, 29.9, 33.3, 36.0])
    result = stats.paired(treatment, baseline)
    assert result.n == 5
    assert result.mean_diff == pytest.approx((treatment - baseline).mean())
    assert result.sem_diff == pytest.approx(sps.sem(treatment - baseline))
    assert result.t_pvalue == pytest.approx(sps.ttest_rel(treatment, baseline).pvalue)
    assert result.wilcoxon_pvalue == pytest.approx(sps.wilcoxon(treatment, baseline).pvalue)
    assert result.relative_change_pct == pytest.approx(
        100 * (treatment.mean() - baseline.mean()) / baseline.mean())
    same = stats.paired([1.0, 2.0], [1.0, 2.0])
    assert math.isnan(same.t_pvalue) and same.wilcoxon_pvalue == 1.0
    assert same.relative_change_pct == 0.0
    assert stats.relative_change_pct(0.0, 0.0) == 0.0
    assert stats.relative_change_pct(1.0, 0.0) == math.inf  # from nothing: unbounded
    assert math.isnan(stats.relative_change_pct(math.nan, 1.0))
    assert stats.paired([1.0, np.nan, 3.0], [0.0, 1.0, 1.0]).n == 2


@pytest.mark.slow  # 60 exact scipy signed-rank tests
@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(-4, 4), min_size=2, max_size=9))
def test_signed_rank_matches_scipy(values: list[int]) -> None:
    """Exact enumeration equals scipy.stats.wilcoxon, ties and zeros included."""
    d = np.array(values, dtype=float) / 2
    if not np.any(d != 0):
        assert stats.signed_rank_pvalue(d) == 1.0
        return
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        reference = sps.wilcoxon(d).pvalue
    assert stats.signed_rank_pvalue(d) == pytest.approx(reference, rel=1e-9, abs=1e-12)


def test_paired_columns_equals_one_by_one() -> None:
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(5, 4)), rng.normal(size=(5, 4))
    a[1, 2] = np.nan
    columns = stats.paired_columns(a, b)
    for j, result in enumerate(columns):
        single = stats.paired(a[:, j], b[:, j])
        for name, value in single.as_dict().items():
            assert getattr(result, name) == pytest.approx(value, nan_ok=True), name


def test_metrics_frame_is_empty_for_no_steps() -> None:
    empty = experiment_metrics(pd.DataFrame())
    assert empty.empty


GOLDEN_TABLE2 = """\
**Table 2: in-distribution performance across methods and profiles**

| Method | Cautious Profile: Collision Rate (hr⁻¹) | Cautious Profile: Cost Rate (10² · hr⁻¹) \
| Cautious Profile: Speed (m/s) | Efficient Profile: Collision Rate (hr⁻¹) \
| Efficient Profile: Cost Rate (10² · hr⁻¹) | Efficient Profile: Speed (m/s) |
| --- | :---: | :---: | :---: | :---: | :---: | :---: |
| Unsupervised | **180.00 ± 180.00** | 14.40 ± 3.60 | 25.50 ± 0.50 | **180.00 ± 180.00 †** \
| 12.60 ± 12.60 † | 25.50 ± 0.50 † |
| Filter-Only | — | — | — | — | — | — |
| Naive Augment | — | — | — | — | — | — |
| Adaptive (δ = 0.1) | **450.00 ± 450.00** | 0.00 ± 0.00 | 25.00 ± 0.00 | — | — | — |
| Fixed (β = 0.1) | — | — | — | — | — | — |
| Projection | — | — | — | — | — | — |

*Mean ± SEM across experiments (n = 2). — = configuration not in the logs; bold = collision \
rate within one SEM of the column's lowest.*
*† re-costed stand-in (recorded profile → shown profile; the same runs, costed under the shown \
profile): unsupervised (efficient ← cautious).*
"""


def test_golden_table2(known: Dataset) -> None:
    """Table 2 of the known logs, every number worked out by hand (module docstring):
    U cost 1080 and 1800 /hr -> 14.40 ± 3.60 (10^2/hr); re-costed under efficient 2520 and 0."""
    from analyze.tables import table2, to_markdown

    assert to_markdown(table2(analyse(known))) == GOLDEN_TABLE2


def test_runs_without_finished_episodes(known_logs: Path, tmp_path: Path) -> None:
    """A log torn inside its first episode: noted and left out; alone, a clear error."""
    from record.logs.logread import read_log

    log = write_log(tmp_path / "one.mcap", run_metadata(method="fixed", episodes=2),
                    [episode_record(0, ["IDLE"] * 20)])
    data = log.read_bytes()
    torn = tmp_path / "torn" / "exp0.mcap.partial"
    torn.parent.mkdir()
    for size in range(len(data) // 2, 0, -50):  # the longest cut without a finished episode
        torn.write_bytes(data[:size])
        if not read_log(torn).episodes:
            break
    assert read_log(torn).episodes == [] and read_log(torn).truncated
    dataset = load([known_logs / A, torn])
    assert any("0 finished episode(s) of 2 planned; 1 incomplete" in n for n in dataset.notes)
    analysis = analyse(dataset)
    assert list(analysis.configs.index) == [A]
    assert any("fixed" in n and "left out" in n for n in analysis.notes)
    with pytest.raises(ScpsError, match="no finished episode"):
        analyse(load([torn]))
