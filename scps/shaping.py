"""Batched State-wise Constrained Policy Shaping (SCPS) of discrete action distributions.

Implements, vectorised over N states, the permissible-action filter (paper Section 4.1), the
trust-region shaping of Algorithm 1 (adaptive beta, Section 4.2), its fixed-beta variant, the
cost-optimal projection (Section 4.3) and the baselines of Section 5.3 (unsupervised, filter-only,
naive augment). The only public entry point is :func:`shape`.

Choices made where the paper leaves room (the per-state reference in
``tests/shaping_reference.py`` implements the same ones):

* Cost ties. Two permissible costs of a state count as equal when they differ by at most
  ``COST_REL_TOL`` (1e-12) times the state's largest permissible cost. This decides "cost uniform
  over the permissible set" (Algorithm 1, step 4) and the cost-optimal set A_N (Eq. 8), so costs
  that differ only by floating-point rounding (``0.1 + 0.2`` vs ``0.3``) are not shaped apart.
  The naive method judges "same cost for all K actions" with the same tolerance.
* Assumption 1 broken (the base policy gives zero mass, e.g. by underflow, to every permissible
  action): pi-bar is uniform over the permissible set.
* Assumption 2 broken (pi-bar gives zero mass to A_N): pi_proj is uniform over A_N, so its KL to
  pi-bar is infinite. Method ``projection`` returns it (with ``kl = inf``). Method ``adaptive``
  then solves the KL equation over the support of pi-bar (every distribution in the trust region
  lives there); if the budget exceeds the largest KL reachable there, no beta exists and it returns
  the beta -> 0 limit, pi-bar renormalised over its cheapest supported actions (branch PROJECTION,
  beta NaN). Method ``fixed`` tilts pi-bar over its support as usual.
* ``filter=False`` takes the permissible set as all actions, so pi-bar is pi renormalised to sum
  to exactly 1 (it differs from pi by at most the 1e-6 row-sum tolerance).

Adaptive solver: t = 1/beta solves KL(t) = delta by safeguarded Halley steps in log-odds
coordinates on a bracket kept for every state (bisection fallback); it stops at
|KL - delta| <= 1e-12 delta (+ the rounding error of KL, < 1e-11), so SOLVED states satisfy
|KL - delta| <= 1e-9 and no state exceeds the budget by more than that. The reported ``kl`` is
recomputed from the returned arrays.

Every state's result depends on that state alone: it is bit-identical whether the state is
shaped alone (1-D input), as a row of any batch, or in any block.

Performance: states are processed in blocks of ``BLOCK_STATES`` to keep temporaries near the CPU
cache; each block is fully vectorised (there is no Python loop over states). Inside a block,
arrays are action-major, shape (K, B): a reduction over actions is a sum of K contiguous rows,
several times faster than reducing the short last axis of a (B, K) array. Inputs of several
blocks are shaped on a pool of threads (numpy releases the GIL inside its loops), as many as
:func:`shaping_threads` says: the environment variable ``SCPS_THREADS``, else the usable CPUs (at
most ``MAX_THREADS``). Results are bit-identical for any number of threads.
"""

from __future__ import annotations

import enum
import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Final, TypeAlias

import numpy as np
from numpy.typing import ArrayLike, NDArray

from scps.errors import FieldError, ScpsError
from scps.pools import thread_pool
from scps.settings import METHODS as _METHODS
from scps.settings import ShapingSettings

FloatArray: TypeAlias = NDArray[np.float64]
BoolArray: TypeAlias = NDArray[np.bool_]
BranchArray: TypeAlias = NDArray[np.int8]
IndexArray: TypeAlias = NDArray[np.intp]

#: Valid values of ``shape(..., method=...)``.
#: every shaping method (defined with the settings, :data:`scps.settings.METHODS`)
METHODS: Final = _METHODS
#: A row of ``probs`` must sum to 1 within this absolute tolerance.
ROW_SUM_TOL: Final = 1e-6
#: Costs within this fraction of the state's largest permissible cost count as equal.
COST_REL_TOL: Final = 1e-12
#: The solver stops when |KL - delta| <= KL_REL_TOL * delta + KL_ABS_TOL (nats) plus the
#: rounding error of the computed KL (KL_ROUNDING_ULPS ulps of its two cancelling terms, at most
#: ~1500 nats together: so always below 1e-11).
KL_REL_TOL: Final = 1e-12
KL_ABS_TOL: Final = 1e-16
KL_ROUNDING_ULPS: Final = 16.0
#: Solver iterations: Halley converges in 2-4; after HALLEY_ITERATIONS it switches to pure
#: geometric bisection, and from COLLAPSE_CHECK_ITERATION on it also stops states whose bracket
#: has shrunk to rounding level. MAX_SOLVER_ITERATIONS bounds the loop (bisection of the widest
#: initial bracket needs ~70 steps).
HALLEY_ITERATIONS: Final = 20
COLLAPSE_CHECK_ITERATION: Final = 8
MAX_SOLVER_ITERATIONS: Final = 200
#: The solver drops its finished states from the arrays it iterates on once fewer than this
#: fraction of them is left (before that, finished states are iterated on but not stored again).
COMPRESS_FRACTION: Final = 0.75
#: Halley's correction is used only when the log-odds residual is at most this.
HALLEY_RANGE: Final = 1.0
#: Floor of the saturation factor 1 - delta / sup KL in the solver's first guess.
GUESS_SATURATION_FLOOR: Final = 0.25
#: exp(-EXP_UNDERFLOW_ARG) is exactly 0.0 in float64.
EXP_UNDERFLOW_ARG: Final = 760.0
#: The solver's per-state weight scale is at least exp(-LOG_SCALE_LIMIT) (no overflow).
LOG_SCALE_LIMIT: Final = 700.0
#: At most this many threads shape the blocks of one call (see :func:`shaping_threads`).
MAX_THREADS: Final = 8
#: States per cache-sized block (2^14 states x 5 actions x 8 bytes = 640 KiB per array).
BLOCK_STATES: Final = 16384


class Branch(enum.IntEnum):
    """Which step of the shaping produced a state's final distribution (``ShapeResult.branch``)."""

    UNSUPERVISED = 0
    """Method ``unsupervised``: the base distribution pi is returned unchanged."""
    FILTERED = 1
    """Method ``filter``: the filtered distribution pi-bar is returned."""
    UNIFORM_COST = 2
    """Cost uniform over the permissible set (adaptive, fixed, projection) or over all K actions
    (naive): pi-bar is returned (Algorithm 1, steps 4-5)."""
    PROJECTION = 3
    """Cost-optimal projection pi_proj returned: by adaptive when its KL is within the budget
    (steps 9-10), and always by method ``projection``."""
    SOLVED = 4
    """Adaptive: beta solved so that KL(pi' || pi-bar) = delta (steps 12-15)."""
    FIXED = 5
    """Method ``fixed``: pi-bar tilted with the given beta (Eq. 7, no KL check)."""
    NAIVE = 6
    """Method ``naive``: pi-bar reweighted by 1 / (1 + normalised cost) and renormalised."""


@dataclass(frozen=True)
class ShapeResult:
    """Output of :func:`shape`; per-state fields are numpy scalars for 1-D input.

    Attributes:
        probs: (N, K) or (K,) final action distribution.
        filtered: (N, K) or (K,) filtered distribution pi-bar.
        beta: (N,) or scalar temperature used; NaN unless the branch is SOLVED or FIXED.
        kl: (N,) or scalar KL(probs || filtered) in nats, computed from the returned arrays;
            NaN for method ``unsupervised``; inf where probs has mass where filtered has none.
        branch: (N,) or scalar int8 :class:`Branch` code.
        permissible: (N, K) or (K,) bool permissible action set.
    """

    probs: FloatArray
    filtered: FloatArray
    beta: FloatArray | np.float64
    kl: FloatArray | np.float64
    branch: BranchArray | np.int8
    permissible: BoolArray


@dataclass(frozen=True)
class _Problem:
    """One block of validated inputs, action-major: arrays are (K, B)."""

    base: FloatArray
    cost: FloatArray
    permissible: BoolArray
    filtered: FloatArray
    delta: float
    beta: float


@dataclass(frozen=True)
class _Shaped:
    """Output of one method on a block: probs (K, B); beta (B,); branch (B,)."""

    probs: FloatArray
    beta: FloatArray
    branch: BranchArray


@dataclass(frozen=True)
class _CostGeometry:
    """Cost structure over the permissible set of a block.

    Attributes:
        uniform: (B,) cost uniform over the permissible set (within COST_REL_TOL).
        cheapest: (K, B) the cost-optimal permissible set A_N (Eq. 8).
        excess: (K, B) normalised cost (step 12) minus its permissible minimum: >= 0, exactly 0
            on A_N and on impermissible actions. Tilting by it equals tilting by the normalised
            cost (the shift cancels in the renormalisation).
    """

    uniform: BoolArray
    cheapest: BoolArray
    excess: FloatArray


@dataclass(frozen=True)
class _Level:
    """The tilted family at t, as far as the stopping test needs it; (K, M) and (M,) arrays.

    Attributes:
        tilted: (pi-bar / scale) * exp(-t c), not normalised.
        power: tilted * c (the first power sum's terms, reused by :func:`_slopes`).
        partition: column sums of ``tilted``: the scaled Z(t).
        mean: E_t[c].
        kl: KL(pi'_t || pi-bar) = -t E_t[c] - log Z(t).
        rounding: bound on the rounding error of ``kl``, computed as the difference of terms
            of total size S = t E_t[c] + |log Z'(t)| + |log scale| (Z' the scaled partition
            function): KL_ROUNDING_ULPS * eps * S.
        gap: sup_t KL - KL(t) = log(Z(t) / Z(inf)) + t E_t[c], computed without cancellation.
    """

    tilted: FloatArray
    power: FloatArray
    partition: FloatArray
    mean: FloatArray
    kl: FloatArray
    rounding: FloatArray
    gap: FloatArray

    def take(self, states: IndexArray) -> _Level:
        """The level of the given states only (C-contiguous copies)."""
        return _Level(*_compress(states, self.tilted, self.power, self.partition, self.mean,
                                 self.kl, self.rounding, self.gap))


@dataclass(frozen=True)
class _Statistics:
    """What a solver step needs at t, each (M,): the level's ``kl`` and ``gap``, and

    Attributes:
        variance: Var_t[c]; dKL/dt = t Var_t[c].
        skewness: third central moment E_t[(c - E_t c)^3]; dVar_t/dt = -skewness.
    """

    kl: FloatArray
    gap: FloatArray
    variance: FloatArray
    skewness: FloatArray


@dataclass(frozen=True)
class _Solution:
    """Adaptive solve of M states: probs (K, M); inv_temperature (M,), NaN where unsolved;
    solved (M,), False where no beta reaches the budget (Assumption 2 broken)."""

    probs: FloatArray
    inv_temperature: FloatArray
    solved: BoolArray


@dataclass(frozen=True)
class _Outputs:
    """Preallocated (N, K) and (N,) result arrays, filled block by block."""

    probs: FloatArray
    filtered: FloatArray
    beta: FloatArray
    kl: FloatArray
    branch: BranchArray
    permissible: BoolArray

    @classmethod
    def empty(cls, n_states: int, n_actions: int) -> _Outputs:
        """Allocate outputs for ``n_states`` states of ``n_actions`` actions."""
        return cls(
            probs=np.empty((n_states, n_actions)),
            filtered=np.empty((n_states, n_actions)),
            beta=np.empty(n_states),
            kl=np.empty(n_states),
            branch=np.empty(n_states, dtype=np.int8),
            permissible=np.empty((n_states, n_actions), dtype=bool),
        )

    def store(self, rows: slice, problem: _Problem, shaped: _Shaped, kl: FloatArray) -> None:
        """Write a block's (K, B') internals (B' >= B columns) into the (N, K) rows ``rows``."""
        count = rows.stop - rows.start
        self.probs[rows] = shaped.probs[:, :count].T
        self.filtered[rows] = problem.filtered[:, :count].T
        self.permissible[rows] = problem.permissible[:, :count].T
        self.beta[rows] = shaped.beta[:count]
        self.kl[rows] = kl[:count]
        self.branch[rows] = shaped.branch[:count]

    def result(self, one_state: bool) -> ShapeResult:
        """Package as a :class:`ShapeResult`, squeezed to one state if the input was 1-D."""
        if one_state:
            return ShapeResult(
                self.probs[0], self.filtered[0], self.beta[0], self.kl[0], self.branch[0],
                self.permissible[0],
            )
        return ShapeResult(
            self.probs, self.filtered, self.beta, self.kl, self.branch, self.permissible
        )


# ----------------------------------------------------------------------------- public API


def shape(
    probs: ArrayLike,
    *,
    cost: ArrayLike,
    violation: ArrayLike,
    method: str,
    delta: float = 0.1,
    beta: float = 0.1,
    filter: bool = True,
) -> ShapeResult:
    """Filter and shape base action distributions (SCPS and its baselines).

    Args:
        probs: (N, K) or (K,) base distributions pi; rows sum to 1 within 1e-6.
        cost: same shape, weighted norm-violation cost phi >= 0.
        violation: same shape, total hard-constraint violation >= 0; 0 means permissible.
        method: one of :data:`METHODS`.
        delta: KL budget in nats (> 0), used by ``adaptive``.
        beta: temperature (> 0) applied to the normalised cost, used by ``fixed``.
        filter: if False, every action is permissible (the paper's no-filter ablation).

    Returns:
        A :class:`ShapeResult`; see its attributes for shapes.

    Raises:
        FieldError: (a ``ValueError``) naming the invalid argument and the problem
            (:meth:`scps.settings.ShapingSettings.validate` for the settings).
    """
    checked = ShapingSettings(method=method, delta=delta, beta=beta, filter=filter).validate()
    shaper = _SHAPERS[checked.method]
    kl_budget, temperature, use_filter = checked.delta, checked.beta, checked.filter
    probs_2d, cost_2d, violation_2d, one_state = _validated_arrays(probs, cost, violation)
    n_states = probs_2d.shape[0]
    outputs = _Outputs.empty(*probs_2d.shape)

    def shape_block(start: int) -> None:
        rows = slice(start, min(start + BLOCK_STATES, n_states))
        base = _action_major(probs_2d[rows])
        _check_row_sums(base, start, one_state)
        permissible = _permissible_actions(_action_major(violation_2d[rows]), use_filter)
        problem = _Problem(
            base=base,
            cost=_action_major(cost_2d[rows]),
            permissible=permissible,
            filtered=_filter_policy(base, permissible),
            delta=kl_budget,
            beta=temperature,
        )
        shaped = shaper(problem)
        outputs.store(rows, problem, shaped, _reported_kl(method, shaped, problem))

    _for_each_block(shape_block, range(0, n_states, BLOCK_STATES))
    return outputs.result(one_state)


def _for_each_block(work: Callable[[int], None], starts: range) -> None:
    """Run ``work`` on every block start, on up to :func:`shaping_threads` threads.

    Blocks write disjoint rows and each state's result depends on that state alone, so the
    results are identical for any number of threads; numpy releases the GIL inside its loops.
    An error is raised for the first failing block in order (e.g. the first bad row).
    """
    threads = min(shaping_threads(), len(starts))
    if threads <= 1:
        for start in starts:
            work(start)
        return
    for _ in thread_pool("scps-shape", threads).map(work, starts):
        pass


def shaping_threads() -> int:
    """Threads :func:`shape` uses for inputs of several blocks: ``SCPS_THREADS`` if set (an
    integer >= 1), else the CPUs this process may run on, at most MAX_THREADS."""
    setting = os.environ.get("SCPS_THREADS", "").strip()
    if setting:
        if not setting.isdigit() or int(setting) < 1:
            raise ScpsError(f"SCPS_THREADS must be an integer >= 1, got {setting!r}")
        return int(setting)
    return max(1, min(MAX_THREADS, len(os.sched_getaffinity(0))))


def _reported_kl(method: str, shaped: _Shaped, problem: _Problem) -> FloatArray:
    """(B,) KL(final || pi-bar) from the returned arrays; NaN for ``unsupervised``."""
    if method == "unsupervised":
        return np.full(problem.base.shape[1], np.nan)
    return _kl_divergence(shaped.probs, problem.filtered)


# ----------------------------------------------------------------------------- validation


def _as_float_array(name: str, values: ArrayLike) -> FloatArray:
    """Convert one input to a float64 array, naming it on failure."""
    try:
        return np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise FieldError(name, f"must be a numeric array: {error}") from error


def _check_values(name: str, array: FloatArray) -> None:
    """Raise unless every entry of ``array`` is finite and >= 0 (NaN propagates through min)."""
    if not array.size:
        return
    lowest, highest = array.min(), array.max()
    if not (np.isfinite(lowest) and np.isfinite(highest)):
        raise FieldError(name, "contains NaN or inf values")
    if lowest < 0.0:
        raise FieldError(name, f"contains negative values (min {lowest:.6g})")


def _validated_arrays(
    probs: ArrayLike, cost: ArrayLike, violation: ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray, bool]:
    """Validate shapes and values (row sums are checked per block) of the three arrays.

    Args:
        probs: (N, K) or (K,).
        cost: same shape as probs.
        violation: same shape as probs.

    Returns:
        probs, cost, violation as (N, K) float64 arrays (views where possible), and whether the
        input was 1-D.
    """
    arrays = {
        "probs": _as_float_array("probs", probs),
        "cost": _as_float_array("cost", cost),
        "violation": _as_float_array("violation", violation),
    }
    reference = arrays["probs"]
    if reference.ndim not in (1, 2):
        raise FieldError("probs", f"must be 1-D (K,) or 2-D (N, K), got ndim={reference.ndim}")
    for name, array in arrays.items():
        if array.shape != reference.shape:
            raise FieldError(name, f"shape {array.shape} does not match {{probs}} shape "
                             f"{reference.shape}", refs=("probs",))
    if reference.shape[-1] == 0:
        raise FieldError("probs", "has K=0 actions; need at least one action")
    for name, array in arrays.items():
        _check_values(name, array)
    probs_2d, cost_2d, violation_2d = (np.atleast_2d(a) for a in arrays.values())
    return probs_2d, cost_2d, violation_2d, reference.ndim == 1


def _check_row_sums(probs: FloatArray, first_row: int, one_state: bool) -> None:
    """Raise unless every state of the block probs (K, B) sums to 1 within ROW_SUM_TOL."""
    sums = probs.sum(axis=0)
    bad = _true_indices(np.abs(sums - 1.0) > ROW_SUM_TOL)
    if bad.size:
        row = "" if one_state else f"row {first_row + int(bad[0])} "
        raise FieldError("probs", f"{row}sums to {float(sums[bad[0]])!r}, not 1 within "
                         f"{ROW_SUM_TOL:g}")


def _action_major(block: FloatArray) -> FloatArray:
    """C-contiguous (K, B) copy of a (B, K) block; a lone state becomes two identical columns.

    (See :func:`_at_least_two`; :meth:`_Outputs.store` keeps only the first B columns.)
    """
    if block.shape[0] == 1:
        block = np.repeat(block, 2, axis=0)
    return np.ascontiguousarray(block.T)


# ----------------------------------------------------------------------------- filtering


def _permissible_actions(violation: FloatArray, use_filter: bool) -> BoolArray:
    """Permissible set (Eq. 5): zero violation, else the minimum-violation actions.

    Args:
        violation: (K, B) total violation >= 0.
        use_filter: False gives every action.

    Returns:
        (K, B) bool mask with at least one True per state.
    """
    if not use_filter:
        return np.ones(violation.shape, dtype=bool)
    return violation == violation.min(axis=0)


def _filter_policy(base: FloatArray, permissible: BoolArray) -> FloatArray:
    """pi-bar: pi renormalised over the permissible set (Algorithm 1, step 2).

    Args:
        base: (K, B) base distributions.
        permissible: (K, B) permissible mask.

    Returns:
        (K, B) pi-bar; uniform over the permissible set where pi gives it no mass.
    """
    return _renormalise(base * permissible, permissible)


def _renormalise(weights: FloatArray, support: BoolArray) -> FloatArray:
    """Normalise the columns of ``weights`` (K, M) >= 0 in place to sum to 1.

    Columns without mass become uniform over ``support`` (K, M), non-empty there.
    """
    mass = weights.sum(axis=0)
    empty = mass <= 0.0
    if empty.any():
        weights[:, empty] = support[:, empty]
        mass[empty] = support[:, empty].sum(axis=0)
    weights /= mass
    return weights


def _true_indices(mask: BoolArray) -> IndexArray:
    """Indices of the True entries of the 1-D ``mask`` (``np.flatnonzero`` without its ravel)."""
    return mask.nonzero()[0]


def _at_least_two(states: IndexArray) -> IndexArray:
    """``states`` (M,), with a lone state repeated once.

    A reduction over the actions of a single-column (K, 1) array may add in a different order
    than the same column inside a wider array (numpy sums a contiguous run of >= 8 pairwise), so
    a lone state is processed as two identical columns. This keeps every state's result
    bit-identical whatever else is in its batch (e.g. 1-D input vs. a row of 2-D input).
    """
    return np.repeat(states, 2) if states.size == 1 else states


def _columns(array: FloatArray, states: IndexArray) -> FloatArray:
    """C-contiguous (K, len(states)) copy of the given state columns of ``array`` (K, M).

    (``array[:, states]`` returns a Fortran-ordered copy, slow to reduce over actions.)
    """
    return array.take(states, axis=1)


# ----------------------------------------------------------------------------- cost structure


def _cost_geometry(cost: FloatArray, permissible: BoolArray) -> _CostGeometry:
    """Uniformity, cost-optimal set and normalised excess cost over the permissible set.

    Args:
        cost: (K, B) cost phi >= 0.
        permissible: (K, B) permissible mask.
    """
    kept = cost * permissible
    highest = kept.max(axis=0)
    lowest = np.where(permissible, cost, np.inf).min(axis=0)
    tie_tolerance = COST_REL_TOL * highest
    uniform = highest - lowest <= tie_tolerance
    excess = cost - lowest
    cheapest = excess <= tie_tolerance
    cheapest &= permissible
    excess *= permissible & ~cheapest  # before dividing: an impermissible cost could overflow
    total = kept.sum(axis=0)
    total += uniform  # uniform states (total may be 0) never use the excess
    excess /= total  # permissible excess <= cost <= total, so the result lies in [0, 1]
    return _CostGeometry(uniform, cheapest, excess)


def _project(filtered: FloatArray, cheapest: BoolArray) -> tuple[FloatArray, FloatArray]:
    """Cost-optimal projection (Algorithm 1, steps 7-8).

    Args:
        filtered: (K, B) pi-bar.
        cheapest: (K, B) cost-optimal set A_N.

    Returns:
        pi_proj (K, B), uniform over A_N where pi-bar gives it no mass; and the pi-bar mass on
        A_N (B,), whose negative log is KL(pi_proj || pi-bar).
    """
    kept = filtered * cheapest
    mass = kept.sum(axis=0)
    return _renormalise(kept, cheapest), mass


def _shift_to_support(weights: FloatArray, excess: FloatArray, missed: BoolArray) -> FloatArray:
    """Shift ``excess`` (K, M) so that its minimum over the support of ``weights`` is 0.

    The shift cancels in the tilt's renormalisation; it keeps exp(-t * excess) <= 1 with
    equality on some supported action, so the partition function never underflows. Only states
    where pi-bar misses A_N (``missed`` (M,), Assumption 2 broken) need it; they also get 0 on
    unsupported actions. Other states are left untouched, so each state's result depends on
    that state alone.
    """
    states = _true_indices(missed)
    if not states.size:
        return excess
    supported = weights.take(states, axis=1) > 0.0
    chosen = excess.take(states, axis=1)
    floor = np.where(supported, chosen, np.inf).min(axis=0)
    shifted = excess.copy()
    shifted[:, states] = np.where(supported, chosen - floor, 0.0)
    return shifted


def _tilt(weights: FloatArray, excess: FloatArray, inv_temperature: float) -> FloatArray:
    """pi'(a) proportional to weights(a) * exp(-inv_temperature * excess(a)) (Eq. 7).

    Args:
        weights: (K, M) pi-bar.
        excess: (K, M) normalised excess cost, 0 on some supported action of each state.
        inv_temperature: t = 1 / beta.

    Returns:
        (K, M) tilted distribution.
    """
    tilted = np.exp(excess * -inv_temperature)
    tilted *= weights
    tilted /= tilted.sum(axis=0)
    return tilted


# ----------------------------------------------------------------------------- adaptive solver


def _level(
    weights: FloatArray,
    excess: FloatArray,
    log_scale: FloatArray,
    floor_scaled: FloatArray,
    inv_temperature: FloatArray,
) -> _Level:
    """Evaluate the tilted family at t = ``inv_temperature`` (M,) up to its KL.

    Works with pi-bar divided by a per-state scale (see :func:`_scaled_weights`) so that the
    largest cheapest-action weight is 1: partition and power sums then stay far from the
    subnormal range even when pi-bar has entries near 1e-300 and costs differ by 1e-12.

    Args:
        weights: (K, M) pi-bar / scale.
        excess: (K, M) excess cost c >= 0, 0 on some supported action of each state.
        log_scale: (M,) log of the scale (<= 0).
        floor_scaled: (M,) pi-bar mass where c == 0, i.e. Z(inf), divided by the scale.
        inv_temperature: (M,) t > 0.
    """
    tilted = np.multiply(excess, -inv_temperature)
    np.exp(tilted, out=tilted)
    tilted *= weights
    partition = tilted.sum(axis=0)  # scaled Z(t): Z(t) = partition * exp(log_scale)
    power = tilted * excess
    mean = power.sum(axis=0)
    mean /= partition
    mean_term = inv_temperature * mean
    log_partition = np.log(partition)
    kl = log_partition + log_scale
    kl += mean_term
    np.negative(kl, out=kl)
    rounding = np.abs(log_partition)
    rounding += mean_term
    rounding -= log_scale
    rounding *= KL_ROUNDING_ULPS * np.finfo(np.float64).eps
    with np.errstate(over="ignore"):  # only when the scale was clamped
        excess_ratio = (partition - floor_scaled) / floor_scaled
    gap = np.log1p(excess_ratio)
    gap += mean_term
    overflowed = _true_indices(np.isinf(excess_ratio))
    if overflowed.size:
        gap[overflowed] = log_partition[overflowed] - np.log(floor_scaled[overflowed])
        gap[overflowed] += mean_term[overflowed]
    return _Level(tilted, power, partition, mean, kl, rounding, gap)


def _slopes(level: _Level, excess: FloatArray) -> _Statistics:
    """Add Var_t[c] and the third central moment to a level (same M states, excess (K, M))."""
    power = level.power * excess
    raw2 = power.sum(axis=0)
    raw2 /= level.partition
    power *= excess
    raw3 = power.sum(axis=0)
    raw3 /= level.partition
    return _Statistics(level.kl, level.gap, *_central_moments(level.mean, raw2, raw3))


def _central_moments(raw1: FloatArray, raw2: FloatArray, raw3: FloatArray
                     ) -> tuple[FloatArray, FloatArray]:
    """Variance and third central moment (M,) from the raw moments E[c], E[c^2], E[c^3]."""
    variance = raw2 - raw1 * raw1
    skewness = raw3 - raw1 * (3.0 * raw2 - 2.0 * raw1 * raw1)
    return variance, skewness


def _scaled_weights(
    weights: FloatArray, floor_weights: FloatArray, floor_mass: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Per-state scale for :func:`_level`: the largest weight among zero-excess actions.

    Its log is clamped at -LOG_SCALE_LIMIT so that no scaled weight exceeds exp(700).

    Args:
        weights: (K, M) pi-bar.
        floor_weights: (K, M) pi-bar on zero-excess actions, 0 elsewhere.
        floor_mass: (M,) their sum (> 0).

    Returns:
        weights / scale (K, M), log(scale) (M,), floor_mass / scale (M,).
    """
    log_scale = np.maximum(np.log(floor_weights.max(axis=0)), -LOG_SCALE_LIMIT)
    inverse_scale = np.exp(-log_scale)
    return weights * inverse_scale, log_scale, floor_mass * inverse_scale


def _initial_bracket(
    weights: FloatArray, excess: FloatArray, floor: BoolArray, sup_kl: FloatArray, delta: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Bracket [lo, hi] with KL(lo) < delta < KL(hi) and a first guess for t, each (M,).

    KL(t) <= t^2 R^2 / 8 for a cost range R (Popoviciu: Var <= R^2 / 4), so lo = sqrt(8 delta)/R.
    At hi = 760 / (smallest positive excess) every positive-excess weight is exactly 0.0, so
    KL(hi) is the supremum, which exceeds delta for the states solved here. The guess solves
    KL / (sup KL - KL) = (t^2 Var_0 / 2) / sup KL (exact for small t; the factor 1 - delta /
    sup KL is floored at GUESS_SATURATION_FLOOR, as the model overshoots when delta nears the
    supremum), then takes half the first-order correction of the cubic term
    KL ~ Var_0 t^2/2 - mu3_0 t^3/3 in log t (damped: the series is poor at larger t). Both
    refinements were tuned on random softmax states; they only save iterations.

    Args:
        weights: (K, M) pi-bar.
        excess: (K, M) excess cost c in [0, 1].
        floor: (K, M) c == 0.
        sup_kl: (M,) KL(inf) > delta.
        delta: KL budget.
    """
    cost_range = excess.max(axis=0)
    # zeros lifted to 1 >= every excess, so the minimum is over the positive entries
    smallest_gap = (excess + floor).min(axis=0)
    lo = np.sqrt(8.0 * delta) / cost_range
    hi = EXP_UNDERFLOW_ARG / smallest_gap
    power = weights * excess
    raw1 = power.sum(axis=0)
    power *= excess
    raw2 = power.sum(axis=0)
    power *= excess
    raw3 = power.sum(axis=0)
    variance, skewness = _central_moments(raw1, raw2, raw3)
    saturation = np.maximum(1.0 - delta / sup_kl, GUESS_SATURATION_FLOOR)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        guess = np.sqrt((2.0 * delta) / (variance * saturation))
        guess *= np.exp(np.minimum(np.maximum(guess * skewness / (6.0 * variance), -1.0), 1.0))
    return lo, hi, np.fmin(np.fmax(guess, lo), hi)  # NaN (rounding) -> lo


def _log_odds_step(
    inv_temperature: FloatArray,
    stats: _Statistics,
    log_odds_target: FloatArray,
    bracket: tuple[FloatArray, FloatArray],
) -> FloatArray:
    """Safeguarded Halley (or Newton) step for KL(t) = delta in log-odds coordinates.

    Solves F = log(KL / gap) = log(delta / (sup KL - delta)), gap = sup KL - KL. F is close to
    linear in x = log t for small t (F ~ 2x, as KL ~ t^2 Var / 2) and close to linear in t
    itself near saturation (gap ~ exp(-t c_min)), so the step is taken in x while KL < gap and
    in t otherwise. With D = dKL/dx = t^2 Var and D' = 2 D - t^3 skew, the x-derivatives are
    F' = D (1/KL + 1/gap) and F'' = D' (1/KL + 1/gap) + D^2 (1/gap^2 - 1/KL^2); in t the second
    derivative becomes (F'' - F') / t^2. Halley's correction is applied when the residual is at
    most HALLEY_RANGE and the correction is positive; a step that is not finite or leaves the
    open bracket is replaced by the geometric midpoint sqrt(lo * hi).

    Args:
        inv_temperature: (M,) current t.
        stats: statistics at t.
        log_odds_target: (M,) log(delta / (sup KL - delta)).
        bracket: (lo, hi), each (M,), with KL(lo) < delta < KL(hi).

    Returns:
        (M,) next t.
    """
    t, m = inv_temperature, stats
    lo, hi = bracket
    saturated = m.gap < m.kl
    with np.errstate(all="ignore"):
        inv_kl, inv_gap = 1.0 / m.kl, 1.0 / m.gap
        residual = np.log(m.kl * inv_gap) - log_odds_target
        dkl = t * t * m.variance
        inv_sum = inv_kl + inv_gap
        slope = dkl * inv_sum
        step = -residual / slope  # Newton, in units of x = log t
        curvature = (2.0 * dkl - t * t * t * m.skewness) * inv_sum + dkl * dkl * (
            inv_gap * inv_gap - inv_kl * inv_kl
        )
        correction = 1.0 + 0.5 * step * (curvature / slope - saturated)
        halley = (np.abs(residual) <= HALLEY_RANGE) & (correction > 0.0)
        step = np.where(halley, step / correction, step)
        proposal = t * np.where(saturated, 1.0 + step, np.exp(step))
    inside = (proposal > lo) & (proposal < hi)  # False for NaN
    return np.where(inside, proposal, np.sqrt(lo * hi))


def _narrow(lo: FloatArray, hi: FloatArray, inv_temperature: FloatArray, above: BoolArray
            ) -> tuple[FloatArray, FloatArray]:
    """The bracket after evaluating KL at t in [lo, hi] (each (M,)): t replaces hi where
    KL(t) > delta (``above``), lo elsewhere.

    Branch-free (a select on a mask as random as ``above`` is several times slower): t / 1 = t
    and t / 0 = inf, t * 1 = t and t * 0 = 0 < lo, so min / max pick exactly t or the old end.
    """
    below = ~above
    with np.errstate(divide="ignore"):
        new_hi = np.minimum(hi, inv_temperature / above)
    return np.maximum(lo, inv_temperature * below), new_hi


def _compress(keep: IndexArray, *arrays: NDArray[Any]) -> list[NDArray[Any]]:
    """C-contiguous copies of the columns ``keep`` of (K, M) or entries of (M,) arrays."""
    return [array.take(keep, axis=-1) for array in arrays]


def _solve_budget(
    weights: FloatArray, excess: FloatArray, missed: BoolArray, delta: float
) -> _Solution:
    """Find t = 1/beta with KL(pi'_t || pi-bar) = delta (Algorithm 1, steps 12-15).

    Safeguarded Halley in log-odds coordinates (``HALLEY_ITERATIONS`` at most, then geometric
    bisection) on a bracket that always satisfies KL(lo) < delta < KL(hi); iterates only on
    unconverged states, compressing the active subset when some converge. A state stops when
    |KL - delta| <= tolerance (plus the rounding error of KL) or, failing that, when its bracket
    has collapsed to rounding level (then it takes lo if KL(t) > delta, so the budget holds).
    States whose largest reachable KL (t -> inf) does not exceed delta (only possible when
    Assumption 2 is broken) get the t -> inf limit and ``solved`` False.

    Args:
        weights: (K, M) pi-bar of states with KL(pi_proj || pi-bar) > delta.
        excess: (K, M) normalised excess cost (in [0, 1], 0 on A_N).
        missed: (M,) pi-bar gives no mass to A_N (Assumption 2 broken).
        delta: KL budget.
    """
    excess = _shift_to_support(weights, excess, missed)
    floor = excess == 0.0
    floor_weights = weights * floor
    floor_mass = floor_weights.sum(axis=0)
    sup_kl = -np.log(floor_mass)
    solvable = sup_kl > delta
    probs = np.empty_like(weights)
    inv_temperature = np.full(weights.shape[1], np.nan)
    rows = _at_least_two(_true_indices(solvable))
    if not solvable.all():
        unsolvable = _at_least_two(_true_indices(~solvable))
        limit = _compress(unsolvable, floor_weights, floor)
        probs[:, unsolvable] = _renormalise(limit[0], limit[1])
        if not rows.size:
            return _Solution(probs, inv_temperature, solvable)
        weights, excess, floor, floor_weights, floor_mass, sup_kl = _compress(
            rows, weights, excess, floor, floor_weights, floor_mass, sup_kl
        )
    lo, hi, t = _initial_bracket(weights, excess, floor, sup_kl, delta)
    weights, log_scale, floor_scaled = _scaled_weights(weights, floor_weights, floor_mass)
    log_odds_target = np.log(delta) - np.log(sup_kl - delta)
    tolerance = KL_REL_TOL * delta + KL_ABS_TOL
    pending = np.ones(rows.size, dtype=bool)  # not yet stored (finished states may iterate on)
    for iteration in range(MAX_SOLVER_ITERATIONS):
        family = (weights, excess, log_scale, floor_scaled)
        level = _level(*family, t)
        lo, hi = _narrow(lo, hi, t, level.kl > delta)
        finished = np.abs(level.kl - delta) <= tolerance + level.rounding
        if iteration >= COLLAPSE_CHECK_ITERATION:
            finished = _settle_collapsed(level, family, t, lo, hi, finished)
        finished &= pending
        done = _true_indices(finished)
        if done.size:
            probs[:, rows[done]] = level.tilted.take(done, axis=1) / level.partition[done]
            inv_temperature[rows[done]] = t[done]
            pending[done] = False
            left = int(np.count_nonzero(pending))
            if not left:
                break
            if left < COMPRESS_FRACTION * pending.size:
                keep = _at_least_two(_true_indices(pending))
                rows, weights, excess, log_scale, floor_scaled, pending = _compress(
                    keep, rows, weights, excess, log_scale, floor_scaled, pending
                )
                log_odds_target, lo, hi, t = _compress(keep, log_odds_target, lo, hi, t)
                level = level.take(keep)
        if iteration < HALLEY_ITERATIONS:
            t = _log_odds_step(t, _slopes(level, excess), log_odds_target, (lo, hi))
        else:
            t = np.sqrt(lo * hi)
    else:  # not reached in practice: bisection collapses any bracket within ~70 iterations
        at_lo = _level(weights, excess, log_scale, floor_scaled, lo)
        left_rows = rows[pending]
        probs[:, left_rows] = (at_lo.tilted / at_lo.partition)[:, pending]
        inv_temperature[left_rows] = lo[pending]
    return _Solution(probs, inv_temperature, solvable)


def _settle_collapsed(
    level: _Level,
    family: tuple[FloatArray, FloatArray, FloatArray, FloatArray],
    inv_temperature: FloatArray,
    lo: FloatArray,
    hi: FloatArray,
    finished: BoolArray,
) -> BoolArray:
    """Finish states whose bracket collapsed to rounding level before reaching the tolerance.

    Those with KL(t) > delta are moved to t = lo (KL(lo) < delta) in place: ``level``'s
    tilted and partition columns and ``inv_temperature`` are overwritten. ``family`` holds the
    first four arguments of :func:`_level`; arrays are (K, M) and (M,). Returns the updated
    (M,) ``finished`` mask.
    """
    collapsed = ~finished & (hi - lo <= 4.0 * np.finfo(np.float64).eps * hi)
    retreat = _at_least_two(_true_indices(collapsed & (lo < inv_temperature)))
    if retreat.size:
        inv_temperature[retreat] = lo[retreat]
        at_lo = _level(*_compress(retreat, *family, lo))
        level.tilted[:, retreat] = at_lo.tilted
        level.partition[retreat] = at_lo.partition
    return finished | collapsed


# ----------------------------------------------------------------------------- methods


def _constant_branch(count: int, branch: Branch) -> BranchArray:
    """(count,) int8 array filled with ``branch``."""
    return np.full(count, branch, dtype=np.int8)


def _no_beta(count: int) -> FloatArray:
    """(count,) NaN temperatures."""
    return np.full(count, np.nan)


def _shape_unsupervised(problem: _Problem) -> _Shaped:
    """Return the base distribution."""
    count = problem.base.shape[1]
    return _Shaped(problem.base, _no_beta(count), _constant_branch(count, Branch.UNSUPERVISED))


def _shape_filter(problem: _Problem) -> _Shaped:
    """Return pi-bar."""
    count = problem.base.shape[1]
    return _Shaped(problem.filtered, _no_beta(count), _constant_branch(count, Branch.FILTERED))


def _shape_naive(problem: _Problem) -> _Shaped:
    """Naive augment as the authors ran it: pi-bar * 1 / (1 + phi / sum(phi)), all K actions."""
    cost = problem.cost
    highest = cost.max(axis=0)
    uniform = highest - cost.min(axis=0) <= COST_REL_TOL * highest
    total = cost.sum(axis=0)
    total[uniform] = np.inf  # uniform states are not reweighted: scale 1 / (1 + 0)
    scale = cost / total
    scale += 1.0
    reweighted = problem.filtered / scale
    reweighted /= reweighted.sum(axis=0)
    reweighted[:, uniform] = problem.filtered[:, uniform]
    branch = np.where(uniform, Branch.UNIFORM_COST, Branch.NAIVE).astype(np.int8)
    return _Shaped(reweighted, _no_beta(cost.shape[1]), branch)


def _shape_projection(problem: _Problem) -> _Shaped:
    """Cost-optimal projection whatever its KL; pi-bar where the cost is uniform."""
    geometry = _cost_geometry(problem.cost, problem.permissible)
    projected, _ = _project(problem.filtered, geometry.cheapest)
    probs = np.where(geometry.uniform, problem.filtered, projected)
    branch = np.where(geometry.uniform, Branch.UNIFORM_COST, Branch.PROJECTION).astype(np.int8)
    return _Shaped(probs, _no_beta(probs.shape[1]), branch)


def _shape_fixed(problem: _Problem) -> _Shaped:
    """Tilt pi-bar with the given beta (no KL check); pi-bar where the cost is uniform."""
    geometry = _cost_geometry(problem.cost, problem.permissible)
    missed = (problem.filtered * geometry.cheapest).sum(axis=0) == 0.0
    excess = _shift_to_support(problem.filtered, geometry.excess, missed)
    tilted = _tilt(problem.filtered, excess, 1.0 / problem.beta)
    probs = np.where(geometry.uniform, problem.filtered, tilted)
    branch = np.where(geometry.uniform, Branch.UNIFORM_COST, Branch.FIXED).astype(np.int8)
    beta = np.where(geometry.uniform, np.nan, problem.beta)
    return _Shaped(probs, beta, branch)


def _shape_adaptive(problem: _Problem) -> _Shaped:
    """Algorithm 1: pi-bar, pi_proj within budget, or pi' with beta solved for KL = delta."""
    geometry = _cost_geometry(problem.cost, problem.permissible)
    probs, cheapest_mass = _project(problem.filtered, geometry.cheapest)
    with np.errstate(divide="ignore"):
        over_budget = -np.log(cheapest_mass) > problem.delta
    to_solve = _at_least_two(_true_indices(over_budget & ~geometry.uniform))
    branch = np.where(geometry.uniform, Branch.UNIFORM_COST, Branch.PROJECTION).astype(np.int8)
    uniform = _true_indices(geometry.uniform)
    if uniform.size:
        probs[:, uniform] = problem.filtered.take(uniform, axis=1)
    beta = _no_beta(branch.size)
    if to_solve.size:
        solution = _solve_budget(
            _columns(problem.filtered, to_solve),
            _columns(geometry.excess, to_solve),
            cheapest_mass[to_solve] == 0.0,
            problem.delta,
        )
        probs[:, to_solve] = solution.probs
        beta[to_solve] = 1.0 / solution.inv_temperature
        branch[to_solve] = np.where(solution.solved, Branch.SOLVED, Branch.PROJECTION)
    return _Shaped(probs, beta, branch)


_SHAPERS: Final[dict[str, Callable[[_Problem], _Shaped]]] = {
    "unsupervised": _shape_unsupervised,
    "filter": _shape_filter,
    "naive": _shape_naive,
    "adaptive": _shape_adaptive,
    "fixed": _shape_fixed,
    "projection": _shape_projection,
}


# ----------------------------------------------------------------------------- output


def _kl_divergence(probs: FloatArray, reference: FloatArray) -> FloatArray:
    """KL(probs || reference) per state; actions where probs is 0 contribute 0.

    Args:
        probs: (K, B).
        reference: (K, B).

    Returns:
        (B,) KL in nats; inf where probs has mass where reference has none.
    """
    vacant = probs == 0.0  # 0 * log(0 / q) := 0: use the ratio 1 / 1 there
    numerator, denominator = probs + vacant, reference + vacant
    with np.errstate(divide="ignore", over="ignore"):
        terms = np.log(numerator / denominator)
    overflowed = np.isinf(terms) & (denominator > 0.0)  # ratio above 1.8e308, e.g. q ~ 1e-310
    if overflowed.any():
        terms[overflowed] = np.log(numerator[overflowed]) - np.log(denominator[overflowed])
    terms *= probs
    return terms.sum(axis=0)
