"""The counterfactual summary of a replay: what would have changed, without simulating anything.

Per episode and overall:

* ``changed``: steps where the arg-max of the re-shaped distribution differs from the logged
  (executed) action. For a log recorded with ``--sample`` the executed action was a draw, so
  even an unchanged replay can differ from it.
* ``cost_logged`` / ``cost_replay``: the expected norm cost per step, the mean over steps of
  ``sum_a p(a) * cost(a)`` with p the logged final distribution (``probs_shaped``) and the
  re-shaped distribution respectively, and *both* with the replay profile's costs (recomputed
  from the scenes when the profile differs from the log's), so the two are comparable.
* ``kl_*`` / ``beta_*``: mean KL(final || filtered) and mean beta, logged and re-shaped, over the
  steps where the value is not NaN (NaN when there is none; beta is NaN except for the SOLVED and
  FIXED branches).
* ``branches``: how often each :class:`scps.shaping.Branch` produced the re-shaped distribution
  (``logged_branches``: the logged one).

Group reductions use ``np.bincount``, so a summary costs a few passes over the steps whatever
the number of episodes.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from record.logs.schema import BRANCH_NAMES
from scps.shaping import ShapeResult

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]


@dataclass(frozen=True)
class SummaryRow:
    """Counterfactual statistics of a group of steps (one episode, all steps, one budget).

    Attributes:
        label: the episode number, ``all``, or the KL budget of a sweep row.
        steps: number of steps.
        changed: steps whose re-shaped arg-max differs from the logged action.
        cost_logged: mean expected norm cost under the logged final distribution.
        cost_replay: mean expected norm cost under the re-shaped distribution.
        kl_logged: NaN-aware mean logged KL (nats).
        kl_replay: NaN-aware mean re-shaped KL (nats).
        beta_logged: NaN-aware mean logged beta.
        beta_replay: NaN-aware mean re-shaped beta.
        branches: re-shaped branch name -> step count (every Branch name).
        logged_branches: logged branch name -> step count.
    """

    label: str
    steps: int
    changed: int
    cost_logged: float
    cost_replay: float
    kl_logged: float
    kl_replay: float
    beta_logged: float
    beta_replay: float
    branches: dict[str, int]
    logged_branches: dict[str, int]

    @property
    def changed_fraction(self) -> float:
        """``changed / steps``."""
        return self.changed / self.steps if self.steps else math.nan

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of every field and ``changed_fraction`` (for JSON, see :func:`to_json`)."""
        return {"label": self.label, "steps": self.steps, "changed": self.changed,
                "changed_fraction": self.changed_fraction, "cost_logged": self.cost_logged,
                "cost_replay": self.cost_replay, "kl_logged": self.kl_logged,
                "kl_replay": self.kl_replay, "beta_logged": self.beta_logged,
                "beta_replay": self.beta_replay, "branches": dict(self.branches),
                "logged_branches": dict(self.logged_branches)}


@dataclass(frozen=True)
class Summary:
    """Per-episode rows and the overall row."""

    episodes: list[SummaryRow]
    overall: SummaryRow


@dataclass(frozen=True)
class StepOutcomes:
    """Per-step quantities that the summary aggregates (all (N,)).

    Attributes:
        changed: re-shaped arg-max differs from the logged action.
        cost_logged: sum_a probs_shaped(a) * cost(a).
        cost_replay: sum_a reshaped(a) * cost(a).
        kl_logged, kl_replay, beta_logged, beta_replay: per-step values (NaN allowed).
        branch: re-shaped branch code.
        logged_branch: logged branch code.
    """

    changed: NDArray[np.bool_]
    cost_logged: FloatArray
    cost_replay: FloatArray
    kl_logged: FloatArray
    kl_replay: FloatArray
    beta_logged: FloatArray
    beta_replay: FloatArray
    branch: IntArray
    logged_branch: IntArray


def _finite_or_none(value: Any) -> Any:
    """None for a NaN or infinite float, the value otherwise."""
    return None if isinstance(value, float) and not math.isfinite(value) else value


def expected_cost(probs: FloatArray, cost: FloatArray) -> FloatArray:
    """(N,) expected cost sum_a probs(a) * cost(a) of (N, K) distributions and costs."""
    return np.einsum("nk,nk->n", probs, cost)


def step_outcomes(columns: Mapping[str, np.ndarray], cost: FloatArray,
                  result: ShapeResult) -> StepOutcomes:
    """Per-step counterfactual quantities.

    Args:
        columns: log step columns of N steps (``action``, ``probs_shaped``, ``kl``, ``beta``,
            ``branch``).
        cost: (N, 5) norm cost under the replay profile.
        result: the re-shaped decisions of the same N steps.
    """
    probs = np.asarray(result.probs)
    return StepOutcomes(
        changed=np.argmax(probs, axis=1) != columns["action"],
        cost_logged=expected_cost(columns["probs_shaped"], cost),
        cost_replay=expected_cost(probs, cost),
        kl_logged=np.asarray(columns["kl"], dtype=np.float64),
        kl_replay=np.asarray(result.kl, dtype=np.float64),
        beta_logged=np.asarray(columns["beta"], dtype=np.float64),
        beta_replay=np.asarray(result.beta, dtype=np.float64),
        branch=np.asarray(result.branch, dtype=np.intp),
        logged_branch=np.asarray(columns["branch"], dtype=np.intp),
    )


def _group_sum(groups: IntArray, count: int, values: np.ndarray) -> FloatArray:
    """(count,) sums of (N,) values per group id in [0, count)."""
    return np.bincount(groups, weights=values, minlength=count).astype(np.float64, copy=False)


def _group_nanmean(groups: IntArray, count: int, values: FloatArray) -> FloatArray:
    """(count,) mean of the non-NaN values per group; NaN for a group without any."""
    known = ~np.isnan(values)
    total = _group_sum(groups, count, np.where(known, values, 0.0))
    seen = _group_sum(groups, count, known.astype(np.float64))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(seen > 0, total / np.maximum(seen, 1.0), np.nan)


def _group_branches(groups: IntArray, count: int, branch: IntArray) -> NDArray[np.int64]:
    """(count, len(Branch)) branch counts per group."""
    width = len(BRANCH_NAMES)
    return np.bincount(groups * width + branch, minlength=count * width).reshape(count, width)


def aggregate(outcomes: StepOutcomes, groups: IntArray, labels: Sequence[str]) -> list[SummaryRow]:
    """One row per group.

    Args:
        outcomes: per-step quantities of N steps.
        groups: (N,) group id of each step, in [0, len(labels)).
        labels: the groups' labels.
    """
    count = len(labels)
    steps = np.bincount(groups, minlength=count)
    changed = np.bincount(groups, weights=outcomes.changed, minlength=count)
    cost_logged = _group_sum(groups, count, outcomes.cost_logged) / steps
    cost_replay = _group_sum(groups, count, outcomes.cost_replay) / steps
    means = {name: _group_nanmean(groups, count, getattr(outcomes, name))
             for name in ("kl_logged", "kl_replay", "beta_logged", "beta_replay")}
    branches = _group_branches(groups, count, outcomes.branch)
    logged_branches = _group_branches(groups, count, outcomes.logged_branch)
    return [
        SummaryRow(label=label, steps=int(steps[g]), changed=int(changed[g]),
                   cost_logged=float(cost_logged[g]), cost_replay=float(cost_replay[g]),
                   **{name: float(values[g]) for name, values in means.items()},
                   branches=dict(zip(BRANCH_NAMES, branches[g].tolist(), strict=True)),
                   logged_branches=dict(zip(BRANCH_NAMES, logged_branches[g].tolist(),
                                            strict=True)))
        for g, label in enumerate(labels)
    ]


def overall_row(outcomes: StepOutcomes, label: str = "all") -> SummaryRow:
    """The row of all steps together."""
    return aggregate(outcomes, np.zeros(len(outcomes.changed), dtype=np.intp), [label])[0]


def summarize(columns: Mapping[str, np.ndarray], cost: FloatArray,
              result: ShapeResult) -> Summary:
    """Per-episode and overall counterfactual summary of a replay.

    Args:
        columns: log step columns of N steps.
        cost: (N, 5) norm cost under the replay profile.
        result: the re-shaped decisions of the same N steps.
    """
    outcomes = step_outcomes(columns, cost, result)
    episodes, groups = np.unique(columns["episode"], return_inverse=True)
    rows = aggregate(outcomes, groups.astype(np.intp), [str(e) for e in episodes.tolist()])
    return Summary(rows, overall_row(outcomes))


def sweep_rows(columns: Mapping[str, np.ndarray], cost: FloatArray,
               deltas: Sequence[float], results: Sequence[ShapeResult]) -> list[SummaryRow]:
    """The overall row of each re-shaping of a KL-budget sweep, labelled by its budget."""
    return [overall_row(step_outcomes(columns, cost, result), label=f"{delta:g}")
            for delta, result in zip(deltas, results, strict=True)]


# ----------------------------------------------------------------------------- output
_NUMBER_COLUMNS: tuple[tuple[str, str], ...] = (
    ("E[cost] log", "cost_logged"), ("E[cost] new", "cost_replay"),
    ("KL log", "kl_logged"), ("KL new", "kl_replay"),
    ("beta log", "beta_logged"), ("beta new", "beta_replay"),
)


def _number(value: float) -> str:
    """A table cell for a float: 4 significant digits, ``-`` for NaN."""
    return "-" if math.isnan(value) else f"{value:.4g}"


def format_table(rows: Sequence[SummaryRow], label_header: str = "episode") -> str:
    """The rows as an aligned text table.

    Columns: label, steps, changed decisions (count and %), expected cost logged/new, KL
    logged/new, beta logged/new, then one column per re-shaping branch that occurs in any row.
    """
    used = [name for name in BRANCH_NAMES if any(row.branches[name] for row in rows)]
    header = [label_header, "steps", "changed", "changed %",
              *(title for title, _ in _NUMBER_COLUMNS), *used]
    body = [[row.label, str(row.steps), str(row.changed), f"{100 * row.changed_fraction:.1f}",
             *(_number(getattr(row, name)) for _, name in _NUMBER_COLUMNS),
             *(str(row.branches[name]) for name in used)]
            for row in rows]
    widths = [max(len(line[i]) for line in [header, *body]) for i in range(len(header))]
    lines = ["  ".join(cell.rjust(width) for cell, width in zip(line, widths, strict=True))
             for line in [header, *body]]
    return "\n".join(lines)


def to_json(document: Mapping[str, Any]) -> str:
    """Strict JSON text (no NaN or Infinity literals: non-finite floats become null)."""
    def clean(value: Any) -> Any:
        if isinstance(value, Mapping):
            return {str(key): clean(item) for key, item in value.items()}
        if isinstance(value, list | tuple):
            return [clean(item) for item in value]
        if isinstance(value, SummaryRow):
            return clean(value.to_dict())
        if isinstance(value, np.generic):
            return clean(value.item())
        return _finite_or_none(value)

    return json.dumps(clean(document), indent=2, allow_nan=False) + "\n"
