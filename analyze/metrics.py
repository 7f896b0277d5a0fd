"""Per-experiment metrics: one row per (configuration, experiment) of a steps frame.

Every metric is computed from the step rows of :mod:`analyze.load` with vectorised group sums
of per-step terms (:func:`_step_terms`); the metrics themselves, their names, units, definitions
and computations from those sums, are the registry :data:`scps.metrics.METRICS`, in column
order. The simulated time is ``hours = sum(dt_s) / 3600`` over the group's steps (exactly
``steps * dt / 3600`` for a whole-second policy period).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from analyze.load import RULE_NAMES, custom_terms_in
from record.logs.schema import BRANCH_NAMES
from scps.costs import ACTION_NAMES, NORM_NAMES
from scps.metrics import Totals, compute

GROUP: tuple[str, ...] = ("config", "experiment")
TTC_THRESHOLDS_S: tuple[float, ...] = (1.0, 2.0, 3.0)
PROJECTION, SOLVED = BRANCH_NAMES.index("PROJECTION"), BRANCH_NAMES.index("SOLVED")
#: the paper's three headline metrics
HEADLINE = ("collision_rate_per_hour", "cost_rate_per_hour", "speed_mps")


def _indicator(values: np.ndarray) -> np.ndarray:
    """1.0 where values > 0, 0.0 where not, NaN where values is NaN."""
    return np.where(np.isnan(values), np.nan, values > 0)


def _step_terms(steps: pd.DataFrame, lanes: int) -> dict[str, np.ndarray]:
    """Per-step terms whose group sums (or non-NaN means) give the metrics."""
    last = steps["is_last"].to_numpy()
    kl = steps["kl"].to_numpy(dtype=np.float64)
    branch = steps["branch"].to_numpy()
    lane = steps["lane"].to_numpy()
    ttc = steps["ttc_front"].to_numpy(dtype=np.float64)
    terms: dict[str, np.ndarray] = {
        "steps": np.ones(len(steps)),
        "seconds": steps["dt_s"].to_numpy(dtype=np.float64),
        "episodes": last.astype(np.float64),
        "collisions": (last & steps["crashed"].to_numpy()).astype(np.float64),
        "cost": steps["cost_exec"].to_numpy(dtype=np.float64),
        "speed_sum": steps["speed"].to_numpy(dtype=np.float64),
        "return_sum": steps["reward"].to_numpy(dtype=np.float64),
        "any_constraint": _indicator(steps["violation_exec"].to_numpy(dtype=np.float64)),
        "kl": np.where(np.isfinite(kl), kl, np.nan),
        "adaptive_steps": np.isin(branch, (PROJECTION, SOLVED)).astype(np.float64),
        "projection_steps": (branch == PROJECTION).astype(np.float64),
    }
    for name in (*RULE_NAMES, *custom_terms_in(steps)):
        terms[f"rule_{name}"] = _indicator(steps[f"{name}_exec"].to_numpy(dtype=np.float64))
    for k in range(lanes):
        terms[f"lane_{k}"] = (lane == k).astype(np.float64)
    for threshold in TTC_THRESHOLDS_S:
        terms[f"ttc_{threshold:g}"] = (ttc < threshold).astype(np.float64)
    for code, name in enumerate(BRANCH_NAMES):
        terms[f"branch_{name}"] = (branch == code).astype(np.float64)
    return terms


def experiment_metrics(steps: pd.DataFrame, by: Sequence[str] = GROUP) -> pd.DataFrame:
    """Every metric of the module docstring, per group of steps.

    Args:
        steps: a steps frame (:mod:`analyze.load`), possibly several configurations.
        by: grouping columns; the default gives one row per (configuration, experiment).

    Returns:
        DataFrame indexed by ``by`` (sorted), one column per metric.
    """
    if steps.empty:
        return pd.DataFrame(index=pd.MultiIndex.from_tuples([], names=list(by)))
    lanes = int(steps["lanes_count"].max())
    terms = pd.DataFrame(_step_terms(steps, lanes), index=steps.index)
    keys = [steps[name] for name in by]
    grouped = terms.groupby(keys, observed=True, sort=True)
    totals = Totals(sums=grouped.sum(min_count=1), counts=grouped.count())
    custom = custom_terms_in(steps)
    family_keys = {"rules": (*RULE_NAMES, *custom), "norms": (*NORM_NAMES, *custom),
            "lanes": tuple(str(k) for k in range(lanes)),
            "ttc": tuple(f"{threshold:g}" for threshold in TTC_THRESHOLDS_S),
            "branches": BRANCH_NAMES}
    out = pd.DataFrame(compute(totals, family_keys))
    out.index.names = list(by)
    return out


def action_rates(steps: pd.DataFrame, *, ttc_below_s: float = 3.0,
                 by: Sequence[str] = GROUP) -> pd.DataFrame:
    """How often each action was executed in steps with ``ttc_front`` below a threshold.

    Args:
        steps: a steps frame.
        ttc_below_s: condition on steps whose front TTC (current lane, current speed) is below
            this [s] (the paper's Fig. 2: 3 s).
        by: grouping columns.

    Returns:
        DataFrame indexed by ``by``: ``steps_below`` and one rate column per ACTION_NAMES
        (each row sums to 1; NaN for a group without such steps).
    """
    selected = steps[steps["ttc_front"].to_numpy() < ttc_below_s]
    action = selected["action"].to_numpy()
    onehot = pd.DataFrame({name: (action == k).astype(np.float64)
                           for k, name in enumerate(ACTION_NAMES)}, index=selected.index)
    full = pd.MultiIndex.from_frame(steps[list(by)].drop_duplicates()).sort_values()
    grouped = onehot.groupby([selected[name] for name in by], observed=True, sort=True)
    counts = grouped.sum().reindex(full)
    total = counts.sum(axis=1)
    out = counts.div(total.where(total > 0), axis=0)
    out.insert(0, "steps_below", total.fillna(0).astype(np.int64))
    out.index.names = list(by)
    return out
