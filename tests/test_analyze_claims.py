"""The claims checker (:mod:`analyze.claims`) on synthetic analyses whose verdicts are known.

The main fixture builds an :class:`Analysis` directly from per-experiment metrics equal to the
paper's published means with 1 % multiplicative noise (a different pattern per configuration),
so the checker must find the paper's own claims in it — except where the paper's own table
disagrees with its text (2d, 2e: the efficient naive row). Variants of it break single claims.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
from scipy.stats import ttest_rel

from analyze import claims, stats
from analyze.analysis import Analysis, Settings, compare, filter_pairs, summarise, unsupervised_pairs
from analyze.claims import (
    DOES_NOT_HOLD,
    HOLDS,
    NOT_MEASURED,
    QUALITATIVE,
    SAME_DIRECTION,
    check_claims,
)
from analyze.load import filter_acts, is_ablation
from analyze.paper import load_paper, paper_number
from analyze.report import to_json_dict
from scps import units
from scps.costs import ACTION_NAMES

IN, ZERO = "in-distribution", "zero-shot"
EXPERIMENTS = 5
NOISE = np.array([-2.0, -1.0, 0.0, 1.0, 2.0]) * 0.01  # mean 0: the sample mean is exact
METRICS = ("collision_rate_per_hour", "cost_rate_per_hour", "speed_mps")
SWEEP = {  # delta -> (collision rate, cost rate per hour, projection share)
    0.01: (3.0, 1500.0, 0.2), 0.0316: (1.5, 900.0, 0.4), 0.1: (0.96, 651.0, 0.6),
    0.3162: (0.5, 500.0, 0.8), 1.0: (1.1, 460.0, 0.95), 3.162: (1.21, 444.0, 1.0),
    10.0: (1.21, 444.0, 1.0)}
#: Fig. 2 action rates (LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER) in TTC < 3 s steps
RATES = {"unsupervised": (0.1, 0.3, 0.1, 0.4, 0.1), "cautious": (0.15, 0.15, 0.15, 0.05, 0.5),
         "efficient": (0.1, 0.3, 0.1, 0.2, 0.3)}


def config_id(method: str, profile: str = "cautious", env: str = IN, *, filter: bool = True,
              delta: float = math.nan, beta: float = math.nan) -> str:
    """A recorder-like slug."""
    slug = f"{env}__{method}{'' if filter else '-nofilter'}__{profile}"
    if not math.isnan(delta):
        slug += f"__delta{delta:g}"
    if not math.isnan(beta):
        slug += f"__beta{beta:g}"
    return slug


def spec(method: str, profile: str = "cautious", env: str = IN, *, filter: bool = True,
         delta: float | None = None) -> dict[str, Any]:
    """Configuration attributes (the paper's delta / beta unless ``delta`` is given; the filter
    column as the loader derives it)."""
    d = (0.1 if delta is None else delta) if method == "adaptive" else math.nan
    b = 0.1 if method == "fixed" else math.nan
    return {"method": method, "profile": profile, "env": env,
            "filter": filter_acts(method, filter), "delta": d,
            "beta": b, "variant": "", "recosted_from": None, "source_config": None}


def id_of(attrs: Mapping[str, Any]) -> str:
    """The slug of a :func:`spec`."""
    return config_id(attrs["method"], attrs["profile"], attrs["env"],
                     filter=not is_ablation(attrs["method"], attrs["filter"]),
                     delta=attrs["delta"], beta=attrs["beta"])


def build(values: Mapping[str, tuple[dict[str, Any], dict[str, np.ndarray]]],
          rates: Mapping[str, np.ndarray] | None = None) -> Analysis:
    """An Analysis from per-experiment values: id -> (attributes, metric -> (experiments,))."""
    configs = pd.DataFrame({c: attrs for c, (attrs, _) in values.items()}).T
    configs.index.name = "config"
    configs["filter"] = configs["filter"].astype(bool)
    configs[["delta", "beta"]] = configs[["delta", "beta"]].astype(float)
    rows = [pd.DataFrame(metrics).assign(config=c, experiment=lambda f: range(len(f)))
            for c, (_, metrics) in values.items()]
    per_experiment = pd.concat(rows).set_index(["config", "experiment"]).sort_index()
    counts = per_experiment.groupby(level="config").size()
    configs = configs.assign(experiments=counts, episodes=counts * 100, steps=counts * 3000,
                             hours=counts * 1.0, collisions=0, incomplete_episodes=0)
    action_frames = [pd.DataFrame(r, columns=list(ACTION_NAMES)).assign(
        config=c, experiment=range(len(r))) for c, r in (rates or {}).items()]
    action_rates = (pd.concat(action_frames).set_index(["config", "experiment"]).sort_index()
                    if action_frames else pd.DataFrame())
    settings = Settings(n_resamples=500)
    return Analysis(configs=configs, per_experiment=per_experiment,
                    summary=summarise(per_experiment, settings),
                    paired=compare(per_experiment, unsupervised_pairs(configs), METRICS),
                    filter_ablation=compare(per_experiment, filter_pairs(configs), METRICS),
                    action_rates=action_rates, settings=settings)


def noisy(mean: float, shift: int) -> np.ndarray:
    """``mean`` times 1 + NOISE rotated by ``shift`` (the sample mean stays ``mean``)."""
    return mean * (1.0 + np.roll(NOISE, shift))


def paper_like() -> dict[str, tuple[dict[str, Any], dict[str, np.ndarray]]]:
    """Every configuration the claims need, at the paper's means (Tables 2, 3, 5; Fig. 3)."""
    paper = load_paper()
    out: dict[str, tuple[dict[str, Any], dict[str, np.ndarray]]] = {}
    shift = 0

    def add(attrs: dict[str, Any], means: Mapping[str, float]) -> None:
        nonlocal shift
        shift += 1
        out[id_of(attrs)] = (attrs, {m: noisy(v, shift) for m, v in means.items()})

    for table, env, profiles in ((2, IN, ("cautious", "efficient")), (3, ZERO, ("cautious",))):
        for profile in profiles:
            for method in ("unsupervised", "filter", "naive", "adaptive", "fixed", "projection"):
                means = {m: paper_number(paper, table, env, profile, method, m)[0]
                         * (100.0 if m == "cost_rate_per_hour" else 1.0) for m in METRICS}
                means = {m: v for m, v in means.items() if not math.isnan(v)}
                means["projection_share"] = SWEEP[0.1][2] if method == "adaptive" else math.nan
                add(spec(method, profile, env), means)
    for delta, (collisions, cost, share) in SWEEP.items():
        if delta != 0.1:
            add(spec("adaptive", delta=delta), {"collision_rate_per_hour": collisions,
                                                "cost_rate_per_hour": cost,
                                                "speed_mps": 24.0, "projection_share": share})
    for env in (IN, ZERO):  # Table 5: the no-filter twins, collision rate scaled as published
        for method in ("naive", "adaptive", "fixed", "projection"):
            twin = out[config_id(method, "cautious", env, delta=0.1 if method == "adaptive"
                                 else math.nan, beta=0.1 if method == "fixed" else math.nan)][1]
            change = float(paper_number(paper, 5, env, "cautious", method,
                                        "collision_rate_change_pct")[0])
            metrics = {m: v.copy() for m, v in twin.items()}
            metrics["collision_rate_per_hour"] = twin["collision_rate_per_hour"] * (1 + change / 100)
            attrs = spec(method, "cautious", env, filter=False)
            out[id_of(attrs)] = (attrs, metrics)
    return out


def paper_rates() -> dict[str, np.ndarray]:
    """Fig. 2 action rates with small noise per experiment (each row sums to 1)."""
    out = {}
    for shift, (key, config) in enumerate((("unsupervised", config_id("unsupervised")),
                                           ("cautious", config_id("adaptive", delta=0.1)),
                                           ("efficient", config_id("adaptive", "efficient",
                                                                   delta=0.1)))):
        base = np.array(RATES[key])  # a noise pattern of its own: differences vary
        out[config] = base[None, :] + np.outer(np.roll(NOISE, shift), [1, -1, 0, -1, 1]) * 0.1
    return out


@pytest.fixture(scope="module")
def paper_analysis() -> Analysis:
    return build(paper_like(), paper_rates())


def verdicts(rows: list[claims.Claim]) -> dict[str, str]:
    return {row.id: row.verdict for row in rows}


# ----------------------------------------------------------------------------- primitives
def test_relative_changes_and_interval() -> None:
    changes = stats.relative_changes(np.array([1.0, 0.0, 2.0, 3.0, math.nan]),
                                     np.array([2.0, 0.0, 0.0, 3.0, 1.0]))
    assert changes[:4].tolist() == [-50.0, 0.0, math.inf, 0.0] and math.isnan(changes[4])
    assert stats.relative_change_pct(-1.0, 0.0) == -math.inf  # one convention, scalar or not
    assert stats.percentile_interval(np.array([1.0, 2.0, math.inf, math.inf]), 0.5) == (
        1.0, math.inf)
    assert all(math.isnan(v) for v in stats.percentile_interval(np.array([1.0, math.nan]), 0.95))


def test_paired_summary_uses_the_same_zero_baseline_convention() -> None:
    assert stats.paired([1.0, 2.0], [0.0, 0.0]).relative_change_pct == math.inf
    assert stats.paired([0.0, 0.0], [0.0, 0.0]).relative_change_pct == 0.0


def test_verdict_rules() -> None:
    assert claims.order_verdict(-1.0, True, -1) == HOLDS
    assert claims.order_verdict(-1.0, False, -1) == SAME_DIRECTION
    assert claims.order_verdict(1.0, True, -1) == DOES_NOT_HOLD
    assert claims.order_verdict(0.0, True, 1) == DOES_NOT_HOLD
    assert claims.combine([HOLDS, SAME_DIRECTION, QUALITATIVE]) == SAME_DIRECTION
    assert claims.combine([HOLDS, NOT_MEASURED]) == NOT_MEASURED
    assert claims.combine([NOT_MEASURED, DOES_NOT_HOLD, HOLDS]) == DOES_NOT_HOLD
    assert claims.combine([HOLDS, HOLDS]) == HOLDS


def test_undefined_pvalue_stays_undefined() -> None:
    """Equal differences leave the t statistic undefined: p is NaN (never 0 or 1), and the
    comparison is not significant."""
    assert math.isnan(stats.paired(np.ones(4), np.ones(4)).t_pvalue)
    assert math.isnan(stats.paired(np.full(4, 2.0), np.ones(4)).t_pvalue)
    t, b = np.array([2.0, 2.1, 1.9, 2.3]), np.array([1.0, 1.2, 1.0, 1.1])
    assert stats.paired(t, b).t_pvalue == pytest.approx(float(ttest_rel(t, b).pvalue))
    frame = pd.DataFrame({"m": [2.0, 3.0, 1.0, 2.0]}, index=pd.MultiIndex.from_product(
        [["a", "b"], [0, 1]], names=["config", "experiment"]))
    comparison = claims.compare(frame, claims.Pick("a", "a"), claims.Pick("b", "b"), "m",
                                Settings())
    assert isinstance(comparison, claims.Comparison)
    assert math.isnan(comparison.p_value) and not comparison.significant
    assert claims.order_part(comparison, 1).verdict == SAME_DIRECTION
    assert "p undefined" in claims.order_part(comparison, 1).detail


# ----------------------------------------------------------------------------- the paper's data
def test_the_papers_numbers_support_its_claims(paper_analysis: Analysis) -> None:
    rows = check_claims(paper_analysis)
    got = verdicts(rows)
    assert list(got) == ["1a", "1b", "1c", "1d", "2a", "2b", "2c", "2d", "2e", "2f", "3a", "3b",
                         "4", "5a", "5b", "6a", "6b", "6c", "6d", "6e", "7a", "7b", "7c", "7d",
                         "7e", "7f", "7g", "7h", "8a", "8b", "9a", "9b", "9c", "9d", "9e"]
    # the paper's own efficient row: naive 32.80 vs unsupervised 33.07 collisions (a 0.8 %
    # difference, within the noise) and vs filter-only 31.54 (higher: the text overstates)
    assert got.pop("2d") == SAME_DIRECTION
    assert got.pop("2e") == DOES_NOT_HOLD
    assert set(got.values()) == {HOLDS}, {k: v for k, v in got.items() if v != HOLDS}
    by_id = {row.id: row for row in rows}
    assert by_id["1a"].values["paper_change_pct"] == pytest.approx(100 * (0.96 - 33.07) / 33.07)
    assert by_id["1a"].values["change_pct"] == pytest.approx(by_id["1a"].values["paper_change_pct"])
    adaptive = config_id("adaptive", delta=0.1)  # the same test as Analysis.paired
    assert by_id["1a"].values["p_value"] == pytest.approx(
        paper_analysis.paired.at[(adaptive, "collision_rate_per_hour"), "t_pvalue"])
    assert by_id["8b"].values["argmin_delta"] == 0.3162
    assert by_id["8b"].values["converged_delta"] == 3.162
    assert "collisions: claimed <" in by_id["2e"].detail


def test_checking_is_deterministic(paper_analysis: Analysis) -> None:
    assert repr(check_claims(paper_analysis)) == repr(check_claims(paper_analysis))  # NaN-safe


# ----------------------------------------------------------------------------- broken claims
def _with(values: dict[str, tuple[dict[str, Any], dict[str, np.ndarray]]], config: str,
          metric: str, new: np.ndarray) -> None:
    values[config][1][metric] = np.asarray(new, dtype=float)


def test_each_verdict_class_when_our_results_differ() -> None:
    values = paper_like()
    adaptive = config_id("adaptive", delta=0.1)
    # 1a: a halved collision rate, clearly significant -> the direction but not the size
    _with(values, adaptive, "collision_rate_per_hour", noisy(16.5, 1))
    # 3b: projection exactly as safe as adaptive -> a zero difference does not hold
    _with(values, config_id("projection"), "collision_rate_per_hour", noisy(16.5, 1))
    # 4: the filter *raises* collisions -> direction disagrees
    _with(values, config_id("filter"), "collision_rate_per_hour", noisy(38.0, 3))
    # 7b: zero-shot adaptive cost barely changes and is noisy -> not significant
    _with(values, config_id("adaptive", env=ZERO, delta=0.1), "cost_rate_per_hour",
          np.array([6000.0, 6600.0, 5800.0, 6500.0, 6100.0]))
    # 9b: removing the filter raises adaptive's collisions by 30 % -> CI excludes the 0.00 %
    nofilter = config_id("adaptive", filter=False, delta=0.1)
    _with(values, nofilter, "collision_rate_per_hour", noisy(16.5 * 1.3, 2))
    # 8: no budget converged and the collision minimum is at the largest budget
    for delta in SWEEP:
        config = adaptive if delta == 0.1 else config_id("adaptive", delta=delta)
        _with(values, config, "projection_share", np.full(EXPERIMENTS, 0.5))
    _with(values, config_id("adaptive", delta=10.0), "collision_rate_per_hour", noisy(0.1, 0))
    # 5, 6b-e: efficient adaptive not recorded; 7f-h: naive zero-shot only in one experiment
    del values[config_id("adaptive", "efficient", delta=0.1)]
    naive_zero = config_id("naive", env=ZERO)
    values[naive_zero] = (values[naive_zero][0],
                          {m: v[:1] for m, v in values[naive_zero][1].items()})
    rates = {c: r for c, r in paper_rates().items() if "efficient" not in c}
    rows = {row.id: row for row in check_claims(build(values, rates))}

    assert rows["1a"].verdict == QUALITATIVE
    assert "lies outside our 95 % CI" in rows["1a"].detail
    assert rows["1c"].verdict == HOLDS  # fixed is untouched
    assert rows["3b"].verdict == DOES_NOT_HOLD
    assert rows["4"].verdict == DOES_NOT_HOLD and "direction disagrees" in rows["4"].detail
    assert rows["7b"].verdict == DOES_NOT_HOLD and "not significant" in rows["7b"].detail
    assert rows["9b"].verdict == DOES_NOT_HOLD and "excludes the paper's 0.0 %" in rows["9b"].detail
    assert rows["9c"].verdict == HOLDS
    assert rows["8a"].verdict == HOLDS and "no budget converged" in rows["8a"].detail
    assert rows["8b"].verdict == DOES_NOT_HOLD and "δ = 10" in rows["8b"].detail
    for claim_id in ("2f", "5a", "5b", "6b", "6c", "6d", "6e"):
        assert rows[claim_id].verdict == NOT_MEASURED, claim_id
        assert "not in the logs: Adaptive (δ = 0.1), efficient" in rows[claim_id].detail
    assert rows["2d"].verdict == SAME_DIRECTION  # naive and the baselines are still there
    for claim_id in ("7f", "7g", "7h"):
        assert rows[claim_id].verdict == NOT_MEASURED
        assert "1 shared experiment(s)" in rows[claim_id].detail
    assert rows["6a"].verdict == HOLDS


def test_ordering_same_direction_not_significant() -> None:
    values = paper_like()
    # 3a: projection's cost a hair below adaptive's, within the noise
    _with(values, config_id("projection"), "cost_rate_per_hour",
          np.array([640.0, 660.0, 655.0, 645.0, 650.0]))
    _with(values, config_id("adaptive", delta=0.1), "cost_rate_per_hour",
          np.array([655.0, 645.0, 640.0, 660.0, 651.0]))
    rows = {row.id: row for row in check_claims(build(values, paper_rates()))}
    assert rows["3a"].verdict == SAME_DIRECTION
    assert "claimed <" in rows["3a"].detail


def test_an_empty_grid_measures_nothing() -> None:
    values = {config_id("unsupervised"): (spec("unsupervised"),
                                          {m: noisy(1.0, 0) for m in METRICS})}
    rows = check_claims(build(values))
    assert {row.verdict for row in rows} == {NOT_MEASURED}


# ----------------------------------------------------------------------------- outputs
def test_markdown_csv_and_json(paper_analysis: Analysis) -> None:
    rows = check_claims(paper_analysis)
    text = claims.to_markdown(rows)
    assert "| id | claim | paper | ours | verdict | detail |" in text
    assert sum(line.startswith("| 1a |") for line in text.splitlines()) == 1
    for verdict, _ in claims.RULES:
        assert sum(line.startswith(f"* **{verdict}**:") for line in text.splitlines()) == 1
    assert "*Verdicts: holds: 33, holds qualitatively: 0, same direction, not significant: 1, " \
        "does not hold: 1, not measured: 0.*" in text
    table = list(csv.DictReader(io.StringIO(claims.to_csv(rows))))
    assert [r["id"] for r in table] == [r.id for r in rows]
    assert table[0]["verdict"] == HOLDS
    report = to_json_dict(paper_analysis, load_paper())
    assert json.loads(json.dumps(report, allow_nan=False)) == report
    assert [c["id"] for c in report["claims"]] == [r.id for r in rows]
    assert report["claims"][0]["verdict"] == HOLDS
    assert set(report["claims"][0]) == {*claims.COLUMNS, "values"}
    assert "claims" not in to_json_dict(paper_analysis)


def test_cli_writes_claims_with_paper(tmp_path: Path) -> None:
    from synthetic_logs import write_grid

    from record.runner.config import RunConfig
    from scps.cli import main

    base = RunConfig(episodes=2)
    write_grid(tmp_path / "logs", [base.with_(method=m) for m in ("unsupervised", "adaptive")],
               experiments=2, episodes=2, seed=3)
    out = tmp_path / "tables"
    assert main(["analyze", str(tmp_path / "logs"), "--tables", str(out), "--resamples",
                 "200"]) == 0
    assert not (out / "claims.md").exists()
    assert main(["analyze", str(tmp_path / "logs"), "--paper", "--tables", str(out),
                 "--resamples", "200", "--json", str(tmp_path / "report.json")]) == 0
    text = (out / "claims.md").read_text(encoding="utf-8")
    assert "| 1a |" in text and "| 9e |" in text
    assert "not measured" in text  # fixed, naive, zero-shot... are not in these logs
    assert (out / "claims.csv").read_text(encoding="utf-8").startswith(
        "id,claim,paper,ours,verdict,detail\n")
    report = json.loads((tmp_path / "report.json").read_text(encoding="utf-8"))
    assert report["claims"][0]["id"] == "1a"


def test_change_ci_is_the_paired_t_interval() -> None:
    """Hand-computed: differences (1, 2, 3) on a baseline mean of 10: mean 2, SEM 1/sqrt(3),
    t(0.975, 2) = 4.302653; and 0 lies in the CI exactly when the paired t-test is not
    significant."""
    from scipy import stats as scipy_stats

    t, b = np.array([11.0, 12.0, 13.0]), np.array([10.0, 10.0, 10.0])
    half = 4.302652729911275 / np.sqrt(3.0)
    low, high = stats.relative_change_ci(t, b, 0.95)
    assert low == pytest.approx(10.0 * (2.0 - half)) and high == pytest.approx(10.0 * (2.0 + half))
    rng = np.random.default_rng(0)
    for _ in range(200):
        base = rng.uniform(5, 10, size=5)
        treated = base + rng.normal(rng.uniform(-2, 2), 1.0, size=5)
        low, high = stats.relative_change_ci(treated, base, 0.95)
        p = stats.paired(treated, base).t_pvalue
        assert (low <= 0.0 <= high) == (p >= 0.05)
        assert p == pytest.approx(scipy_stats.ttest_rel(treated, base).pvalue)


def test_ratio_rule_is_the_t_interval_of_per_experiment_changes() -> None:
    """Hand-computed: changes (+10, +20, +30) %: mean 20, SEM 10/sqrt(3)."""
    t, b = np.array([11.0, 24.0, 13.0]), np.array([10.0, 20.0, 10.0])
    half = 4.302652729911275 * 10.0 / np.sqrt(3.0)
    low, high = stats.relative_change_ci(t, b, 0.95, stats.RATIO_RULE)
    assert low == pytest.approx(20.0 - half) and high == pytest.approx(20.0 + half)
    assert all(math.isnan(v) for v in stats.relative_change_ci(t, np.array([0.0, 1.0, 1.0]),
                                                               0.95, stats.RATIO_RULE))
    with pytest.raises(ValueError, match="rule must be one of"):
        stats.relative_change_ci(t, b, 0.95, "bootstrap")


def test_a_verdict_that_flips_with_the_interval_rule_says_so() -> None:
    """Claim 7b's numbers: the difference rule gives [-81.8, -78.5] % (excludes the paper's
    -82.0 %), the ratio rule [-82.8, -77.5] % (includes it)."""
    pick = claims.Pick("x", "x")
    flips = claims.Comparison(pick, pick, "cost_rate_per_hour", (1.0, 2.0), (5.0, 6.0), n=5,
                              mean_diff=-52.1, p_value=1e-6, change_pct=-80.1, ci_lo=-81.8,
                              ci_hi=-78.5, ratio_lo=-82.8, ratio_hi=-77.5)
    verdict, _ = claims.change_verdict(flips, -82.0, -1, 0.95)
    assert verdict == QUALITATIVE
    note = claims.rule_sensitivity(flips, -82.0, -1, 0.95, verdict)
    assert note == ("rule sensitivity: the t interval of the per-experiment changes, 95 % CI "
                    "[-82.8, -77.5] %, would give \"holds\"")
    same = replace(flips, ratio_lo=-81.9, ratio_hi=-78.0)
    assert claims.rule_sensitivity(same, -82.0, -1, 0.95, verdict) == ""


def test_change_ci_of_a_rate_stops_at_minus_100_percent() -> None:
    t, b = np.array([0.0, 0.0, 3.0, 0.0, 1.0]), np.array([90.0, 100.0, 95.0, 97.0, 99.0])
    for rule in stats.RELATIVE_RULES:
        low, high = stats.relative_change_ci(t, b, 0.95, rule)
        assert low == -100.0 and -100.0 < high < -90.0, rule
    low, _ = stats.relative_change_ci(-t, b, 0.95)  # a negative metric may fall further
    assert low < -100.0


def test_levels_follow_the_confidence_setting() -> None:
    """The rules, the notes and the significance of a test are stated at the analysis'
    confidence: a paired difference with p between 0.05 and 0.10 is significant at 90 % (and
    its 90 % t interval excludes 0), not at 95 %."""
    assert Settings().alpha == 0.05 and Settings(confidence=0.9).alpha == 0.1
    at_90 = claims.rules(Settings(confidence=0.9))
    assert "our 90 % paired t CI" in at_90[0][1] and "p < 0.1)" in at_90[0][1]
    assert "95 %" not in " ".join(text for _, text in at_90)
    assert "p < 0.1)" in claims.method_notes(Settings(confidence=0.9))[1]
    assert claims.rules(Settings()) == claims.RULES
    t = np.array([1.3, 1.0, 1.45, 1.1, 1.2])
    b = np.ones(5)
    p = float(ttest_rel(t, b).pvalue)
    assert 0.05 < p < 0.10, p
    frame = pd.DataFrame({"m": [*t, *b]}, index=pd.MultiIndex.from_product(
        [["t", "b"], range(5)], names=["config", "experiment"]))
    for confidence, significant in ((0.95, False), (0.9, True)):
        comparison = claims.compare(frame, claims.Pick("t", "t"), claims.Pick("b", "b"), "m",
                                    Settings(confidence=confidence))
        assert isinstance(comparison, claims.Comparison)
        assert comparison.significant is significant
        assert (comparison.ci_lo > 0) is significant  # the interval agrees with the test
        table = claims.to_markdown([], Settings(confidence=confidence))
        assert f"our {units.level(confidence)} paired t CI" in table
