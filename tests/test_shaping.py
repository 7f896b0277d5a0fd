"""Batched policy shaping (scps.shaping): hand-computed cases, the per-state brentq reference,
the paper's properties (hypothesis), robustness, validation and determinism.

Hand-computed numbers use K = 2 or 3 actions; a 2-action state with pi-bar = (1/2, 1/2) and
normalised costs (0, d) tilts to p = (s, 1 - s) with s = 1 / (1 + exp(-d / beta)), whose KL to
pi-bar is s log(2 s) + (1 - s) log(2 (1 - s)): choosing s = 0.9 gives a closed-form budget
DELTA_09 = 0.9 log 1.8 + 0.1 log 0.2 and beta = d / log 9.

Hypothesis properties run SHAPING_EXAMPLES examples each (environment variable, default 150).
"""

from __future__ import annotations

import dataclasses
import math
import os
import warnings

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from numpy.typing import NDArray
from scipy.optimize import minimize
from shaping_reference import reference_shape

from scps import shaping
from scps.errors import FieldError
from scps.shaping import METHODS, Branch, ShapeResult, shape

FloatArray = NDArray[np.float64]

#: KL of (0.9, 0.1) to (0.5, 0.5): the budget at which the 2-action example tilts to s = 0.9.
DELTA_09 = 0.9 * math.log(1.8) + 0.1 * math.log(0.2)  # = 0.368064...


def one(probs: list[float], cost: list[float], violation: list[float] | None = None,
        **kwargs: object) -> ShapeResult:
    """Shape a single state given as lists (violation defaults to all zero)."""
    violation = [0.0] * len(probs) if violation is None else violation
    return shape(np.array(probs), cost=np.array(cost), violation=np.array(violation),
                 **kwargs)  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- hand-computed


def test_filter_renormalises_over_zero_violation_actions() -> None:
    # pi = (0.5, 0.3, 0.2), action 1 violates: pi-bar = (0.5, 0, 0.2) / 0.7 = (5/7, 0, 2/7)
    out = one([0.5, 0.3, 0.2], [0, 0, 0], [0, 1, 0], method="filter")
    np.testing.assert_allclose(out.probs, [5 / 7, 0, 2 / 7], rtol=1e-15)
    np.testing.assert_array_equal(out.filtered, out.probs)
    np.testing.assert_array_equal(out.permissible, [True, False, True])
    assert int(out.branch) == Branch.FILTERED
    assert float(out.kl) == 0.0 and math.isnan(float(out.beta))


def test_filter_keeps_minimum_violation_actions_when_none_is_permissible() -> None:
    # violations (2, 1, 1): actions 1, 2 kept; pi-bar = (0, 0.3, 0.2) / 0.5 = (0, 0.6, 0.4)
    out = one([0.5, 0.3, 0.2], [0, 0, 0], [2, 1, 1], method="filter")
    np.testing.assert_allclose(out.probs, [0, 0.6, 0.4], rtol=1e-15)
    np.testing.assert_array_equal(out.permissible, [False, True, True])


def test_filter_is_uniform_when_pi_misses_the_permissible_set() -> None:
    # Assumption 1 broken: pi = (1, 0, 0) but only actions 1, 2 are permissible -> (0, 1/2, 1/2)
    out = one([1.0, 0.0, 0.0], [0, 0, 0], [1, 0, 0], method="filter")
    np.testing.assert_array_equal(out.probs, [0, 0.5, 0.5])


def test_no_filter_keeps_every_action() -> None:
    out = one([0.5, 0.3, 0.2], [0, 0, 0], [0, 1, 0], method="filter", filter=False)
    np.testing.assert_array_equal(out.probs, [0.5, 0.3, 0.2])
    assert out.permissible.all()


def test_unsupervised_returns_the_base_and_still_filters() -> None:
    out = one([0.5, 0.3, 0.2], [1, 0, 0], [0, 1, 0], method="unsupervised")
    np.testing.assert_array_equal(out.probs, [0.5, 0.3, 0.2])
    np.testing.assert_allclose(out.filtered, [5 / 7, 0, 2 / 7], rtol=1e-15)
    assert int(out.branch) == Branch.UNSUPERVISED
    assert math.isnan(float(out.kl)) and math.isnan(float(out.beta))


def test_naive_reweights_by_normalised_cost() -> None:
    # c_hat = (1, 3) / 4; weights 0.5 / 1.25 = 2/5 and 0.5 / 1.75 = 2/7; normalised: 7/12, 5/12
    out = one([0.5, 0.5], [1, 3], method="naive")
    np.testing.assert_allclose(out.probs, [7 / 12, 5 / 12], rtol=1e-15)
    assert int(out.branch) == Branch.NAIVE
    expected_kl = 7 / 12 * math.log(7 / 6) + 5 / 12 * math.log(5 / 6)
    assert float(out.kl) == pytest.approx(expected_kl, rel=1e-14)


def test_naive_judges_uniform_cost_over_all_actions() -> None:
    # equal cost everywhere: pi-bar returned, UNIFORM_COST
    out = one([0.5, 0.3, 0.2], [2, 2, 2], [0, 0, 1], method="naive")
    assert int(out.branch) == Branch.UNIFORM_COST
    np.testing.assert_allclose(out.probs, [0.625, 0.375, 0], rtol=1e-15)
    # permissible costs equal but the impermissible one differs: reweighted (NAIVE), and since
    # both permissible actions get the same factor the result is still pi-bar
    out = one([0.5, 0.3, 0.2], [1, 1, 5], [0, 0, 1], method="naive")
    assert int(out.branch) == Branch.NAIVE
    np.testing.assert_allclose(out.probs, [0.625, 0.375, 0], rtol=1e-15)


@pytest.mark.parametrize("method", ["adaptive", "fixed", "projection"])
def test_uniform_cost_over_the_permissible_set_returns_pi_bar(method: str) -> None:
    # costs (2, 2, 7), action 2 impermissible: uniform over {0, 1}
    out = one([0.5, 0.3, 0.2], [2, 2, 7], [0, 0, 1], method=method)
    assert int(out.branch) == Branch.UNIFORM_COST
    np.testing.assert_allclose(out.probs, [0.625, 0.375, 0], rtol=1e-15)
    assert float(out.kl) == 0.0 and math.isnan(float(out.beta))


def test_costs_equal_up_to_rounding_count_as_uniform() -> None:
    out = one([0.5, 0.5], [0.1 + 0.2, 0.3], method="adaptive")
    assert int(out.branch) == Branch.UNIFORM_COST


def test_projection_renormalises_over_the_cheapest_actions() -> None:
    # pi-bar (0.2, 0.3, 0.5), costs (0, 0, 1): A_N = {0, 1}, pi_proj = (0.4, 0.6, 0), KL = log 2
    out = one([0.2, 0.3, 0.5], [0, 0, 1], method="projection")
    np.testing.assert_allclose(out.probs, [0.4, 0.6, 0], rtol=1e-15)
    assert int(out.branch) == Branch.PROJECTION
    assert float(out.kl) == pytest.approx(math.log(2), rel=1e-14)


def test_adaptive_projects_within_budget_and_solves_beyond_it() -> None:
    # same state: KL(pi_proj || pi-bar) = log 2 = 0.6931...
    within = one([0.2, 0.3, 0.5], [0, 0, 1], method="adaptive", delta=0.7)
    assert int(within.branch) == Branch.PROJECTION
    np.testing.assert_allclose(within.probs, [0.4, 0.6, 0], rtol=1e-15)
    beyond = one([0.2, 0.3, 0.5], [0, 0, 1], method="adaptive", delta=0.69)
    assert int(beyond.branch) == Branch.SOLVED
    assert float(beyond.kl) == pytest.approx(0.69, abs=1e-12)


@pytest.mark.parametrize(
    ("cost", "cost_gap"),
    [([0.0, 1.0], 1.0), ([0.0, 2.0], 1.0), ([3.0, 5.0], 0.25)],  # normalised gap (c1 - c0) / sum
)
def test_adaptive_solves_the_two_action_case_in_closed_form(cost: list[float],
                                                             cost_gap: float) -> None:
    # pi-bar = (1/2, 1/2); KL = DELTA_09 <=> s = 0.9 <=> gap / beta = log 9
    out = one([0.5, 0.5], cost, method="adaptive", delta=DELTA_09)
    assert int(out.branch) == Branch.SOLVED
    np.testing.assert_allclose(out.probs, [0.9, 0.1], atol=1e-12)
    assert float(out.beta) == pytest.approx(cost_gap / math.log(9), rel=1e-10)
    assert abs(float(out.kl) - DELTA_09) <= 1e-12


def test_fixed_tilts_with_the_given_beta() -> None:
    # c_hat = (0, 1), beta = 0.5: s = 1 / (1 + exp(-2)) = 0.8807970779778823
    out = one([0.5, 0.5], [0, 1], method="fixed", beta=0.5)
    s = 1 / (1 + math.exp(-2))
    np.testing.assert_allclose(out.probs, [s, 1 - s], rtol=1e-14)
    assert int(out.branch) == Branch.FIXED and float(out.beta) == 0.5
    assert float(out.kl) == pytest.approx(s * math.log(2 * s) + (1 - s) * math.log(2 * (1 - s)))


def test_assumption_two_broken() -> None:
    # pi-bar = (0, 1/2, 1/2), costs (0, 1, 2): A_N = {0} has no pi-bar mass
    pi, cost = [0.0, 0.5, 0.5], [0.0, 1.0, 2.0]
    projected = one(pi, cost, method="projection")  # uniform over A_N, infinite KL
    np.testing.assert_array_equal(projected.probs, [1, 0, 0])
    assert float(projected.kl) == math.inf
    # adaptive tilts over the support {1, 2}: c_hat = (1/3, 2/3), largest KL there = log 2
    limit = one(pi, cost, method="adaptive", delta=1.0)  # no beta reaches 1 > log 2
    assert int(limit.branch) == Branch.PROJECTION and math.isnan(float(limit.beta))
    np.testing.assert_array_equal(limit.probs, [0, 1, 0])
    solved = one(pi, cost, method="adaptive", delta=DELTA_09)  # gap 1/3: beta = 1 / (3 log 9)
    assert int(solved.branch) == Branch.SOLVED
    np.testing.assert_allclose(solved.probs, [0, 0.9, 0.1], atol=1e-12)
    assert float(solved.beta) == pytest.approx(1 / (3 * math.log(9)), rel=1e-10)
    fixed = one(pi, cost, method="fixed", beta=1 / 3)  # exp(-1) ratio between actions 2 and 1
    np.testing.assert_allclose(fixed.probs, [0, 1 / (1 + math.e ** -1), 1 / (1 + math.e)],
                               rtol=1e-14)


def test_single_action() -> None:
    for method in METHODS:
        out = one([1.0], [3.0], [1.0], method=method)
        np.testing.assert_array_equal(out.probs, [1.0])


# ----------------------------------------------------------------------------- reference


def random_instances(seed: int, n: int = 400, k: int = 5) -> tuple[FloatArray, ...]:
    """Random states mixing every branch and edge case (see the comments)."""
    rng = np.random.default_rng(seed)
    q = rng.normal(0.0, rng.uniform(0.1, 4.0, size=(n, 1)), size=(n, k))
    probs = np.exp(q - q.max(axis=1, keepdims=True))
    probs[rng.random((n, k)) < 0.08] = 0.0  # exact zeros
    probs[rng.random((n, k)) < 0.03] = 1e-300  # tiny probabilities
    probs[:, 0] += probs.sum(axis=1) == 0.0
    probs /= probs.sum(axis=1, keepdims=True)
    cost = rng.binomial(6, 0.3, size=(n, k)).astype(float)  # binary-ish norm counts
    kind = rng.random(n)
    cost[kind < 0.2] = rng.uniform(0.0, 10.0, size=(int((kind < 0.2).sum()), k))
    cost[(kind >= 0.2) & (kind < 0.3)] = 2.0  # uniform
    cost[(kind >= 0.3) & (kind < 0.35)] *= 1e6  # large costs
    violation = (rng.random((n, k)) < 0.12) * rng.integers(1, 3, size=(n, k)).astype(float)
    violation[rng.random(n) < 0.05] += 1.0  # nothing permissible
    missed = rng.random(n) < 0.05  # Assumption 2 broken: no mass on the cheapest actions
    cheapest = cost == cost.min(axis=1, keepdims=True)
    emptied = np.where(cheapest, 0.0, probs)
    missed &= emptied.sum(axis=1) > 0.0
    probs[missed] = emptied[missed] / emptied[missed].sum(axis=1, keepdims=True)
    return probs, cost, violation


def assert_matches_reference(out: ShapeResult, probs: FloatArray, cost: FloatArray,
                             violation: FloatArray, method: str, **kwargs: object) -> None:
    """The batched result equals the per-state reference."""
    ref = reference_shape(probs, cost, violation, method, **kwargs)  # type: ignore[arg-type]
    np.testing.assert_array_equal(out.permissible, ref.permissible)
    np.testing.assert_array_equal(out.branch, ref.branch)
    np.testing.assert_allclose(out.filtered, ref.filtered, rtol=0, atol=1e-12)
    np.testing.assert_allclose(out.probs, ref.probs, rtol=0, atol=1e-9)
    np.testing.assert_allclose(out.kl, ref.kl, rtol=0, atol=1e-9)
    np.testing.assert_allclose(out.beta, ref.beta, rtol=1e-6)


EXPECTED_BRANCHES = {
    "unsupervised": {Branch.UNSUPERVISED},
    "filter": {Branch.FILTERED},
    "naive": {Branch.UNIFORM_COST, Branch.NAIVE},
    "fixed": {Branch.UNIFORM_COST, Branch.FIXED},
    "projection": {Branch.UNIFORM_COST, Branch.PROJECTION},
    "adaptive": {Branch.UNIFORM_COST, Branch.PROJECTION, Branch.SOLVED},
}


@pytest.mark.parametrize("use_filter", [True, False])
@pytest.mark.parametrize("method", METHODS)
def test_matches_the_brentq_reference(method: str, use_filter: bool) -> None:
    probs, cost, violation = random_instances(seed=METHODS.index(method) + 10 * use_filter)
    deltas = (1e-3, 0.1, 1.0) if method == "adaptive" else (0.1,)
    betas = (1e-3, 0.1, 10.0) if method == "fixed" else (0.1,)
    seen: set[int] = set()
    for delta in deltas:
        for beta in betas:
            options = {"delta": delta, "beta": beta}
            out = shape(probs, cost=cost, violation=violation, method=method,
                        filter=use_filter, **options)
            assert_matches_reference(out, probs, cost, violation, method,
                                     use_filter=use_filter, **options)
            seen |= set(np.asarray(out.branch).tolist())
    assert seen == EXPECTED_BRANCHES[method]


def test_matches_the_reference_at_extreme_parameters() -> None:
    probs, cost, violation = random_instances(seed=99, n=200)
    for delta in (1e-6, 1e3):
        out = shape(probs, cost=cost, violation=violation, method="adaptive", delta=delta)
        assert_matches_reference(out, probs, cost, violation, "adaptive", delta=delta)
    for beta in (1e-6, 1e6):
        out = shape(probs, cost=cost, violation=violation, method="fixed", beta=beta)
        assert_matches_reference(out, probs, cost, violation, "fixed", beta=beta)


# ----------------------------------------------------------------------------- properties


@st.composite
def states(draw: st.DrawFn, min_prob: float = 0.0, max_states: int = 6, min_actions: int = 1,
           max_actions: int = 6) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(N, K) probs, cost and violation; probs may contain exact zeros unless min_prob > 0."""
    n = draw(st.integers(1, max_states))
    k = draw(st.integers(min_actions, max_actions))
    mass = st.floats(max(min_prob, 1e-6), 1.0)
    elements = mass if min_prob > 0 else st.one_of(st.just(0.0), mass)
    raw = draw(hnp.arrays(np.float64, (n, k), elements=elements))
    raw[:, 0] += raw.sum(axis=1) == 0.0
    probs = raw / raw.sum(axis=1, keepdims=True)
    cost = draw(hnp.arrays(np.float64, (n, k), elements=st.one_of(
        st.integers(0, 6).map(float), st.floats(0.0, 10.0))))
    violation = draw(hnp.arrays(np.float64, (n, k),
                                elements=st.sampled_from([0.0, 0.0, 0.0, 1.0, 2.0])))
    return probs, cost, violation


deltas = st.floats(1e-6, 1e3)
light = settings(max_examples=int(os.environ.get("SHAPING_EXAMPLES", "150")))


@light
@given(states(), deltas, st.booleans())
def test_adaptive_respects_the_budget(instance: tuple[FloatArray, ...], delta: float,
                                      use_filter: bool) -> None:
    probs, cost, violation = instance
    out = shape(probs, cost=cost, violation=violation, method="adaptive", delta=delta,
                filter=use_filter)
    kl, beta = np.asarray(out.kl), np.asarray(out.beta)
    assert (kl <= delta + 1e-9).all()
    solved = out.branch == Branch.SOLVED
    assert (np.abs(kl[solved] - delta) <= 1e-9).all()
    assert np.isfinite(beta[solved]).all() and np.isnan(beta[~solved]).all()


@light
@given(states(), st.sampled_from(METHODS), deltas, st.floats(1e-6, 1e6))
def test_outputs_are_distributions_on_the_permissible_set(
    instance: tuple[FloatArray, ...], method: str, delta: float, beta: float
) -> None:
    probs, cost, violation = instance
    out = shape(probs, cost=cost, violation=violation, method=method, delta=delta, beta=beta)
    for dist in (out.probs, out.filtered):
        assert np.isfinite(dist).all() and (dist >= 0).all()
        np.testing.assert_allclose(dist.sum(axis=1), 1.0, atol=1e-12)
    impermissible = violation > violation.min(axis=1, keepdims=True)
    np.testing.assert_array_equal(out.permissible, ~impermissible)
    assert (out.filtered[impermissible] == 0).all()
    if method != "unsupervised":
        assert (out.probs[impermissible] == 0).all()


@light
@given(states(), st.sampled_from(METHODS), st.booleans())
def test_one_state_equals_its_row(instance: tuple[FloatArray, ...], method: str,
                                  use_filter: bool) -> None:
    probs, cost, violation = instance
    batch = shape(probs, cost=cost, violation=violation, method=method, filter=use_filter)
    for i in range(len(probs)):
        single = shape(probs[i], cost=cost[i], violation=violation[i], method=method,
                       filter=use_filter)
        np.testing.assert_array_equal(single.probs, batch.probs[i])
        np.testing.assert_array_equal(single.filtered, batch.filtered[i])
        np.testing.assert_array_equal(single.permissible, batch.permissible[i])
        np.testing.assert_array_equal(single.kl, np.asarray(batch.kl)[i])
        np.testing.assert_array_equal(single.beta, np.asarray(batch.beta)[i])
        assert int(single.branch) == np.asarray(batch.branch)[i]


@light
@given(states(min_prob=1e-3))
def test_tiny_budget_gives_pi_bar_and_large_budget_the_projection(
    instance: tuple[FloatArray, ...],
) -> None:
    probs, cost, violation = instance
    tiny = 1e-10
    near = shape(probs, cost=cost, violation=violation, method="adaptive", delta=tiny)
    # Pinsker: L1 distance = 2 total variation <= sqrt(2 KL) (tight for 2 near-equal actions)
    assert (np.abs(near.probs - near.filtered).sum(axis=1) <= math.sqrt(2 * tiny) * 1.001).all()
    far = shape(probs, cost=cost, violation=violation, method="adaptive", delta=1e3)
    projection = shape(probs, cost=cost, violation=violation, method="projection")
    np.testing.assert_array_equal(far.probs, projection.probs)
    np.testing.assert_array_equal(far.branch, projection.branch)


@light
@given(states(), st.lists(deltas, min_size=2, max_size=5))
def test_expected_cost_is_non_increasing_in_the_budget(instance: tuple[FloatArray, ...],
                                                       budgets: list[float]) -> None:
    probs, cost, violation = instance
    expected = [
        (shape(probs, cost=cost, violation=violation, method="adaptive", delta=d).probs
         * cost).sum(axis=1)
        for d in sorted(budgets)
    ]
    for looser, tighter in zip(expected[1:], expected[:-1], strict=True):
        assert (looser <= tighter + 1e-9 * (1 + tighter)).all()


@light
@given(states(min_prob=1e-3, min_actions=2))
def test_kl_strictly_decreases_with_beta(instance: tuple[FloatArray, ...]) -> None:
    # Theorem 2: dKL/dbeta = -Var' / beta^3 < 0 when the cost varies over the support
    probs, cost, violation = instance
    grid = np.geomspace(0.05, 20.0, 12)
    kls = np.array([
        shape(probs, cost=cost, violation=violation, method="fixed", beta=b).kl for b in grid
    ])
    out = shape(probs, cost=cost, violation=violation, method="fixed")
    mean = (out.filtered * cost).sum(axis=1, keepdims=True)
    varies = ((out.filtered * (cost - mean) ** 2).sum(axis=1) > 1e-6) & (out.branch == Branch.FIXED)
    assert (np.diff(kls[:, varies], axis=0) < 0).all()


def min_expected_cost(filtered: FloatArray, cost: FloatArray, delta: float) -> float | None:
    """Expected cost of the best q SLSQP finds with KL(q || filtered) <= delta; (K,) inputs.

    Whether or not SLSQP reports convergence, a feasible q bounds the optimum from above, which
    is all the optimality test needs; None if SLSQP's point is not feasible.
    """
    support = filtered > 0
    p, c = filtered[support], cost[support]

    def kl(q: FloatArray) -> float:
        q = np.clip(q, 1e-300, None)
        return float(q @ np.log(q / p))

    def kl_gradient(q: FloatArray) -> FloatArray:
        return np.log(np.clip(q, 1e-300, None) / p) + 1.0

    result = minimize(
        lambda q: float(q @ c), p, jac=lambda q: c, method="SLSQP",
        bounds=[(0.0, 1.0)] * p.size,
        constraints=[
            {"type": "eq", "fun": lambda q: q.sum() - 1.0, "jac": lambda q: np.ones_like(q)},
            {"type": "ineq", "fun": lambda q: delta - kl(q), "jac": lambda q: -kl_gradient(q)},
        ],
        options={"ftol": 1e-15, "maxiter": 1000},
    )
    feasible = kl(result.x) <= delta + 1e-9 and abs(result.x.sum() - 1.0) <= 1e-9
    return float(result.x @ c) if feasible else None


@settings(max_examples=40)
@given(states(min_prob=0.02, max_states=1, min_actions=2, max_actions=4), st.floats(0.01, 1.0))
def test_no_distribution_in_the_trust_region_costs_less(instance: tuple[FloatArray, ...],
                                                        delta: float) -> None:
    probs, cost, violation = instance
    out = shape(probs[0], cost=cost[0], violation=violation[0], method="adaptive", delta=delta)
    ours = float(out.probs @ cost[0])
    if int(out.branch) != Branch.SOLVED:  # pi-bar or pi_proj: the cheapest permissible cost
        assert ours == pytest.approx(cost[0][out.permissible].min(), abs=1e-12)
        return
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # SLSQP probing the boundary
        theirs = min_expected_cost(out.filtered, cost[0], delta)
    assume(theirs is not None)
    assert theirs is not None and ours <= theirs + 1e-7


# ----------------------------------------------------------------------------- robustness


@pytest.mark.parametrize("method", METHODS)
def test_extreme_inputs_give_finite_outputs(method: str) -> None:
    probs, cost, violation = random_instances(seed=7, n=300)
    probs[::7] = [1e-300, 1e-300, 1.0 - 3e-300, 0.0, 1e-300]  # underflow-scale probabilities
    cost[::5] *= 1e5  # up to ~1e6
    cost[1::11, 0] = cost[1::11, 1] * (1 + 1e-9)  # near ties that are not ties
    for delta, beta in ((1e-6, 1e-6), (1e-6, 1e6), (1e3, 1e-6), (1e3, 1e6), (0.1, 0.1)):
        out = shape(probs, cost=cost, violation=violation, method=method, delta=delta, beta=beta)
        for dist in (out.probs, out.filtered):
            assert np.isfinite(dist).all()
            np.testing.assert_allclose(dist.sum(axis=1), 1.0, atol=1e-12)
        if method == "adaptive":
            kl = np.asarray(out.kl)
            assert (kl <= delta + 1e-9).all()
            solved = out.branch == Branch.SOLVED
            assert (np.abs(kl[solved] - delta) <= 1e-9).all()


@pytest.mark.parametrize(
    ("probs", "cost", "violation", "delta"),
    [  # found by fuzzing: cheapest actions with pi-bar mass ~1e-306, costs 1e-11 apart
        ([4.471792525880617e-52, 2.1942777036196985e-165, 3.137074705316371e-306,
          3.135098453483929e-244, 1.0],
         [1.0000000000365148, 1.0000000000182574, 1.0, 1.0000000000182574, 1.0000000000182574],
         [2.0, 0.0, 0.0, 1.0, 0.0], 1.9811016978272214e-06),
        ([1.261816216628262e-215, 5.086292019385851e-308, 1.0],
         [1.0000000002971263, 1.0000000001485632, 1.0000000002971263], [0.0, 0.0, 0.0],
         0.5697058492935935),
    ],
)
def test_near_ties_with_tiny_probabilities(probs: list[float], cost: list[float],
                                           violation: list[float], delta: float) -> None:
    out = one(probs, cost, violation, method="adaptive", delta=delta)
    assert int(out.branch) == Branch.SOLVED and abs(float(out.kl) - delta) <= 1e-9
    batch = shape(np.array([probs]), cost=np.array([cost]), violation=np.array([violation]),
                  method="adaptive", delta=delta)
    assert_matches_reference(batch, np.array([probs]), np.array([cost]), np.array([violation]),
                             "adaptive", delta=delta)


def test_blocks_do_not_change_results(monkeypatch: pytest.MonkeyPatch) -> None:
    probs, cost, violation = random_instances(seed=3, n=50)
    whole = shape(probs, cost=cost, violation=violation, method="adaptive")
    monkeypatch.setattr(shaping, "BLOCK_STATES", 7)  # 7 blocks, the last with one state
    blocked = shape(probs, cost=cost, violation=violation, method="adaptive")
    for field in dataclasses.fields(ShapeResult):
        np.testing.assert_array_equal(getattr(blocked, field.name), getattr(whole, field.name))


@pytest.mark.parametrize("threads", ["1", "2", "3"])
def test_threads_do_not_change_results(monkeypatch: pytest.MonkeyPatch, threads: str) -> None:
    probs, cost, violation = random_instances(seed=4, n=60)
    monkeypatch.setenv("SCPS_THREADS", "1")
    whole = shape(probs, cost=cost, violation=violation, method="adaptive")
    monkeypatch.setattr(shaping, "BLOCK_STATES", 8)
    monkeypatch.setenv("SCPS_THREADS", threads)
    assert shaping.shaping_threads() == int(threads)
    threaded = shape(probs, cost=cost, violation=violation, method="adaptive")
    for field in dataclasses.fields(ShapeResult):
        np.testing.assert_array_equal(getattr(threaded, field.name), getattr(whole, field.name))


@pytest.mark.parametrize("setting", ["0", "two", "-1", "1.5"])
def test_bad_thread_setting(monkeypatch: pytest.MonkeyPatch, setting: str) -> None:
    monkeypatch.setenv("SCPS_THREADS", setting)
    with pytest.raises(ValueError, match=f"SCPS_THREADS must be an integer >= 1, got '{setting}'"):
        shaping.shaping_threads()


def test_default_threads(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("SCPS_THREADS", raising=False)
    assert 1 <= shaping.shaping_threads() <= shaping.MAX_THREADS


def test_empty_batch() -> None:
    out = shape(np.empty((0, 5)), cost=np.empty((0, 5)), violation=np.empty((0, 5)),
                method="adaptive")
    assert out.probs.shape == (0, 5) and out.kl.shape == (0,) and out.branch.shape == (0,)


def test_deterministic() -> None:
    probs, cost, violation = random_instances(seed=5)
    first = shape(probs, cost=cost, violation=violation, method="adaptive")
    second = shape(probs, cost=cost, violation=violation, method="adaptive")
    for field in dataclasses.fields(ShapeResult):
        a, b = getattr(first, field.name), getattr(second, field.name)
        assert a.tobytes() == b.tobytes()


def test_result_types() -> None:
    out = one([0.5, 0.5], [0, 1], method="adaptive", delta=0.01)
    assert isinstance(float(out.kl), float) and isinstance(int(out.branch), int)
    assert Branch(int(out.branch)) is Branch.SOLVED
    assert out.probs.shape == (2,) and out.permissible.dtype == bool
    assert out.branch.dtype == np.int8
    with pytest.raises(dataclasses.FrozenInstanceError):
        out.kl = 0.0  # type: ignore[misc, assignment]
    batch = shape(np.full((3, 2), 0.5), cost=np.zeros((3, 2)), violation=np.zeros((3, 2)),
                  method="adaptive")
    assert batch.probs.flags.c_contiguous and batch.branch.dtype == np.int8


def test_input_arrays_are_not_modified() -> None:
    probs, cost, violation = random_instances(seed=11, n=30)
    copies = probs.copy(), cost.copy(), violation.copy()
    for method in METHODS:
        shape(probs, cost=cost, violation=violation, method=method)
    for array, copy in zip((probs, cost, violation), copies, strict=True):
        np.testing.assert_array_equal(array, copy)


# ----------------------------------------------------------------------------- validation


GOOD = {"probs": np.array([[0.5, 0.5]]), "cost": np.array([[0.0, 1.0]]),
        "violation": np.array([[0.0, 0.0]])}


def call(**overrides: object) -> ShapeResult:
    """shape() on GOOD with some arguments replaced."""
    arguments: dict[str, object] = {**GOOD, "method": "adaptive", **overrides}
    probs = arguments.pop("probs")
    return shape(probs, **arguments)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"cost": np.zeros((1, 3))}, r"cost shape \(1, 3\) does not match probs shape \(1, 2\)"),
        ({"violation": np.zeros(2)}, r"violation shape \(2,\) does not match"),
        ({"probs": np.full((1, 1, 2), 0.5), "cost": np.zeros((1, 1, 2)),
          "violation": np.zeros((1, 1, 2))}, "ndim=3"),
        ({"probs": np.array(0.5), "cost": np.array(0.0), "violation": np.array(0.0)}, "ndim=0"),
        ({"probs": np.empty((1, 0)), "cost": np.empty((1, 0)), "violation": np.empty((1, 0))},
         "K=0"),
        ({"probs": np.array([[1.5, -0.5]])}, "probs contains negative values"),
        ({"cost": np.array([[0.0, -1.0]])}, "cost contains negative values"),
        ({"violation": np.array([[-1.0, 0.0]])}, "violation contains negative values"),
        ({"probs": np.array([[np.nan, 1.0]])}, "probs contains NaN or inf"),
        ({"cost": np.array([[np.inf, 1.0]])}, "cost contains NaN or inf"),
        ({"violation": np.array([[0.0, np.nan]])}, "violation contains NaN or inf"),
        ({"probs": np.array([[0.5, 0.5], [0.5, 0.6]]), "cost": np.zeros((2, 2)),
          "violation": np.zeros((2, 2))}, r"probs row 1 sums to 1\.1"),
        ({"probs": np.array([0.5, 0.4]), "cost": np.zeros(2), "violation": np.zeros(2)},
         r"probs sums to 0\.9"),
        ({"probs": [["a", "b"]]}, "probs must be a numeric array"),
        ({"delta": 0.0}, "delta must be a finite number > 0"),
        ({"delta": -1.0}, "delta must be"),
        ({"delta": math.nan}, "delta must be"),
        ({"delta": math.inf}, "delta must be"),
        ({"delta": "0.1"}, "delta must be"),
        ({"beta": 0.0}, "beta must be a finite number > 0"),
        ({"beta": -2}, "beta must be"),
        ({"beta": math.inf}, "beta must be"),
        ({"beta": math.nan}, "beta must be"),
        ({"method": "bogus"}, r"^method: unknown method 'bogus'; choose one of unsupervised, filter, "
                              r"naive, adaptive, fixed, projection"),
        ({"filter": 1}, "filter must be True or False"),
        ({"filter": "yes"}, "filter must be True or False"),
    ],
)
def test_invalid_input_raises(overrides: dict[str, object], message: str) -> None:
    """One exception type, naming the bad argument."""
    with pytest.raises(FieldError, match=message) as caught:
        call(**overrides)
    assert caught.value.field == next(iter(overrides))


@pytest.mark.parametrize("threads", ["1", "4"])
def test_row_sum_error_names_the_global_row(monkeypatch: pytest.MonkeyPatch, threads: str) -> None:
    """The first bad row is named, also when later blocks (on other threads) fail too."""
    monkeypatch.setattr(shaping, "BLOCK_STATES", 2)
    monkeypatch.setenv("SCPS_THREADS", threads)
    probs = np.full((9, 2), 0.5)
    probs[3] = [0.5, 0.7]
    probs[6] = [0.1, 0.1]
    with pytest.raises(ValueError, match=r"probs row 3 sums to 1\.2"):
        shape(probs, cost=np.zeros((9, 2)), violation=np.zeros((9, 2)), method="filter")


def test_valid_inputs_within_tolerance_pass() -> None:
    call(probs=np.array([[0.5, 0.5 + 9e-7]]))  # within 1e-6
    call(delta=1, beta=np.float32(0.5), filter=np.bool_(False))
    call(probs=[[0.5, 0.5]], cost=[[0, 1]], violation=[[0, 0]])  # lists are fine
