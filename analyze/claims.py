"""The paper's claims (Sections 6.1-6.2, Appendices C, D) checked against ours, and their rules.

:func:`check_claims` turns an :class:`analyze.analysis.Analysis` and the published values
(:func:`analyze.paper.load_paper`) into one :class:`Claim` row per (sub-)claim: its id, the claim
in a few words, the paper's number(s), ours, a verdict and a machine-written detail.
:func:`to_table` lays them out for :mod:`analyze.tables` (``scps analyze --paper --tables DIR``
writes ``claims.md`` and ``claims.csv``; the JSON report gets a ``claims`` list). The numbers
come from :mod:`analyze.stats`, their printed form from :mod:`scps.units`.

Evidence and verdicts are stated once, as printed under the claims table: :func:`method_notes`
(how the numbers behind a verdict are made: paired comparisons on the experiments both
configurations share, relative changes and their paired t intervals, the bootstrap interval of
a difference of two changes) and :func:`rules` (the verdict rules, applied mechanically; a row
of several parts gets :func:`combine`'s verdict). Both take the analysis' :class:`Settings`: the
confidence level of every interval and the significance level, ``1 - confidence``, of every
test (so a change is significant exactly when its paired t interval excludes 0). The paired
t-test is used because the Wilcoxon test cannot reach p < 0.05 with the paper's 5 experiments,
and a percentile bootstrap over 5 experiments is much narrower than its nominal level. The
paper's relative changes are computed from its table means (Tables 2, 3) or read from Table 5;
its text's rounded figure ("~97 %", ">= 89 %") is shown next to them.

Fig. 3 (claims 8a, 8b): the sweep is every filtered, variant-free adaptive configuration of the
cautious profile in-distribution; a budget has *converged to the projection* when its mean
``projection_share`` >= 0.99 (the rule of :func:`analyze.analysis.converged_deltas`); the first
such budget is the convergence point (the largest budget when none converged, said in the
detail). 8a is an ordering claim between the smallest budget and the convergence point whose
sign also requires that no step between consecutive budgets up to convergence increases the cost
rate significantly; 8b's sign requires that the budget with the lowest mean collision rate comes
before the convergence point, and its significance is the paired test of that budget against the
convergence point (the minimum is selected from the same data, so this favours the claim).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
import pandas as pd

from analyze import stats, tables
from analyze.analysis import (
    CONVERGED_SHARE,
    Analysis,
    Settings,
    converged_deltas,
    find_config,
    kl_sweep,
)
from analyze.load import filter_acts
from analyze.paper import PAPER_BETA, PAPER_DELTA, load_paper, method_label, paper_number
from analyze.tables import IN_DISTRIBUTION, ZERO_SHOT, Cell, Table
from scps import units
from scps.units import COLLISION_RATE, COST_RATE, MISSING, quantity

HOLDS = "holds"
QUALITATIVE = "holds qualitatively"
SAME_DIRECTION = "same direction, not significant"
DOES_NOT_HOLD = "does not hold"
NOT_MEASURED = "not measured"
#: from the strongest to the weakest measured verdict
STRENGTH: tuple[str, ...] = (HOLDS, QUALITATIVE, SAME_DIRECTION, DOES_NOT_HOLD)
VERDICTS: tuple[str, ...] = (*STRENGTH, NOT_MEASURED)
FIG3_DELTAS: tuple[float, ...] = (0.01, 0.0316, 0.1, 0.3162, 1.0, 3.162, 10.0)
COLUMNS: tuple[str, ...] = ("id", "claim", "paper", "ours", "verdict", "detail")


def rules(settings: Settings) -> tuple[tuple[str, str], ...]:
    """(verdict, rule) of every verdict, at the settings' confidence and significance levels."""
    level, alpha = units.level(settings.confidence), f"{settings.alpha:g}"
    return (
        (HOLDS, f"quantitative: the paper's percent change lies in our {level} paired t CI of the "
                "relative change, whose low end is clamped at -100 % for rates, speeds and "
                "shares (no-effect claims: 0 lies in it); ordering: our difference has the "
                "claimed sign and is significant (paired t-test on shared experiments, "
                f"p < {alpha})."),
        (QUALITATIVE, "quantitative: the paper's number is outside our CI, but our change has "
                      "its direction and is significant."),
        (SAME_DIRECTION, "ordering: our difference has the claimed sign but is not significant."),
        (DOES_NOT_HOLD, "the direction disagrees, or (quantitative) the change is not "
                        "significant, or (no-effect) our CI excludes 0."),
        (NOT_MEASURED, "a configuration the claim needs is not in the logs, or fewer than two "
                       "experiments are shared."),
    )


def method_notes(settings: Settings) -> tuple[str, ...]:
    """How the numbers behind the verdicts are made, printed under the rules."""
    return (
        "Comparisons are paired on shared experiments; relative changes are 100 (treatment − "
        f"baseline) / baseline of the means; cost rates in {COST_RATE.unit} (as the tables).",
        "The CI of a relative change is the paired t interval of the mean difference divided by "
        f"the baseline's mean (so it excludes 0 exactly when p < {settings.alpha:g}); for a "
        "rate, speed or share its low end is clamped at -100 %. Where the t interval of the "
        "per-experiment changes would give another verdict, the detail says so (\"rule "
        "sensitivity\").",
        "A p-value is undefined when every paired difference is the same (the t statistic has no "
        "spread); it then counts as not significant. pp = percentage points (a difference of two "
        "relative changes, with a seeded percentile bootstrap CI). See analyze/claims.py for the "
        "exact rules.",
    )


#: the default statistical settings, and the rules and notes at them
DEFAULT_SETTINGS = Settings()
RULES: tuple[tuple[str, str], ...] = rules(DEFAULT_SETTINGS)
METHOD_NOTES: tuple[str, ...] = method_notes(DEFAULT_SETTINGS)


@dataclass(frozen=True)
class Claim:
    """One row of the claims table.

    Attributes:
        id: ``1a``, ``1b``...
        claim: the claim in a few words.
        paper: the paper's number(s).
        ours: our number(s): mean ± SEM, the relative change with its CI, p-values.
        verdict: one of VERDICTS.
        detail: why (machine-written).
        values: the numbers behind ``ours`` (for the JSON report; NaN where undefined).
    """

    id: str
    claim: str
    paper: str
    ours: str
    verdict: str
    detail: str
    values: dict[str, float] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        """The fields as a plain dict."""
        return asdict(self)


@dataclass(frozen=True)
class Pick:
    """A configuration a claim needs: its id (None when not in the logs) and a readable name."""

    config: str | None
    label: str


@dataclass(frozen=True)
class Comparison:
    """A treatment against a baseline on one metric, over their shared experiments.

    Attributes:
        treatment, baseline: the two configurations.
        metric: the metric column.
        treatment_values, baseline_values: the paired per-experiment values.
        n: number of shared experiments.
        mean_diff: mean of treatment - baseline.
        p_value: two-sided paired t-test (NaN when undefined: module docstring).
        change_pct: relative change of the means [%].
        ci_lo, ci_hi: the CI of ``change_pct`` under the ``difference`` rule
            (:func:`analyze.stats.relative_change_ci`), the one verdicts use.
        ratio_lo, ratio_hi: the CI under the ``ratio`` rule (for the sensitivity note).
        alpha: the significance level (:attr:`Settings.alpha`).
    """

    treatment: Pick
    baseline: Pick
    metric: str
    treatment_values: tuple[float, ...]
    baseline_values: tuple[float, ...]
    n: int
    mean_diff: float
    p_value: float
    change_pct: float
    ci_lo: float
    ci_hi: float
    ratio_lo: float = math.nan
    ratio_hi: float = math.nan
    alpha: float = DEFAULT_SETTINGS.alpha

    @property
    def significant(self) -> bool:
        """Whether p < alpha, the settings' significance level (False when p is undefined)."""
        return self.p_value < self.alpha

    def side(self, which: str) -> str:
        """``mean ± SEM`` of ``treatment`` or ``baseline`` over the shared experiments, printed
        in the metric's unit."""
        values = np.asarray(self.treatment_values if which == "treatment" else self.baseline_values)
        shown = quantity(self.metric)
        return units.mean_sem(shown.shown(float(values.mean())),
                              shown.shown(float(stats.sem(values))))


@dataclass(frozen=True)
class Part:
    """One tested part of a claim row: its verdict, our numbers and the reason."""

    verdict: str
    ours: str
    detail: str
    values: dict[str, float] = field(default_factory=dict)


def sign(value: float) -> int:
    """-1, 0 or 1 (0 for NaN)."""
    return 0 if math.isnan(value) or value == 0 else (1 if value > 0 else -1)


def compare(frame: pd.DataFrame, treatment: Pick, baseline: Pick, metric: str,
            settings: Settings) -> Comparison | str:
    """Paired comparison of two configurations on one metric column of ``frame``.

    Args:
        frame: per-experiment values indexed by (config, experiment).
        treatment, baseline: the configurations.
        metric: the column.
        settings: the confidence and significance levels.

    Returns:
        The :class:`Comparison`, or why there is none (a reason for "not measured").
    """
    present = set(frame.index.get_level_values("config")) if not frame.empty else set()
    for side in (treatment, baseline):
        if side.config is None or side.config not in present:
            return f"not in the logs: {side.label}"
    a = frame.xs(treatment.config, level="config")[metric]
    b = frame.xs(baseline.config, level="config")[metric]
    joined = pd.concat([a, b], axis=1, join="inner", keys=["t", "b"])
    joined = joined[np.isfinite(joined.to_numpy(dtype=np.float64)).all(axis=1)]
    if len(joined) < 2:
        return (f"{len(joined)} shared experiment(s) with a finite {metric} "
                f"({treatment.label} vs {baseline.label}); two are needed")
    t, base = joined["t"].to_numpy(dtype=np.float64), joined["b"].to_numpy(dtype=np.float64)
    low, high = stats.relative_change_ci(t, base, settings.confidence, stats.DIFFERENCE_RULE)
    ratio_lo, ratio_hi = stats.relative_change_ci(t, base, settings.confidence, stats.RATIO_RULE)
    return Comparison(treatment, baseline, metric, tuple(t.tolist()), tuple(base.tolist()),
                      len(t), float((t - base).mean()), stats.paired(t, base).t_pvalue,
                      stats.relative_change_pct(float(t.mean()), float(base.mean())), low, high,
                      ratio_lo, ratio_hi, settings.alpha)


# ----------------------------------------------------------------------------- text
def _test_text(c: Comparison) -> str:
    return f"paired t-test {units.p_value(c.p_value)}, n = {c.n}"


def _direction_word(direction: int) -> str:
    return {-1: "decrease", 1: "increase"}.get(direction, "change")


def _shown(value: float, metric: str) -> str:
    """A published or measured mean in the metric's printed unit (2 decimals)."""
    return units.number(quantity(metric).shown(value))


# ----------------------------------------------------------------------------- verdicts
def change_verdict(c: Comparison, paper_pct: float, direction: int, confidence: float
                   ) -> tuple[str, str]:
    """Verdict and reason of a quantitative claim (``direction`` 0: a no-effect claim)."""
    level = units.level(confidence)
    paper = units.percent(paper_pct)
    if c.ci_lo <= paper_pct <= c.ci_hi:
        return HOLDS, f"the paper's {paper} lies in our {level} CI ({_test_text(c)})"
    if direction == 0:
        return DOES_NOT_HOLD, f"our {level} CI excludes the paper's {paper} ({_test_text(c)})"
    if sign(c.mean_diff) != direction:
        return DOES_NOT_HOLD, f"direction disagrees: ours is {units.percent(c.change_pct)}, " \
                              f"the paper's {paper} ({_test_text(c)})"
    if c.significant:
        return QUALITATIVE, f"significant {_direction_word(direction)} ({_test_text(c)}), but " \
                            f"the paper's {paper} lies outside our {level} CI"
    return DOES_NOT_HOLD, f"{_direction_word(direction)} not significant ({_test_text(c)})"


def rule_sensitivity(c: Comparison, paper_pct: float, direction: int, confidence: float,
                     verdict: str) -> str:
    """A note when the ``ratio`` interval rule would give another verdict than ``verdict``
    (empty when it gives the same one or is undefined)."""
    if math.isnan(c.ratio_lo) or math.isnan(c.ratio_hi):
        return ""
    other, _ = change_verdict(replace(c, ci_lo=c.ratio_lo, ci_hi=c.ratio_hi), paper_pct,
                              direction, confidence)
    if other == verdict:
        return ""
    return (f"rule sensitivity: the t interval of the per-experiment changes, "
            f"{units.interval(c.ratio_lo, c.ratio_hi, confidence)}, would give \"{other}\"")


def order_verdict(difference: float, significant: bool, direction: int) -> str:
    """Verdict of an ordering claim: the sign of ``difference`` against ``direction`` (+1 / -1)."""
    if sign(difference) != direction:
        return DOES_NOT_HOLD
    return HOLDS if significant else SAME_DIRECTION


def combine(verdicts: Sequence[str]) -> str:
    """The verdict of a row of several parts (module docstring)."""
    if DOES_NOT_HOLD in verdicts:
        return DOES_NOT_HOLD
    if NOT_MEASURED in verdicts or not verdicts:
        return NOT_MEASURED
    return max(verdicts, key=STRENGTH.index)


# ----------------------------------------------------------------------------- configurations
def pick(analysis: Analysis, method: str, env: str, profile: str | None, *, filter: bool = True,
         delta: float = PAPER_DELTA, beta: float = PAPER_BETA, recorded: bool = False) -> Pick:
    """The configuration of the paper's tables (``profile`` None: any; ``recorded``: no stand-in).

    Adaptive and fixed use ``delta`` / ``beta``; variants (temperature, sampling) are never used.
    """
    attributes: dict[str, object] = {
        "method": method, "env": env, "filter": filter_acts(method, filter), "variant": "",
        "delta": delta if method == "adaptive" else math.nan,
        "beta": beta if method == "fixed" else math.nan}
    if profile is not None:
        attributes["profile"] = profile
    if recorded:
        attributes["recosted_from"] = None
    label = method_label(method, delta if method == "adaptive" else math.nan,
                         beta if method == "fixed" else math.nan)
    label += "" if filter else " without filter"
    label += f", {profile}, {env}" if profile is not None else f", {env}"
    return Pick(find_config(analysis.configs, **attributes), label)


# ----------------------------------------------------------------------------- rows
def change_row(analysis: Analysis, claim_id: str, text: str, evidence: Comparison | str,
               paper_pct: float, paper_text: str, direction: int) -> Claim:
    """A quantitative claim row: our relative change and its CI against the paper's."""
    if isinstance(evidence, str):
        return Claim(claim_id, text, paper_text, MISSING, NOT_MEASURED, evidence)
    confidence = analysis.settings.confidence
    verdict, detail = change_verdict(evidence, paper_pct, direction, confidence)
    sensitivity = rule_sensitivity(evidence, paper_pct, direction, confidence, verdict)
    detail += f"; {sensitivity}" if sensitivity else ""
    ours = (f"{units.percent(evidence.change_pct)}, "
            f"{units.interval(evidence.ci_lo, evidence.ci_hi, confidence)}"
            f" ({evidence.side('treatment')} vs {evidence.side('baseline')} "
            f"{quantity(evidence.metric).unit})")
    values = {"change_pct": evidence.change_pct, "ci_lo": evidence.ci_lo,
              "ci_hi": evidence.ci_hi, "ratio_ci_lo": evidence.ratio_lo,
              "ratio_ci_hi": evidence.ratio_hi, "p_value": evidence.p_value,
              "n": float(evidence.n), "paper_change_pct": paper_pct}
    return Claim(claim_id, text, paper_text, ours, verdict, detail, values)


def order_part(evidence: Comparison | str, direction: int, name: str = "") -> Part:
    """One ordering test: the sign of treatment - baseline against ``direction``."""
    prefix = f"{name}: " if name else ""
    if isinstance(evidence, str):
        return Part(NOT_MEASURED, f"{prefix}{MISSING}", f"{prefix}{evidence}")
    verdict = order_verdict(evidence.mean_diff, evidence.significant, direction)
    relation = "<" if direction < 0 else ">"
    ours = f"{prefix}{evidence.side('treatment')} vs {evidence.side('baseline')}"
    difference = quantity(evidence.metric).shown(evidence.mean_diff)
    detail = (f"{prefix}claimed {relation}; difference {units.signed_digits(difference)}"
              f" ({_test_text(evidence)})")
    key = f"{name}." if name else ""
    return Part(verdict, ours, detail, {f"{key}mean_diff": evidence.mean_diff,
                                        f"{key}p_value": evidence.p_value,
                                        f"{key}n": float(evidence.n)})


def difference_part(a: Comparison | str, b: Comparison | str, direction: int,
                    settings: Settings) -> Part:
    """Ordering of two relative changes: ``a.change_pct - b.change_pct`` against ``direction``."""
    for evidence in (a, b):
        if isinstance(evidence, str):
            return Part(NOT_MEASURED, MISSING, evidence)
    assert isinstance(a, Comparison) and isinstance(b, Comparison)
    estimate, low, high = stats.change_difference(
        (a.treatment_values, a.baseline_values), (b.treatment_values, b.baseline_values),
        confidence=settings.confidence, n_resamples=settings.n_resamples, seed=settings.seed)
    significant = (low > 0 or high < 0) if not math.isnan(low) else False
    verdict = order_verdict(estimate, significant, direction)
    ours = f"{units.percent(a.change_pct)} vs {units.percent(b.change_pct)}"
    detail = (f"claimed difference {'<' if direction < 0 else '>'} 0; difference "
              f"{units.signed(estimate)} pp, {units.interval(low, high, settings.confidence, 'pp')}"
              f" ({'excludes' if significant else 'does not exclude'} 0)")
    return Part(verdict, ours, detail, {"difference_pct": estimate, "ci_lo": low, "ci_hi": high})


def parts_row(claim_id: str, text: str, paper_text: str, parts: Sequence[Part]) -> Claim:
    """A row of one or more parts (module docstring: :func:`combine`)."""
    values: dict[str, float] = {}
    for part in parts:
        values.update(part.values)
    return Claim(claim_id, text, paper_text, "; ".join(p.ours for p in parts),
                 combine([p.verdict for p in parts]), "; ".join(p.detail for p in parts), values)


# ----------------------------------------------------------------------------- the claims
@dataclass(frozen=True)
class Context:
    """What every claim function needs."""

    analysis: Analysis
    paper: pd.DataFrame
    env_in: str
    env_zero: str

    def ours(self, env: str) -> str:
        """Our environment name of the paper's ``env``."""
        return self.env_in if env == IN_DISTRIBUTION else self.env_zero

    def pick(self, method: str, env: str, profile: str | None = "cautious", **kw: Any) -> Pick:
        """:func:`pick` in our environment of the paper's ``env``."""
        return pick(self.analysis, method, self.ours(env), profile, **kw)

    def compare(self, treatment: Pick, baseline: Pick, metric: str,
                frame: pd.DataFrame | None = None) -> Comparison | str:
        """:func:`compare` on the per-experiment metrics (or ``frame``)."""
        frame = self.analysis.per_experiment if frame is None else frame
        return compare(frame, treatment, baseline, metric, self.analysis.settings)

    def mean(self, table: int, env: str, profile: str, method: str, metric: str) -> float:
        """A published mean in the report's units (cost per hour)."""
        value = paper_number(self.paper, table, env, profile, method, metric)[0]
        return value * (100.0 if metric == "cost_rate_per_hour" else 1.0)

    def published_pair(self, a: tuple[str, str, str], b: tuple[str, str, str], metric: str
                       ) -> str:
        """``0.96 vs 33.07``: the published means of two (method, env, profile), as printed."""
        return " vs ".join(_shown(self.mean(_table_of(env), env, profile, method, metric), metric)
                           for method, env, profile in (a, b))


def _table_of(env: str) -> int:
    return 2 if env == IN_DISTRIBUTION else 3


def _reduction_rows(ctx: Context, first: str, env: str, texts: dict[str, str]) -> list[Claim]:
    """Claims 1 / 7: adaptive and fixed against unsupervised, cautious (collisions, cost)."""
    rows = []
    letters = iter("abcd")
    baseline = ctx.pick("unsupervised", env)
    for method in ("adaptive", "fixed"):
        treatment = ctx.pick(method, env)
        label = method_label(method, PAPER_DELTA, PAPER_BETA)
        for metric, rounded in texts.items():
            table = _table_of(env)
            paper_t = ctx.mean(table, env, "cautious", method, metric)
            paper_b = ctx.mean(table, env, "cautious", "unsupervised", metric)
            shown = quantity(metric)
            paper_pct = stats.relative_change_pct(paper_t, paper_b)
            rows.append(change_row(
                ctx.analysis, f"{first}{next(letters)}",
                f"{env}, cautious: {label} cuts {shown.short} vs unsupervised by {rounded}",
                ctx.compare(treatment, baseline, metric), paper_pct,
                f"{units.percent(paper_pct)} ({_shown(paper_b, metric)} → "
                f"{_shown(paper_t, metric)}; text: {rounded})", -1))
    return rows


def _below_rows(ctx: Context, first: str, env: str, profiles: Sequence[str],
                letters: str) -> list[Claim]:
    """Claims 2 / 7: naive below unsupervised and filter-only, adaptive below naive."""
    rows = []
    names = iter(letters)
    for profile in profiles:
        naive, adaptive = ctx.pick("naive", env, profile), ctx.pick("adaptive", env, profile)
        for treatment, baseline, what in (
                ("naive", "unsupervised", "naive below unsupervised"),
                ("naive", "filter", "naive below filter-only"),
                ("adaptive", "naive", "adaptive below naive (naive underperforms SCPS)")):
            picks = {"naive": naive, "adaptive": adaptive,
                     "unsupervised": ctx.pick("unsupervised", env, profile),
                     "filter": ctx.pick("filter", env, profile)}
            parts, paper = [], []
            for metric in ("collision_rate_per_hour", "cost_rate_per_hour"):
                shown = quantity(metric)
                parts.append(order_part(ctx.compare(picks[treatment], picks[baseline], metric),
                                        -1, shown.short))
                paper.append(f"{shown.short} " + ctx.published_pair(
                    (treatment, env, profile), (baseline, env, profile), metric))
            rows.append(parts_row(f"{first}{next(names)}",
                                  f"{env}, {profile}: {what} on collisions and cost",
                                  "; ".join(paper), parts))
    return rows


def _order_row(ctx: Context, claim_id: str, text: str, treatment: tuple[str, str, str],
               baseline: tuple[str, str, str], metric: str, direction: int) -> Claim:
    """A one-part ordering row of two Table 2/3 configurations given as (method, env, profile)."""
    a, b = ctx.pick(treatment[0], treatment[1], treatment[2]), \
        ctx.pick(baseline[0], baseline[1], baseline[2])
    paper = f"{ctx.published_pair(treatment, baseline, metric)} {quantity(metric).unit}"
    return parts_row(claim_id, text, paper, [order_part(ctx.compare(a, b, metric), direction)])


def claims_1(ctx: Context) -> list[Claim]:
    """In-distribution, cautious: SCPS cuts collisions ~97 % and cost >= 89 %."""
    return _reduction_rows(ctx, "1", IN_DISTRIBUTION, {"collision_rate_per_hour": "~97 %",
                                                      "cost_rate_per_hour": "≥ 89 %"})


def claims_2(ctx: Context) -> list[Claim]:
    """In-distribution: naive improves over the baselines but underperforms SCPS."""
    return _below_rows(ctx, "2", IN_DISTRIBUTION, ("cautious", "efficient"), "abcdef")


def claims_3(ctx: Context) -> list[Claim]:
    """In-distribution, cautious: projection has lower cost but higher collisions than adaptive."""
    where = IN_DISTRIBUTION
    return [
        _order_row(ctx, "3a", f"{where}, cautious: projection has a lower cost rate than adaptive",
                   ("projection", where, "cautious"), ("adaptive", where, "cautious"),
                   "cost_rate_per_hour", -1),
        _order_row(ctx, "3b", f"{where}, cautious: projection has a (slightly) higher collision "
                   "rate than adaptive", ("projection", where, "cautious"),
                   ("adaptive", where, "cautious"), "collision_rate_per_hour", 1)]


def claims_4(ctx: Context) -> list[Claim]:
    """In-distribution: the filter alone only marginally improves safety."""
    metric, env = "collision_rate_per_hour", IN_DISTRIBUTION
    paper_t, paper_b = (ctx.mean(2, env, "cautious", m, metric) for m in ("filter", "unsupervised"))
    paper_pct = stats.relative_change_pct(paper_t, paper_b)
    evidence = ctx.compare(ctx.pick("filter", env), ctx.pick("unsupervised", env), metric)
    return [change_row(ctx.analysis, "4", f"{env}: filter-only only marginally cuts collisions "
                       "vs unsupervised", evidence, paper_pct,
                       f"{units.percent(paper_pct)} ({_shown(paper_b, metric)} → "
                       f"{_shown(paper_t, metric)})", -1)]


def claims_5(ctx: Context) -> list[Claim]:
    """Profiles: cautious has fewer collisions, efficient drives faster (adaptive)."""
    env = IN_DISTRIBUTION
    cautious, efficient = ("adaptive", env, "cautious"), ("adaptive", env, "efficient")
    return [
        _order_row(ctx, "5a", f"{env}, adaptive: cautious has a lower collision rate than "
                   "efficient", cautious, efficient, "collision_rate_per_hour", -1),
        _order_row(ctx, "5b", f"{env}, adaptive: efficient keeps higher speeds than cautious",
                   efficient, cautious, "speed_mps", 1)]


def _action_frame(analysis: Analysis) -> pd.DataFrame:
    """The Fig. 2 action rates plus ``SLOWER_OR_LANE_CHANGE``."""
    rates = analysis.action_rates
    if rates.empty:
        return rates
    return rates.assign(SLOWER_OR_LANE_CHANGE=rates[["SLOWER", "LANE_LEFT", "LANE_RIGHT"]]
                        .sum(axis=1, min_count=3))


def claims_6(ctx: Context) -> list[Claim]:
    """Fig. 2: action selection with TTC < 3 s (adaptive, delta 0.1, against unsupervised)."""
    env = IN_DISTRIBUTION
    frame = _action_frame(ctx.analysis)
    unsupervised = ctx.pick("unsupervised", env, None, recorded=True)
    cautious, efficient = (ctx.pick("adaptive", env, p) for p in ("cautious", "efficient"))
    paper = "higher (Fig. 2, no values published)"
    tests = (("6a", "cautious: SCPS picks SLOWER more often than unsupervised", cautious,
              unsupervised, "SLOWER"),
             ("6b", "efficient: SCPS picks SLOWER more often than unsupervised", efficient,
              unsupervised, "SLOWER"),
             ("6c", "efficient favours FASTER more than cautious", efficient, cautious, "FASTER"),
             ("6d", "efficient favours IDLE more than cautious", efficient, cautious, "IDLE"),
             ("6e", "cautious picks SLOWER or a lane change more than efficient", cautious,
              efficient, "SLOWER_OR_LANE_CHANGE"))
    return [parts_row(claim_id, f"{env}, TTC < 3 s: {text}", paper,
                      [order_part(ctx.compare(a, b, column, frame), 1, f"{column} rate")])
            for claim_id, text, a, b, column in tests]


def claims_7(ctx: Context) -> list[Claim]:
    """Zero-shot, cautious: SCPS cuts collisions ~99 % and cost >= 82 %; filter matters more;
    naive improves over the baselines but underperforms SCPS."""
    rows = _reduction_rows(ctx, "7", ZERO_SHOT, {"collision_rate_per_hour": "~99 %",
                                                "cost_rate_per_hour": "≥ 82 %"})
    metric = "collision_rate_per_hour"
    changes = {env: ctx.compare(ctx.pick("filter", env), ctx.pick("unsupervised", env), metric)
               for env in (ZERO_SHOT, IN_DISTRIBUTION)}
    paper = {env: stats.relative_change_pct(
        ctx.mean(_table_of(env), env, "cautious", "filter", metric),
        ctx.mean(_table_of(env), env, "cautious", "unsupervised", metric)) for env in changes}
    rows.append(parts_row(
        "7e", "cautious: filter-only cuts collisions vs unsupervised more zero-shot than "
              "in-distribution", f"{units.percent(paper[ZERO_SHOT])} vs "
              f"{units.percent(paper[IN_DISTRIBUTION])}",
        [difference_part(changes[ZERO_SHOT], changes[IN_DISTRIBUTION], -1,
                         ctx.analysis.settings)]))
    return rows + _below_rows(ctx, "7", ZERO_SHOT, ("cautious",), "fgh")


def _convergence(ctx: Context, sweep: dict[float, str]) -> tuple[float, str]:
    """The first budget converged to the projection (else the largest) and a sentence."""
    converged = converged_deltas(
        {d: ctx.analysis.stat(c, "projection_share") for d, c in sweep.items()})
    if converged:
        return converged[0], f"converged to the projection from δ = {converged[0]:g} " \
                             f"(projection share ≥ {CONVERGED_SHARE:g})"
    largest = max(sweep)
    return largest, f"no budget converged (projection share < {CONVERGED_SHARE:g}); the " \
                    f"largest, δ = {largest:g}, stands in"


def claims_8(ctx: Context) -> list[Claim]:
    """Fig. 3: the cost rate falls with delta up to convergence; collisions are lowest before."""
    sweep = kl_sweep(ctx.analysis, env=ctx.env_in)
    text_a = "Fig. 3 (cautious, in-distribution): the cost rate decreases as δ grows until " \
             "adaptive converges to the projection"
    text_b = "Fig. 3: the collision rate is lowest at a δ before that convergence"
    paper = "Fig. 3 (no values published)"
    missing = [f"{d:g}" for d in FIG3_DELTAS if not any(math.isclose(d, s, rel_tol=1e-3)
                                                          for s in sweep)]
    note = f"; budgets of the paper not in the logs: {', '.join(missing)}" if missing else ""
    if len(sweep) < 2:
        reason = f"{len(sweep)} adaptive budget(s) in the logs; two are needed{note}"
        return [Claim("8a", text_a, paper, MISSING, NOT_MEASURED, reason),
                Claim("8b", text_b, paper, MISSING, NOT_MEASURED, reason)]
    end, sentence = _convergence(ctx, sweep)
    return [_sweep_cost_row(ctx, sweep, end, text_a, paper, sentence + note),
            _sweep_collision_row(ctx, sweep, end, text_b, paper, sentence + note)]


def _sweep_pick(sweep: dict[float, str], delta: float) -> Pick:
    return Pick(sweep[delta], f"Adaptive (δ = {delta:g}), cautious")


def _sweep_cost_row(ctx: Context, sweep: dict[float, str], end: float, text: str, paper: str,
                    sentence: str) -> Claim:
    metric = "cost_rate_per_hour"
    deltas = [d for d in sweep if d <= end]
    if len(deltas) < 2:
        return Claim("8a", text, paper, MISSING, NOT_MEASURED,
                     f"{sentence}; no smaller budget to compare with")
    means = " → ".join(_shown(ctx.analysis.stat(sweep[d], metric), metric) for d in deltas)
    rises = []
    for low, high in zip(deltas, deltas[1:], strict=False):
        step = ctx.compare(_sweep_pick(sweep, high), _sweep_pick(sweep, low), metric)
        if isinstance(step, Comparison) and step.mean_diff > 0 and step.significant:
            rises.append(f"{low:g} → {high:g} ({units.p_value(step.p_value)})")
    part = order_part(ctx.compare(_sweep_pick(sweep, deltas[-1]), _sweep_pick(sweep, deltas[0]),
                                  metric), -1, f"δ = {deltas[-1]:g} vs {deltas[0]:g}")
    verdict = DOES_NOT_HOLD if rises and part.verdict != NOT_MEASURED else part.verdict
    detail = f"{part.detail}; significant rises: {', '.join(rises) or 'none'}; {sentence}"
    return Claim("8a", text, paper, f"{COST_RATE.short} ({COST_RATE.unit}) over δ = "
                 f"{', '.join(f'{d:g}' for d in deltas)}: {means}", verdict, detail,
                 {**part.values, "converged_delta": end})


def _sweep_collision_row(ctx: Context, sweep: dict[float, str], end: float, text: str,
                         paper: str, sentence: str) -> Claim:
    metric = "collision_rate_per_hour"
    means = {d: ctx.analysis.stat(c, metric) for d, c in sweep.items()}
    best = min((d for d in means if not math.isnan(means[d])), key=lambda d: (means[d], d))
    shown = ", ".join(f"{d:g}: {_shown(m, metric)}" for d, m in means.items())
    ours = f"{COLLISION_RATE.short} ({COLLISION_RATE.unit}) by δ: {shown}; lowest at " \
           f"δ = {best:g}"
    if best >= end:
        return Claim("8b", text, paper, ours, DOES_NOT_HOLD,
                     f"the lowest mean collision rate is at δ = {best:g}, not before δ = "
                     f"{end:g}; {sentence}", {"argmin_delta": best, "converged_delta": end})
    part = order_part(ctx.compare(_sweep_pick(sweep, best), _sweep_pick(sweep, end), metric), -1,
                      f"δ = {best:g} vs {end:g}")
    return Claim("8b", text, paper, ours, part.verdict, f"{part.detail}; {sentence}",
                 {**part.values, "argmin_delta": best, "converged_delta": end})


def claims_9(ctx: Context) -> list[Claim]:
    """Table 5: removing the filter (cautious, collision rate)."""
    metric = "collision_rate_per_hour"

    def ablation(method: str, env: str) -> Comparison | str:
        return ctx.compare(ctx.pick(method, env, filter=False), ctx.pick(method, env), metric)

    def published(method: str, env: str) -> float:
        return paper_number(ctx.paper, 5, env, "cautious", method, "collision_rate_change_pct")[0]

    rows = []
    for claim_id, method, env, text, direction in (
            ("9a", "naive", IN_DISTRIBUTION, "significantly increases collisions for naive", 1),
            ("9b", "adaptive", IN_DISTRIBUTION, "has negligible impact on adaptive", 0),
            ("9c", "fixed", IN_DISTRIBUTION, "has negligible impact on fixed", 0),
            ("9d", "adaptive", ZERO_SHOT, "increases collisions for adaptive", 1)):
        paper = published(method, env)
        rows.append(change_row(ctx.analysis, claim_id, f"{env}, cautious: removing the filter "
                               f"{text}", ablation(method, env), paper,
                               f"{units.percent(paper)} (Table 5)", direction))
    adaptive, fixed = published("adaptive", ZERO_SHOT), published("fixed", ZERO_SHOT)
    rows.append(parts_row(
        "9e", f"{ZERO_SHOT}, cautious: removing the filter increases collisions more for "
              "adaptive than for fixed", f"{units.percent(adaptive)} vs {units.percent(fixed)} (Table 5)",
        [difference_part(ablation("adaptive", ZERO_SHOT), ablation("fixed", ZERO_SHOT), 1,
                         ctx.analysis.settings)]))
    return rows


CLAIM_GROUPS = (claims_1, claims_2, claims_3, claims_4, claims_5, claims_6, claims_7, claims_8,
                claims_9)


def check_claims(analysis: Analysis, paper: pd.DataFrame | None = None, *,
                 env_in: str = IN_DISTRIBUTION, env_zero: str = ZERO_SHOT) -> list[Claim]:
    """Every claim row (module docstring), in the paper's order.

    Args:
        analysis: the analysis.
        paper: the published values (default :func:`analyze.paper.load_paper`).
        env_in, env_zero: our environment names of the in-distribution / zero-shot runs.

    Returns:
        The rows ``1a`` ... ``9e``; deterministic for given logs and settings.
    """
    ctx = Context(analysis, load_paper() if paper is None else paper, env_in, env_zero)
    return [row for group in CLAIM_GROUPS for row in group(ctx)]


# ----------------------------------------------------------------------------- layout
def tally(claims: Sequence[Claim]) -> dict[str, int]:
    """How many rows got each verdict (every verdict listed, in VERDICTS order)."""
    return {v: sum(c.verdict == v for c in claims) for v in VERDICTS}


def to_table(claims: Sequence[Claim], settings: Settings = DEFAULT_SETTINGS) -> Table:
    """The claims as a :class:`analyze.tables.Table`: one row per claim (COLUMNS, the verdict
    emphasised), the tally of the verdicts, the notes on method and the verdict rules (at the
    analysis' ``settings``)."""
    table = Table("claims", "The paper's claims against our results", list(COLUMNS[1:]),
                  corner=COLUMNS[0], align="left")
    for claim in claims:
        table.rows.append((claim.id, [Cell(claim.claim), Cell(claim.paper), Cell(claim.ours),
                                      Cell(claim.verdict, bold=True), Cell(claim.detail)]))
    counts = ", ".join(f"{verdict}: {n}" for verdict, n in tally(claims).items())
    table.notes = [f"Verdicts: {counts}.", *method_notes(settings)]
    table.definitions_title = "Verdict rules:"
    table.definitions = list(rules(settings))
    return table


def to_markdown(claims: Sequence[Claim], settings: Settings = DEFAULT_SETTINGS) -> str:
    """``claims.md``: :func:`to_table` in Markdown."""
    return tables.to_markdown(to_table(claims, settings))


def to_csv(claims: Sequence[Claim], settings: Settings = DEFAULT_SETTINGS) -> str:
    """``claims.csv``: :func:`to_table` as CSV, one row per claim with the COLUMNS."""
    return tables.to_csv(to_table(claims, settings))
