"""Norms with memory: the per-episode state of a profile's stateful terms, online and offline.

A stateful term (:class:`scps.terms.StatefulTerm`) costs a scene given its episode's *state*
and updates that state after the executed action. :class:`EpisodeState` holds the states of
every stateful term of a profile for N rows, each row its own episode, together with the policy
period ``dt_s`` the updates advance time by. It is explicit (plain named numpy arrays),
deterministic (a function of the episode's scenes and executed actions only) and serialisable
(:meth:`EpisodeState.to_arrays` / :meth:`EpisodeState.from_arrays`, e.g. through ``np.savez``).

Online, :class:`scps.Supervisor` takes a state with each decision and returns the state after
the executed action (``Decision.next_state``). Offline, :func:`evaluate_history` re-runs a
logged history in logged order (each episode from its first step, with the logged executed
actions) and gives, for every step, the values the online decision saw, bit-identical: every
term computes row by row, so a row's value does not depend on which other rows share its call.

A re-shaping with another method or profile keeps the *logged* history: the state at step t is
the one reached by the actions actually executed before t, so each step's costs are the
counterfactual of deciding differently at that step alone, not of a whole different episode.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from scps.costs import ActionContext, CostBreakdown, action_context, sum_terms
from scps.errors import ScpsError
from scps.scene import FloatArray, SceneBatch
from scps.terms import CostTerm, State

#: separator of ``<term>.<state name>`` in flat names (log columns, :meth:`EpisodeState.to_arrays`)
SEPARATOR = "."
#: the keys of the policy period and the row count in :meth:`EpisodeState.to_arrays`
DT_KEY = "dt_s"
ROWS_KEY = "rows"


def stateful_terms(terms: Iterable[CostTerm]) -> tuple[CostTerm, ...]:
    """The stateful ones among ``terms``, in order."""
    return tuple(term for term in terms if term.stateful is not None)


def _period(dt_s: Any) -> float:
    if isinstance(dt_s, bool) or not isinstance(dt_s, int | float | np.integer | np.floating) \
            or not (np.isfinite(dt_s) and dt_s > 0):
        raise ScpsError(f"dt_s (the policy period) must be a finite number of seconds > 0, "
                         f"got {dt_s!r}")
    return float(dt_s)


@dataclass(frozen=True)
class EpisodeState:
    """The states of a profile's stateful terms for ``rows`` episodes.

    Attributes:
        dt_s: the policy period [s] each update advances time by.
        rows: N, the number of episodes.
        terms: term name -> that term's state (name -> read-only (N, ...) array).
    """

    dt_s: float
    rows: int
    terms: Mapping[str, State]

    def take(self, index: int | Sequence[int] | npt.NDArray[np.integer]) -> EpisodeState:
        """Rows ``index`` (an int keeps one row), in that order."""
        rows = np.atleast_1d(np.asarray(index, dtype=np.intp))
        return EpisodeState(self.dt_s, len(rows), {
            name: {key: _frozen(value[rows]) for key, value in state.items()}
            for name, state in self.terms.items()})

    def replace_rows(self, index: Sequence[int] | npt.NDArray[np.integer],
                     other: EpisodeState) -> EpisodeState:
        """This state with rows ``index`` replaced by the rows of ``other`` (same terms), e.g. a
        fresh :func:`initial_state` for the rows whose episode restarts."""
        rows = np.asarray(index, dtype=np.intp)
        if len(rows) != other.rows or set(other.terms) != set(self.terms):
            raise ScpsError(f"replace_rows: {len(rows)} rows from a state of {other.rows} rows "
                             f"and terms {sorted(other.terms)} (this one: {sorted(self.terms)})")
        out: dict[str, State] = {}
        for name, state in self.terms.items():
            out[name] = {}
            for key, value in state.items():
                new = np.array(value)
                new[rows] = other.terms[name][key]
                out[name][key] = _frozen(new)
        return EpisodeState(self.dt_s, self.rows, out)

    def columns(self) -> dict[str, FloatArray]:
        """Every state array as float64, named ``<term>.<name>``: the log's state columns."""
        return {f"{name}{SEPARATOR}{key}": np.asarray(value, dtype=np.float64)
                for name, state in self.terms.items() for key, value in state.items()}

    def to_arrays(self) -> dict[str, np.ndarray]:
        """A flat name -> array form (``dt_s``, ``rows`` and ``<term>.<name>``) that
        ``np.savez`` stores and :meth:`from_arrays` reads back identically."""
        out: dict[str, np.ndarray] = {DT_KEY: np.array(self.dt_s), ROWS_KEY: np.array(self.rows)}
        for name, state in self.terms.items():
            out.update((f"{name}{SEPARATOR}{key}", np.array(value)) for key, value in state.items())
        return out

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray]) -> EpisodeState:
        """The state :meth:`to_arrays` wrote (dtypes and values exactly)."""
        if DT_KEY not in arrays or ROWS_KEY not in arrays:
            raise ScpsError(f"an EpisodeState needs {DT_KEY!r} and {ROWS_KEY!r}; got the keys "
                             f"{sorted(arrays)}")
        terms: dict[str, State] = {}
        rows = int(arrays[ROWS_KEY])
        for flat, value in arrays.items():
            if flat in (DT_KEY, ROWS_KEY):
                continue
            name, sep, key = flat.partition(SEPARATOR)
            if not sep:
                raise ScpsError(f"EpisodeState array {flat!r} is not named <term>.<name>")
            value = np.asarray(value)
            if value.ndim == 0 or len(value) != rows:
                raise ScpsError(f"EpisodeState array {flat!r} has shape {value.shape}, "
                                 f"expected {rows} rows")
            terms.setdefault(name, {})[key] = _frozen(np.array(value))
        return cls(_period(float(arrays[DT_KEY])), rows, terms)

    def equals(self, other: EpisodeState) -> bool:
        """Bit-for-bit equality (period, rows, names, dtypes and values)."""
        mine, theirs = self.to_arrays(), other.to_arrays()
        return self.rows == other.rows and mine.keys() == theirs.keys() and all(
            mine[k].dtype == theirs[k].dtype and mine[k].shape == theirs[k].shape
            and mine[k].tobytes() == theirs[k].tobytes() for k in mine)


def _frozen(array: np.ndarray) -> np.ndarray:
    array.flags.writeable = False
    return array


def initial_state(terms: Iterable[CostTerm], rows: int, dt_s: float) -> EpisodeState:
    """The state of ``rows`` episodes at their start for the stateful ones among ``terms``.

    Raises:
        ValueError: ``rows`` < 0 or a bad ``dt_s``.
        CostTermError: a term's ``initial`` raised or returned a bad state.
    """
    if isinstance(rows, bool) or not isinstance(rows, int | np.integer) or rows < 0:
        raise ScpsError(f"rows must be an integer >= 0, got {rows!r}")
    period = _period(dt_s)
    return EpisodeState(period, int(rows), {term.name: term.initial(int(rows))
                                            for term in stateful_terms(terms)})


def stack_states(states: Sequence[EpisodeState]) -> EpisodeState:
    """One state of the rows of ``states``, in order (same terms and period)."""
    if not states:
        raise ScpsError("stack_states needs at least one state")
    first = states[0]
    for other in states[1:]:
        if other.dt_s != first.dt_s or set(other.terms) != set(first.terms):
            raise ScpsError("stack_states: states of different periods or terms")
    return EpisodeState(first.dt_s, sum(s.rows for s in states), {
        name: {key: _frozen(np.concatenate([s.terms[name][key] for s in states]))
               for key in state} for name, state in first.terms.items()})


def check_state(state: Any, terms: Iterable[CostTerm], rows: int, where: str) -> EpisodeState:
    """``state`` if it is an :class:`EpisodeState` of ``rows`` rows for exactly the stateful
    ones among ``terms``.

    Raises:
        ValueError: naming what does not match (``where`` prefixes the message).
    """
    names = [term.name for term in stateful_terms(terms)]
    if not isinstance(state, EpisodeState):
        raise ScpsError(f"{where}: state must be a scps.EpisodeState (from "
                         f"Supervisor.initial_state), got {type(state).__name__}")
    if sorted(state.terms) != sorted(names):
        raise ScpsError(f"{where}: the state holds the terms {sorted(state.terms)}, but the "
                         f"profile's stateful terms are {sorted(names)}")
    if state.rows != rows:
        raise ScpsError(f"{where}: the state has {state.rows} rows for {rows} states")
    return state


def advance(terms: Iterable[CostTerm], state: EpisodeState, scenes: SceneBatch,
            costs: CostBreakdown, action: npt.ArrayLike) -> EpisodeState:
    """The state after each row executed ``action`` in ``scenes`` (``costs`` from
    :func:`scps.costs.evaluate_terms` of those scenes: its context is reused).

    Raises:
        CostTermError: a term's ``update`` raised or returned a bad state.
    """
    ctx = costs.context
    if ctx is None:
        raise ScpsError("advance: the costs carry no context (evaluate them with "
                        "scps.costs.evaluate_terms)")
    executed = np.asarray(action, dtype=np.int64).reshape(len(scenes))
    return EpisodeState(state.dt_s, state.rows, {
        term.name: term.update(state.terms[term.name], scenes, ctx, executed, state.dt_s)
        for term in stateful_terms(terms)})


@dataclass(frozen=True)
class History:
    """The costs of a logged history, re-run in logged order.

    Attributes:
        costs: the (N, 5) costs of every step, as the online decisions saw them.
        states: ``<term>.<name>`` -> (N, ...) float64 state each step's decision was taken in
            (the log's state columns).
    """

    costs: CostBreakdown
    states: dict[str, FloatArray]


def episode_positions(starts: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """(episode index, position within the episode) of every row, from the (N,) bool ``starts``
    (True where an episode begins; row 0 must be one)."""
    first = np.asarray(starts, dtype=bool)
    if first.size and not first[0]:
        raise ScpsError("a history must begin with an episode start (row 0 is not one)")
    episode = np.cumsum(first) - 1
    position = np.arange(len(first)) - np.flatnonzero(first)[episode] if first.size else episode
    return episode, position


def evaluate_history(scenes: SceneBatch, profile: Any, terms: tuple[CostTerm, ...], *,
                     starts: npt.ArrayLike, actions: npt.ArrayLike, dt_s: float) -> History:
    """Every step's costs along a history of episodes, stateful terms included.

    Rows are steps in the order they happened: each episode is a contiguous block of rows that
    begins with ``starts[i] = True``. Stateless terms run on all rows at once; each stateful
    term runs position by position, on the rows of every episode at that position, from
    :func:`initial_state` at each episode's start and updated with the logged executed action.

    Args:
        scenes: N scenes.
        profile: the profile the terms come from.
        terms: its terms (:func:`scps.costs.profile_terms`).
        starts: (N,) bool, True at each episode's first step.
        actions: (N,) the executed actions.
        dt_s: the policy period [s].

    Returns:
        The :class:`History`.

    Raises:
        ScpsError: the rows do not begin with an episode start or the shapes differ.
        CostTermError: a term raised or returned a bad value.
    """
    n = len(scenes)
    executed = np.asarray(actions, dtype=np.int64)
    if executed.shape != (n,) or np.shape(starts) != (n,):
        raise ScpsError(f"evaluate_history: starts and actions must have shape ({n},), got "
                        f"{np.shape(starts)} and {executed.shape}")
    episode, position = episode_positions(starts)
    ctx = action_context(scenes, profile)
    values = {term.name: term(scenes, ctx) for term in terms if term.stateful is None}
    states: dict[str, FloatArray] = {}
    stateful = stateful_terms(terms)
    if stateful:
        values.update(_run_stateful(stateful, scenes, ctx, episode, position, executed, dt_s,
                                    states))
    return History(sum_terms(ctx, terms, values), states)


def _run_stateful(stateful: tuple[CostTerm, ...], scenes: SceneBatch, ctx: ActionContext,
                  episode: np.ndarray, position: np.ndarray, executed: np.ndarray, dt_s: float,
                  states: dict[str, FloatArray]) -> dict[str, FloatArray]:
    """The (N, 5) values of the stateful terms, position by position within the episodes; the
    state every step was costed in goes into ``states`` (flat ``<term>.<name>`` columns)."""
    n = len(scenes)
    start = initial_state(stateful, int(episode[-1]) + 1 if n else 0, dt_s)
    working = {name: {key: np.array(value) for key, value in state.items()}
               for name, state in start.terms.items()}
    for name, state in working.items():
        for key, value in state.items():
            states[f"{name}{SEPARATOR}{key}"] = np.zeros((n, *value.shape[1:]))
    out = {term.name: np.zeros((n, ctx.next_speed_mps.shape[1])) for term in stateful}
    order = np.lexsort((np.arange(n), position))
    for rows in np.split(order, np.cumsum(np.bincount(position, minlength=1))[:-1]):
        if not len(rows):
            continue
        ids = episode[rows]
        sub_scenes, sub_ctx = scenes.take(rows), ctx.take(rows)
        for term in stateful:
            here = {key: _frozen(value[ids]) for key, value in working[term.name].items()}
            for key, value in here.items():
                states[f"{term.name}{SEPARATOR}{key}"][rows] = value
            out[term.name][rows] = term.cost(here, sub_scenes, sub_ctx, start.dt_s)
            new = term.update(here, sub_scenes, sub_ctx, executed[rows], start.dt_s)
            for key, value in new.items():
                working[term.name][key][ids] = value
    return out
