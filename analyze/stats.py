"""Statistics across experiments: mean, SEM, bootstrap and Poisson intervals, paired tests.

Conventions (the paper's): the experiments of a configuration are the sample; the SEM is
``std(ddof=1) / sqrt(n)``. Confidence intervals are percentile bootstrap intervals over
experiments (``scipy.stats.bootstrap``, seeded, a fixed number of resamples) and, for collision
rates, the exact (Garwood) Poisson interval of the total collision count over the total hours.
Undefined values (fewer than two experiments, no data) are NaN.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass

import numpy as np
import numpy.typing as npt
from scipy import stats as sps

CONFIDENCE = 0.95
N_RESAMPLES = 2000
SEED = 0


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
        relative_change_pct: 100 * (treatment_mean - baseline_mean) / baseline_mean (0 when both
            means are 0, NaN when only the baseline's is).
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


def relative_change_pct(treatment: float, baseline: float) -> float:
    """100 * (treatment - baseline) / baseline; 0 when both are 0, NaN when only baseline is."""
    if math.isnan(treatment) or math.isnan(baseline):
        return math.nan
    if baseline == 0:
        return 0.0 if treatment == 0 else math.nan
    return 100.0 * (treatment - baseline) / baseline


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
