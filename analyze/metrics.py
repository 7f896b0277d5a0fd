"""Per-experiment metrics: one row per (configuration, experiment) of a steps frame.

Every metric is computed from the step rows of :mod:`analyze.load` with vectorised group sums;
the simulated time is ``hours = sum(dt_s) / 3600`` over the group's steps (exactly
``steps * dt / 3600`` for a whole-second policy period). Metric columns:

==================================  =========================================================
``steps``, ``episodes``, ``hours``  finished steps, episodes (``is_last`` steps), hours
``collisions``                      episodes ending with ``crashed``
``collision_rate_per_hour``         collisions / hours
``cost``                            sum of the executed action's weighted norm cost
``cost_rate_per_hour``              cost / hours (the paper's tables print it / 100)
``speed_mps``                       mean speed over steps [m/s]
``episode_length_steps``/``_s``     mean episode length [steps] / [s]
``success_rate``                    fraction of episodes not crashed
``return_mean``                     mean episode return
``violation_rate_<Rule>``           fraction of steps whose executed action violates the
                                    constraint or norm (NaN when it was not evaluated)
``violation_rate_any_constraint``   fraction of steps with a weighted violation > 0
``violations_per_hour_<Norm>``      norm violations of the executed action per hour
                                    (custom terms of a profile get both columns by name,
                                    NaN for runs without them)
``lane_occupancy_<k>``              fraction of steps with the ego in lane k (0 = leftmost)
``ttc_below_<x>s``                  fraction of steps with ``ttc_front`` < x s (1, 2, 3)
``branch_share_<BRANCH>``           fraction of steps in each shaping branch
``projection_share``                PROJECTION / (PROJECTION + SOLVED) steps: how often the
                                    adaptive method's KL budget covered the projection (NaN
                                    when no step reached either branch)
``kl_mean``                         mean KL(final || filtered) [nats] over finite values
==================================  =========================================================
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from analyze.load import RULE_NAMES, custom_terms_in
from record.logs.schema import BRANCH_NAMES
from scps.costs import ACTION_NAMES, NORM_NAMES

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
    sums, counts = grouped.sum(min_count=1), grouped.count()
    hours, n, episodes = sums["seconds"] / 3600.0, sums["steps"], sums["episodes"]
    out = pd.DataFrame({
        "steps": n.astype(np.int64), "episodes": episodes.astype(np.int64), "hours": hours,
        "collisions": sums["collisions"].astype(np.int64),
        "collision_rate_per_hour": sums["collisions"] / hours,
        "cost": sums["cost"], "cost_rate_per_hour": sums["cost"] / hours,
        "speed_mps": sums["speed_sum"] / n,
        "episode_length_steps": n / episodes,
        "episode_length_s": sums["seconds"] / episodes,
        "success_rate": 1.0 - sums["collisions"] / episodes,
        "return_mean": sums["return_sum"] / episodes,
    })
    custom = custom_terms_in(steps)
    for name in (*RULE_NAMES, *custom):
        out[f"violation_rate_{name}"] = sums[f"rule_{name}"] / counts[f"rule_{name}"]
    out["violation_rate_any_constraint"] = sums["any_constraint"] / counts["any_constraint"]
    for name in (*NORM_NAMES, *custom):
        out[f"violations_per_hour_{name}"] = sums[f"rule_{name}"] / hours
    for k in range(lanes):
        out[f"lane_occupancy_{k}"] = sums[f"lane_{k}"] / n
    for threshold in TTC_THRESHOLDS_S:
        out[f"ttc_below_{threshold:g}s"] = sums[f"ttc_{threshold:g}"] / n
    for name in BRANCH_NAMES:
        out[f"branch_share_{name}"] = sums[f"branch_{name}"] / n
    adaptive = sums["adaptive_steps"]
    out["projection_share"] = (sums["projection_steps"] / adaptive).where(adaptive > 0)
    out["kl_mean"] = sums["kl"] / counts["kl"]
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
