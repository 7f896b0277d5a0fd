"""Statistics across experiments: mean, SEM, bootstrap and Poisson intervals, paired tests.

Conventions (the paper's): the experiments of a configuration are the sample; the SEM is
``std(ddof=1) / sqrt(n)``. Confidence intervals are percentile bootstrap intervals over
experiments (``scipy.stats.bootstrap``, seeded, a fixed number of resamples) and, for collision
rates, the exact (Garwood) Poisson interval of the total collision count over the total hours.
Paired comparisons (:func:`paired`): the two-sided paired t-test and the exact Wilcoxon
signed-rank test; a relative change is :func:`relative_changes` of the means (one convention at a
zero baseline: 0 from 0 to 0, ±inf from 0 to anything else) with the paired t interval of
:func:`relative_change_ci`. Undefined values (fewer than two experiments, no data, a t statistic
with zero spread) are NaN and stay NaN: an undefined t-test p-value is never turned into 0 or 1.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass

import numpy as np
import numpy.typing as npt
from scipy import stats as sps

from analyze.settings import CONFIDENCE, N_RESAMPLES, SEED
from scps.errors import FieldError


def sem(values: npt.ArrayLike, axis: int = -1) -> np.ndarray:
    """Standard error of the mean, ``std(ddof=1) / sqrt(n)``, ignoring NaN.

    Args:
        values: (..., n) samples.
        axis: the sample axis.

    Returns:
        (...) SEM; NaN where fewer than two values are finite.
    """
    x = np.asarray(values, dtype=np.float64)
    n = np.sum(np.isfinite(x), axis=axis)
    with np.errstate(invalid="ignore", divide="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        spread = np.nanstd(x, axis=axis, ddof=1)
    return np.where(n >= 2, spread / np.sqrt(np.maximum(n, 1)), np.nan)


def bootstrap_ci(values: npt.ArrayLike, *, confidence: float = CONFIDENCE,
                 n_resamples: int = N_RESAMPLES, seed: int = SEED) -> np.ndarray:
    """Percentile bootstrap confidence interval of the mean, resampling the last axis.

    Args:
        values: (n,) or (m, n) samples (m statistics at once; each row resampled with the same
            experiment indices). Rows containing NaN are bootstrapped over their finite values.
        confidence: confidence level.
        n_resamples: bootstrap resamples.
        seed: seed of the resampling generator.

    Returns:
        (2,) or (m, 2) [low, high]; NaN for rows with fewer than two finite values.
    """
    x = np.asarray(values, dtype=np.float64)
    rows = np.atleast_2d(x)
    out = np.full((rows.shape[0], 2), np.nan)
    complete = np.isfinite(rows).all(axis=1)
    if complete.any() and rows.shape[1] >= 2:
        out[complete] = _percentile_bootstrap(rows[complete], confidence, n_resamples, seed)
    for i in np.flatnonzero(~complete):
        finite = rows[i][np.isfinite(rows[i])]
        if finite.size >= 2:
            out[i] = _percentile_bootstrap(finite[None], confidence, n_resamples, seed)[0]
    return out[0] if x.ndim == 1 else out


def _percentile_bootstrap(rows: np.ndarray, confidence: float, n_resamples: int,
                          seed: int) -> np.ndarray:
    result = sps.bootstrap((rows,), np.mean, axis=-1, vectorized=True, paired=False,
                           n_resamples=n_resamples, confidence_level=confidence,
                           method="percentile", rng=np.random.default_rng(seed))
    interval = result.confidence_interval
    return np.stack([np.asarray(interval.low), np.asarray(interval.high)], axis=-1).reshape(-1, 2)


def poisson_ci(count: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Exact (Garwood) confidence interval of a Poisson mean from one observed count.

    ``low = chi2.ppf(a / 2, 2 k) / 2`` (0 for k = 0), ``high = chi2.ppf(1 - a / 2, 2 k + 2) / 2``
    with ``a = 1 - confidence``.

    Args:
        count: observed events k >= 0.
        confidence: confidence level.

    Returns:
        (low, high) bounds on the expected count.
    """
    alpha = 1.0 - confidence
    low = 0.0 if count == 0 else float(sps.chi2.ppf(alpha / 2, 2 * count)) / 2
    return low, float(sps.chi2.ppf(1 - alpha / 2, 2 * count + 2)) / 2


def poisson_rate_ci(count: int, exposure: float, confidence: float = CONFIDENCE
                    ) -> tuple[float, float]:
    """:func:`poisson_ci` of ``count`` divided by the exposure (e.g. events per hour)."""
    if not exposure > 0:
        return math.nan, math.nan
    low, high = poisson_ci(count, confidence)
    return low / exposure, high / exposure


@dataclass(frozen=True)
class Paired:
    """Paired comparison of a treatment against a baseline over the same experiments.

    Attributes:
        n: number of paired experiments.
        treatment_mean, baseline_mean: means over those experiments.
        mean_diff, sem_diff: mean and SEM of the per-experiment differences treatment - baseline.
        t_pvalue: two-sided paired t-test p-value (NaN when n < 2 or all differences are equal,
            where the t statistic is undefined).
        wilcoxon_pvalue: two-sided Wilcoxon signed-rank p-value (exact for small n; 1.0 when every
            difference is 0; NaN when n < 2).
        relative_change_pct: :func:`relative_change_pct` of the means (0 when both are 0,
            ±inf when only the baseline's is).
    """

    n: int
    treatment_mean: float
    baseline_mean: float
    mean_diff: float
    sem_diff: float
    t_pvalue: float
    wilcoxon_pvalue: float
    relative_change_pct: float

    def as_dict(self) -> dict[str, float]:
        """The fields as a plain dict."""
        return asdict(self)


def relative_changes(treatment: npt.ArrayLike, baseline: npt.ArrayLike) -> np.ndarray:
    """``100 (treatment - baseline) / baseline`` elementwise [%], the one convention of scps.

    At a zero baseline the change is 0 when the treatment is 0 too, and +inf / -inf (the sign
    of the treatment) when it is not: an increase from nothing is unbounded, and keeps its
    direction for ordering and for order statistics; NaN where either value is NaN. Printed
    as ``+∞`` (:mod:`scps.units`), written as null in JSON.

    Args:
        treatment, baseline: broadcastable arrays.

    Returns:
        The changes, shaped as the broadcast inputs.
    """
    t, b = np.asarray(treatment, dtype=np.float64), np.asarray(baseline, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = 100.0 * (t - b) / b
    return np.where((b == 0) & (t == 0), 0.0, out)


def relative_change_pct(treatment: float, baseline: float) -> float:
    """:func:`relative_changes` of two numbers."""
    return float(relative_changes(treatment, baseline))


def t_interval(values: npt.ArrayLike, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Student t confidence interval of a mean: ``mean ± t((1 + c) / 2, n - 1) x SEM``.

    Args:
        values: (n,) samples.
        confidence: confidence level.

    Returns:
        (low, high); NaN with fewer than two values or a non-finite one. With zero spread the
        interval is the mean itself.
    """
    mean, half = _t_half_width(np.asarray(values, dtype=np.float64), confidence)
    return mean - half, mean + half


def _t_half_width(x: np.ndarray, confidence: float) -> tuple[float, float]:
    """(mean, t quantile x SEM) of (n,) samples; NaN with fewer than two or a non-finite one."""
    if x.size < 2 or not np.isfinite(x).all():
        return math.nan, math.nan
    half = float(sps.t.ppf(0.5 + confidence / 2, x.size - 1) * x.std(ddof=1) / math.sqrt(x.size))
    return float(x.mean()), half


#: how a relative change's interval is built (:func:`relative_change_ci`)
DIFFERENCE_RULE, RATIO_RULE = "difference", "ratio"
RELATIVE_RULES = (DIFFERENCE_RULE, RATIO_RULE)


def relative_change_ci(treatment: npt.ArrayLike, baseline: npt.ArrayLike,
                       confidence: float = CONFIDENCE, rule: str = DIFFERENCE_RULE
                       ) -> tuple[float, float]:
    """Confidence interval of the relative change of paired samples' means [%].

    * ``difference`` (the analysis' rule): the paired t interval of the mean difference
      (:func:`t_interval` of ``treatment - baseline``) divided by the baseline's mean, the
      interval of the very test (:attr:`Paired.t_pvalue`) that decides significance: it
      excludes 0 exactly when p < 1 - confidence;
    * ``ratio``: the t interval of the per-experiment changes ``100 (t_i - b_i) / b_i``
      (undefined, NaN, when a baseline value is 0).

    For non-negative samples with a positive baseline mean the low end is clamped at -100 %:
    a rate, speed or share cannot fall by more than all of it (the t interval is symmetric and
    can reach below).

    Args:
        treatment, baseline: (n,) per-experiment values, paired.
        confidence: confidence level.
        rule: one of RELATIVE_RULES.

    Returns:
        (low, high) in percent; NaN with fewer than two pairs.

    Raises:
        ValueError: an unknown rule.
    """
    t, b = np.asarray(treatment, dtype=np.float64), np.asarray(baseline, dtype=np.float64)
    if rule == DIFFERENCE_RULE:
        mean, half = _t_half_width(t - b, confidence)
        base = float(b.mean()) if b.size else math.nan
        low, high = (float(v) for v in relative_changes(
            np.array([base + mean - half, base + mean + half]), base))
    elif rule == RATIO_RULE:
        low, high = t_interval(relative_changes(t, b), confidence)
    else:
        raise FieldError("rule", f"must be one of {', '.join(RELATIVE_RULES)}, got {rule!r}")
    if b.size and (t >= 0).all() and (b >= 0).all() and b.mean() > 0 and not math.isnan(low):
        low = max(low, -100.0)
    return low, high


def percentile_interval(samples: npt.ArrayLike, confidence: float = CONFIDENCE
                        ) -> tuple[float, float]:
    """Percentile interval of bootstrap samples (order statistics: ±inf samples are allowed).

    Returns:
        (low, high); NaN when there are no samples or one is NaN.
    """
    x = np.asarray(samples, dtype=np.float64)
    if x.size == 0 or np.isnan(x).any():
        return math.nan, math.nan
    tail = (1.0 - confidence) / 2
    low, high = np.quantile(x, [tail, 1.0 - tail], method="inverted_cdf")
    return float(low), float(high)


def change_difference(first: tuple[npt.ArrayLike, npt.ArrayLike],
                      second: tuple[npt.ArrayLike, npt.ArrayLike], *,
                      confidence: float = CONFIDENCE, n_resamples: int = N_RESAMPLES,
                      seed: int = SEED) -> tuple[float, float, float]:
    """The difference of two relative changes of means, in percentage points, with a CI.

    The CI is a percentile bootstrap: each (treatment, baseline) pair is resampled over its own
    experiments (conservative when both pairs share experiments), one generator seeded
    ``seed`` drawing the first pair's indices, then the second's.

    Args:
        first, second: (treatment, baseline) per-experiment values, each pair of equal length.
        confidence, n_resamples, seed: bootstrap settings.

    Returns:
        (estimate, low, high) in percentage points (NaN bounds when a resample is undefined).
    """
    rng = np.random.default_rng(seed)
    changes, estimates = [], []
    for t, b in (first, second):
        t, b = np.asarray(t, dtype=np.float64), np.asarray(b, dtype=np.float64)
        index = rng.integers(0, len(t), size=(n_resamples, len(t)))
        changes.append(relative_changes(t[index].mean(axis=1), b[index].mean(axis=1)))
        estimates.append(relative_change_pct(float(t.mean()), float(b.mean())))
    with np.errstate(invalid="ignore"):
        low, high = percentile_interval(changes[0] - changes[1], confidence)
    return estimates[0] - estimates[1], low, high


#: up to this many nonzero differences, the signed-rank null is enumerated exactly
EXACT_SIGNED_RANK_MAX = 14


def signed_rank_pvalue(differences: npt.ArrayLike) -> float:
    """Two-sided Wilcoxon signed-rank p-value of paired differences.

    Zero differences are dropped (``zero_method="wilcox"``), ties get average ranks. Up to
    EXACT_SIGNED_RANK_MAX nonzero differences the null distribution of the positive rank sum is
    enumerated over all sign assignments (what ``scipy.stats.wilcoxon`` computes, exactly or by
    its exhaustive permutation test with ties, at a fraction of its overhead); above that,
    ``scipy.stats.wilcoxon`` itself.

    Args:
        differences: (n,) treatment - baseline.

    Returns:
        p = min(1, 2 min(P(T <= t), P(T >= t))); 1.0 when every difference is 0.
    """
    d = np.asarray(differences, dtype=np.float64)
    d = d[d != 0]
    if d.size == 0:
        return 1.0
    if d.size > EXACT_SIGNED_RANK_MAX:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return float(sps.wilcoxon(d).pvalue)
    ranks = sps.rankdata(np.abs(d))
    observed = ranks[d > 0].sum()
    signs = (np.arange(2 ** d.size)[:, None] >> np.arange(d.size)) & 1
    null = signs @ ranks
    tolerance = 1e-9 * ranks.sum()
    low = np.mean(null <= observed + tolerance)
    high = np.mean(null >= observed - tolerance)
    return float(min(1.0, 2.0 * min(low, high)))


def _paired_block(a: np.ndarray, b: np.ndarray) -> list[Paired]:
    """Paired summaries of the columns of two complete (n, m) samples."""
    n, m = a.shape
    d = a - b
    t_p = np.full(m, np.nan)
    w_p = np.full(m, np.nan)
    if n >= 2:
        varying = np.ptp(d, axis=0) > 0
        nonzero = np.any(d != 0, axis=0)
        with warnings.catch_warnings():  # scipy warns about ties and zeros at small n
            warnings.simplefilter("ignore")
            if varying.any():
                t_p[varying] = sps.ttest_rel(a[:, varying], b[:, varying], axis=0).pvalue
            for j in np.flatnonzero(nonzero):
                w_p[j] = signed_rank_pvalue(d[:, j])
        w_p[~nonzero] = 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        mean_a, mean_b, mean_d = a.mean(axis=0), b.mean(axis=0), d.mean(axis=0)
    spread = sem(d.T)
    return [Paired(n=n, treatment_mean=float(mean_a[j]), baseline_mean=float(mean_b[j]),
                   mean_diff=float(mean_d[j]), sem_diff=float(spread[j]),
                   t_pvalue=float(t_p[j]), wilcoxon_pvalue=float(w_p[j]),
                   relative_change_pct=relative_change_pct(float(mean_a[j]), float(mean_b[j])))
            for j in range(m)]


def paired(treatment: npt.ArrayLike, baseline: npt.ArrayLike) -> Paired:
    """Compare paired samples (same experiments, same seeds).

    Args:
        treatment: (n,) per-experiment values of the treatment.
        baseline: (n,) per-experiment values of the baseline, in the same experiment order.

    Returns:
        The :class:`Paired` summary (pairs with a NaN are dropped).
    """
    a, b = np.asarray(treatment, dtype=np.float64), np.asarray(baseline, dtype=np.float64)
    keep = np.isfinite(a) & np.isfinite(b)
    return _paired_block(a[keep][:, None], b[keep][:, None])[0]


def paired_columns(treatment: npt.ArrayLike, baseline: npt.ArrayLike) -> list[Paired]:
    """:func:`paired` of every column of two (n, m) samples (vectorised where complete)."""
    a, b = np.asarray(treatment, dtype=np.float64), np.asarray(baseline, dtype=np.float64)
    complete = (np.isfinite(a) & np.isfinite(b)).all(axis=0)
    out: list[Paired | None] = [None] * a.shape[1]
    block = _paired_block(a[:, complete], b[:, complete])
    for j, result in zip(np.flatnonzero(complete), block, strict=True):
        out[j] = result
    for j in np.flatnonzero(~complete):
        out[j] = paired(a[:, j], b[:, j])
    return [r for r in out if r is not None]
