"""Slow, plain per-state reference implementation of ``scps.shaping.shape``.

Written independently of the batched code, one state at a time with Python loops, in log space,
and with ``scipy.optimize.brentq`` on u = log(1 / beta) for the adaptive KL equation. It follows
the same documented semantics (see the ``scps.shaping`` module docstring):

* permissible = zero violation, else the minimum-violation actions (all actions without filter);
* pi-bar = pi renormalised over the permissible set, uniform there if pi gives it no mass;
* costs within 1e-12 of the state's largest permissible cost count as equal (naive: largest cost);
* Assumption 2 broken: pi_proj uniform over A_N; adaptive tilts over the support of pi-bar and
  returns the beta -> 0 limit (branch PROJECTION) when no beta reaches the budget.

Branch codes are plain integers here (0 unsupervised ... 6 naive, as in ``scps.shaping.Branch``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import brentq

COST_REL_TOL = 1e-12
UNSUPERVISED, FILTERED, UNIFORM_COST, PROJECTION, SOLVED, FIXED, NAIVE = range(7)
#: brentq bracket on u = log t: t from 1e-26 (KL ~ 0) to 1e26 (KL at its supremum).
LOG_T_RANGE = 60.0


@dataclass
class StateResult:
    """Result for one state: probs, filtered, permissible are lists of length K."""

    probs: list[float]
    filtered: list[float]
    beta: float
    kl: float
    branch: int
    permissible: list[bool]


@dataclass
class ReferenceResult:
    """Stacked results: probs, filtered, permissible (N, K); beta, kl, branch (N,)."""

    probs: NDArray[np.float64]
    filtered: NDArray[np.float64]
    beta: NDArray[np.float64]
    kl: NDArray[np.float64]
    branch: NDArray[np.int64]
    permissible: NDArray[np.bool_]


def reference_shape(
    probs: ArrayLike,
    cost: ArrayLike,
    violation: ArrayLike,
    method: str,
    delta: float = 0.1,
    beta: float = 0.1,
    use_filter: bool = True,
) -> ReferenceResult:
    """Shape every row of probs (N, K) (or a single (K,) row, returned as N = 1) one by one."""
    probs_2d = np.atleast_2d(np.asarray(probs, dtype=float))
    cost_2d = np.atleast_2d(np.asarray(cost, dtype=float))
    violation_2d = np.atleast_2d(np.asarray(violation, dtype=float))
    rows = [
        shape_state(
            list(map(float, p)), list(map(float, c)), list(map(float, v)),
            method, delta, beta, use_filter,
        )
        for p, c, v in zip(probs_2d, cost_2d, violation_2d, strict=True)
    ]
    return ReferenceResult(
        probs=np.array([r.probs for r in rows], dtype=float).reshape(probs_2d.shape),
        filtered=np.array([r.filtered for r in rows], dtype=float).reshape(probs_2d.shape),
        beta=np.array([r.beta for r in rows], dtype=float),
        kl=np.array([r.kl for r in rows], dtype=float),
        branch=np.array([r.branch for r in rows], dtype=int),
        permissible=np.array([r.permissible for r in rows], dtype=bool).reshape(probs_2d.shape),
    )


def shape_state(
    pi: list[float],
    phi: list[float],
    violation: list[float],
    method: str,
    delta: float,
    beta: float,
    use_filter: bool,
) -> StateResult:
    """Shape one state's distribution pi (length K) given its costs and violations."""
    actions = range(len(pi))
    if use_filter:
        least = min(violation)
        permissible = [violation[a] == least for a in actions]
    else:
        permissible = [True] * len(pi)
    filtered = renormalise([pi[a] if permissible[a] else 0.0 for a in actions], permissible)

    def done(final: list[float], branch: int, beta_used: float = math.nan) -> StateResult:
        divergence = kl_divergence(final, filtered)
        return StateResult(final, filtered, beta_used, divergence, branch, permissible)

    if method == "unsupervised":
        return StateResult(list(pi), filtered, math.nan, math.nan, UNSUPERVISED, permissible)
    if method == "filter":
        return done(filtered, FILTERED)
    if method == "naive":
        return naive(filtered, phi, done)

    allowed_costs = [phi[a] for a in actions if permissible[a]]
    lowest, highest = min(allowed_costs), max(allowed_costs)
    tie = COST_REL_TOL * highest
    if highest - lowest <= tie:
        return done(filtered, UNIFORM_COST)
    cheapest = [permissible[a] and phi[a] - lowest <= tie for a in actions]
    projected = renormalise([filtered[a] if cheapest[a] else 0.0 for a in actions], cheapest)
    if method == "projection":
        return done(projected, PROJECTION)

    total = sum(allowed_costs)
    # normalised cost (Algorithm 1, step 12); ties with the minimum get exactly the minimum
    normalised = [(lowest if cheapest[a] else phi[a]) / total for a in actions]
    if method == "fixed":
        return done(tilt(filtered, normalised, 1.0 / beta), FIXED, beta)
    if method != "adaptive":
        raise ValueError(f"unknown method {method!r}")

    cheapest_mass = sum(filtered[a] for a in actions if cheapest[a])
    if cheapest_mass > 0.0 and -math.log(cheapest_mass) <= delta:
        return done(projected, PROJECTION)
    supported = [a for a in actions if filtered[a] > 0.0]
    floor = min(normalised[a] for a in supported)
    floor_set = [a in supported and normalised[a] == floor for a in actions]
    floor_mass = sum(filtered[a] for a in actions if floor_set[a])
    if -math.log(floor_mass) <= delta:  # no beta reaches the budget (Assumption 2 broken)
        limit = renormalise([filtered[a] if floor_set[a] else 0.0 for a in actions], floor_set)
        return done(limit, PROJECTION)

    def excess_kl(log_t: float) -> float:
        return kl_divergence(tilt(filtered, normalised, math.exp(log_t)), filtered) - delta

    log_t = brentq(
        excess_kl, -LOG_T_RANGE, LOG_T_RANGE, xtol=1e-14, rtol=4.0 * np.finfo(float).eps,
        maxiter=500,
    )
    inv_temperature = math.exp(log_t)
    return done(tilt(filtered, normalised, inv_temperature), SOLVED, 1.0 / inv_temperature)


def naive(
    filtered: list[float], phi: list[float], done: Callable[[list[float], int], StateResult]
) -> StateResult:
    """Naive augment over all K actions: pi-bar / (1 + phi / sum(phi)), renormalised."""
    highest = max(phi)
    if highest - min(phi) <= COST_REL_TOL * highest:
        return done(filtered, UNIFORM_COST)
    total = sum(phi)
    weights = [f / (1.0 + c / total) for f, c in zip(filtered, phi, strict=True)]
    mass = sum(weights)
    return done([w / mass for w in weights], NAIVE)


def renormalise(weights: list[float], support: list[bool]) -> list[float]:
    """weights / sum(weights), or uniform over ``support`` if the weights sum to 0."""
    mass = sum(weights)
    if mass > 0.0:
        return [w / mass for w in weights]
    count = sum(support)
    return [1.0 / count if s else 0.0 for s in support]


def tilt(weights: list[float], normalised_cost: list[float], inv_temperature: float) -> list[float]:
    """weights(a) * exp(-t * cost(a)), renormalised, computed with a log-sum-exp.

    Costs are shifted by their minimum over the support of the weights first, so that t * cost
    stays exactly 0 for the cheapest supported actions however large t is.
    """
    floor = min(c for w, c in zip(weights, normalised_cost, strict=True) if w > 0.0)
    logs = [
        math.log(w) - inv_temperature * (c - floor) if w > 0.0 else -math.inf
        for w, c in zip(weights, normalised_cost, strict=True)
    ]
    top = max(logs)
    log_partition = top + math.log(sum(math.exp(x - top) for x in logs if x > -math.inf))
    return [math.exp(x - log_partition) if x > -math.inf else 0.0 for x in logs]


def kl_divergence(p: list[float], q: list[float]) -> float:
    """KL(p || q) = sum p log(p / q) over actions with p > 0 (inf if q = 0 there)."""
    total = 0.0
    for pa, qa in zip(p, q, strict=True):
        if pa > 0.0:
            total += math.inf if qa == 0.0 else pa * (math.log(pa) - math.log(qa))
    return total
