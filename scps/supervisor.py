"""The run-time supervisor as one object: a base policy's output in, a supervised action out.

:class:`Supervisor` is the whole SCPS decision for one state (:meth:`Supervisor.decide`) or for
a batch of states in one batched :func:`scps.shaping.shape` call (:meth:`Supervisor.decide_batch`):
Q-values -> softmax at ``temperature`` (or the agent's own probabilities) -> constraint and norm
costs of the scene under the profile (:func:`scps.costs.evaluate`) -> shaping -> the executed
action, the arg-max of the final distribution or a draw from it with a caller's generator.
``scps record`` decides through this same object, so a decision made in a user's loop equals the
one the recorder would log for the same state.

Every state's decision depends on that state alone: a row of :meth:`decide_batch` is
bit-identical to :meth:`decide` of the same state (costs and shaping are per-state exact).

**Norms with memory.** A profile with stateful terms (:class:`scps.terms.StatefulTerm`) needs
each episode's :class:`scps.history.EpisodeState`, handed in explicitly and returned (the
supervisor itself keeps no per-episode state, so one supervisor serves any number of episodes
and rows)::

    state = supervisor.initial_state(dt_s=1.0)          # at the episode's start
    decision = supervisor.decide(scene, q_values=q, state=state)
    state = decision.next_state                         # after executing decision.action

``decide_batch`` takes a state of B rows (``initial_state(B, dt_s=...)``) and returns B rows;
:meth:`Supervisor.advance` gives the next state for an action other than the decision's.
:class:`record.SupervisedPolicy` and :class:`record.SupervisedEnv` are the stateful wrappers
that keep it for you.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from scps.costs import ACTION_NAMES, CostBreakdown, evaluate_terms, profile_terms
from scps.errors import FieldError
from scps.history import EpisodeState, advance, check_state, initial_state, stateful_terms
from scps.profiles import Profile, load_profile
from scps.scene import SceneBatch
from scps.settings import DEFAULTS, ShapingSettings
from scps.shaping import Branch, shape
from scps.terms import CostTerm

FloatArray = npt.NDArray[np.float64]
NUM_ACTIONS = len(ACTION_NAMES)


def softmax(q_values: npt.ArrayLike, temperature: float) -> FloatArray:
    """Softmax of (..., K) Q-values at a temperature > 0, stable in float64."""
    z = np.asarray(q_values, dtype=np.float64) / temperature
    z = np.exp(z - z.max(axis=-1, keepdims=True))
    return z / z.sum(axis=-1, keepdims=True)


@dataclass(frozen=True)
class Assessment:
    """What the supervisor makes of a state before any policy is involved.

    Attributes:
        permissible: (K,) bool permissible action set (the filter's; all True without filter).
        violation: (K,) weighted hard-constraint violation per action.
        cost: (K,) weighted norm cost per action.
        constraints: name -> (K,) 0/1 per action, every active constraint.
        norms: name -> (K,) 0/1 per action, every norm.
        ttc_front_s: TTC to the front neighbour in the ego's lane at its current speed [s].
    """

    permissible: npt.NDArray[np.bool_]
    violation: FloatArray
    cost: FloatArray
    constraints: dict[str, FloatArray]
    norms: dict[str, FloatArray]
    ttc_front_s: float


@dataclass(frozen=True)
class Decision(Assessment):
    """One supervised decision, or B of them (``decide_batch``: a leading (B,) axis everywhere).

    The state's :class:`Assessment` (its fields come first) and what the policy made of it.

    Attributes:
        action: the executed action (int; (B,) int64 for a batch).
        q_values: (K,) the Q-values given, float64; (0,) when probabilities were given.
        base: (K,) base distribution pi (softmax of the Q-values, or the given probabilities).
        filtered: (K,) filtered distribution pi-bar.
        probs: (K,) final distribution.
        beta: temperature used (NaN unless the branch is SOLVED or FIXED).
        kl: KL(probs || filtered) in nats.
        branch: which step of the shaping produced ``probs`` (:class:`scps.shaping.Branch`).
        ttc_front_s: as :class:`Assessment`'s; (B,) for a batch.
        state: the episode state the decision was taken in (None without one).
        next_state: the episode state after executing ``action``: hand it to the next decision
            (None without a state).
    """

    action: Any
    q_values: FloatArray
    base: FloatArray
    filtered: FloatArray
    probs: FloatArray
    beta: Any
    kl: Any
    branch: Any
    ttc_front_s: Any
    state: EpisodeState | None = None
    next_state: EpisodeState | None = None

    def __len__(self) -> int:
        """B for a batch; a single decision has no length."""
        if self.base.ndim == 1:
            raise TypeError("a single Decision has no len(); decide_batch returns batches")
        return int(self.base.shape[0])

    def __getitem__(self, index: int) -> Decision:
        """State ``index`` of a batch, as a single decision."""
        if self.base.ndim == 1:
            raise TypeError("a single Decision cannot be indexed")
        i = int(index)
        return Decision(
            action=int(self.action[i]), q_values=self.q_values[i], base=self.base[i],
            filtered=self.filtered[i], probs=self.probs[i], beta=float(self.beta[i]),
            kl=float(self.kl[i]), branch=Branch(int(self.branch[i])),
            permissible=self.permissible[i], violation=self.violation[i], cost=self.cost[i],
            constraints={k: v[i] for k, v in self.constraints.items()},
            norms={k: v[i] for k, v in self.norms.items()}, ttc_front_s=float(self.ttc_front_s[i]),
            state=None if self.state is None else self.state.take(i),
            next_state=None if self.next_state is None else self.next_state.take(i))


def _profile(value: object) -> Profile:
    if isinstance(value, Profile):
        return value
    if isinstance(value, str | os.PathLike):
        return load_profile(value)
    raise FieldError("profile", f"must be a Profile, a shipped profile name or a TOML path, got "
                     f"{type(value).__name__}")


class Supervisor:
    """SCPS in front of any discrete-action agent of highway-env's five meta-actions.

    Args:
        profile: a :class:`scps.profiles.Profile`, a shipped profile name or a TOML path.
        method: shaping method, one of :data:`scps.shaping.METHODS`.
        delta: KL budget (nats, > 0) of ``adaptive``.
        beta: temperature (> 0) of ``fixed``.
        filter: apply the permissible-action filter.
        temperature: softmax temperature (> 0) turning Q-values into the base distribution
            (not applied to given probabilities).

    Raises:
        FieldError: naming the bad argument (:meth:`scps.settings.ShapingSettings.validate`;
            ProfileError for a bad profile).
    """

    def __init__(self, profile: Profile | str | os.PathLike[str] = "cautious", *,
                 method: str = DEFAULTS.method, delta: float = DEFAULTS.delta,
                 beta: float = DEFAULTS.beta, filter: bool = DEFAULTS.filter,
                 temperature: float = DEFAULTS.temperature) -> None:
        settings = ShapingSettings(method=method, delta=delta, beta=beta, filter=filter,
                                   temperature=temperature).validate()
        self.profile = _profile(profile)
        self.method = settings.method
        self.delta = settings.delta
        self.beta = settings.beta
        self.filter = settings.filter
        self.temperature = settings.temperature
        # (profile, its terms ready to call): loaded on first use, again if profile is replaced
        self._terms: tuple[Profile, tuple[CostTerm, ...]] | None = None

    @property
    def settings(self) -> ShapingSettings:
        """The shaping settings (everything but the profile) as one value."""
        return ShapingSettings(method=self.method, delta=self.delta, beta=self.beta,
                               filter=self.filter, temperature=self.temperature)

    def terms(self) -> tuple[CostTerm, ...]:
        """The profile's terms, ready to call (loaded once, again if ``profile`` is replaced)."""
        if self._terms is None or self._terms[0] is not self.profile:
            self._terms = (self.profile, profile_terms(self.profile))
        return self._terms[1]

    @property
    def stateful_names(self) -> tuple[str, ...]:
        """Names of the profile's stateful terms (empty: decisions need no episode state)."""
        return tuple(term.name for term in stateful_terms(self.terms()))

    def initial_state(self, rows: int = 1, *, dt_s: float) -> EpisodeState:
        """The episode state of ``rows`` episodes at their start.

        Args:
            rows: the number of episodes (1 for :meth:`decide`, B for :meth:`decide_batch`).
            dt_s: the policy period [s] (``1 / policy_frequency`` of the environment).
        """
        return initial_state(self.terms(), rows, dt_s)

    def advance(self, state: EpisodeState, scenes: SceneBatch,
                action: npt.ArrayLike) -> EpisodeState:
        """The state after executing ``action`` ((B,) or an int) in ``scenes`` from ``state``
        (``Decision.next_state`` already is this for the decision's own action)."""
        check_state(state, self.terms(), len(scenes), "Supervisor.advance")
        return advance(self.terms(), state, scenes, self._costs(scenes, state), action)

    def _costs(self, scenes: SceneBatch, state: EpisodeState | None = None) -> CostBreakdown:
        """The profile's costs of ``scenes`` (:func:`scps.costs.evaluate`, the terms loaded once)."""
        return evaluate_terms(scenes, self.profile, self.terms(), state)

    def _state(self, state: EpisodeState | None, rows: int, where: str) -> EpisodeState | None:
        """``state`` checked against the profile, or None; a stateful profile needs one."""
        if state is None:
            names = self.stateful_names
            if names:
                raise FieldError("state", f": Supervisor.{where}: profile {self.profile.name!r} has "
                                 f"stateful terms ({', '.join(names)}): pass state="
                                 "supervisor.initial_state(dt_s=...) at the episode's start "
                                 "and decision.next_state after each step")
            return None
        return check_state(state, self.terms(), rows, f"Supervisor.{where}")

    def __deepcopy__(self, memo: dict[int, Any]) -> Supervisor:
        """A new supervisor with the same settings, sharing the (immutable) profile."""
        return Supervisor(self.profile, method=self.method, delta=self.delta, beta=self.beta,
                          filter=self.filter, temperature=self.temperature)

    def __repr__(self) -> str:
        return (f"Supervisor(profile={self.profile.name!r}, method={self.method!r}, "
                f"delta={self.delta!r}, beta={self.beta!r}, filter={self.filter!r}, "
                f"temperature={self.temperature!r})")

    def assess(self, scene: SceneBatch, *, state: EpisodeState | None = None) -> Assessment:
        """The permissible set, costs and front TTC of one state (no base policy needed).

        Args:
            scene: a one-state :class:`SceneBatch`.
            state: its episode state (one row); needed when the profile has stateful terms.
        """
        _check_call(scene, None, one_state=True)
        costs = self._costs(scene, self._state(state, 1, "assess"))
        # the filter's permissible set does not depend on the base distribution
        out = shape(np.full(NUM_ACTIONS, 1.0 / NUM_ACTIONS), cost=costs.cost[0],
                    violation=costs.violation[0], method="filter", filter=self.filter)
        return Assessment(permissible=np.asarray(out.permissible), violation=costs.violation[0],
                          cost=costs.cost[0],
                          constraints={k: v[0] for k, v in costs.constraints.items()},
                          norms={k: v[0] for k, v in costs.norms.items()},
                          ttc_front_s=float(costs.ttc_front_s[0]))

    def decide(self, scene: SceneBatch, *, q_values: npt.ArrayLike | None = None,
               probs: npt.ArrayLike | None = None, rng: np.random.Generator | None = None,
               state: EpisodeState | None = None) -> Decision:
        """The supervised decision in one state.

        Args:
            scene: a one-state :class:`SceneBatch` (e.g. ``record.scene_from_env(env)``).
            q_values: (K,) the agent's Q-values; exactly one of ``q_values`` / ``probs``.
            probs: (K,) the agent's action probabilities (rows sum to 1 within 1e-6).
            rng: draw the action from the final distribution with this generator; None takes
                its arg-max.
            state: the episode's state (one row, :meth:`initial_state` at its start, then the
                previous ``decision.next_state``); needed when the profile has stateful terms.

        Returns:
            The :class:`Decision` (per-action arrays of shape (K,)).
        """
        _check_call(scene, rng, one_state=True)
        q = None if q_values is None else _vector("q_values", q_values)[None]
        p = None if probs is None else _vector("probs", probs)[None]
        return self._decide(scene, q, p, rng, self._state(state, 1, "decide"))[0]

    def decide_batch(self, scenes: SceneBatch, *, q_values: npt.ArrayLike | None = None,
                     probs: npt.ArrayLike | None = None, rng: np.random.Generator | None = None,
                     state: EpisodeState | None = None) -> Decision:
        """The supervised decisions in B states, shaped in one batched call.

        Args:
            scenes: B scenes.
            q_values: (B, K) Q-values; exactly one of ``q_values`` / ``probs``.
            probs: (B, K) action probabilities.
            rng: draw each state's action, in order, with this generator; None takes arg-maxes.
            state: the B rows' episode states (row i: state i's episode); needed when the
                profile has stateful terms.

        Returns:
            A batched :class:`Decision` ((B,) and (B, K) arrays); ``decision[i]`` is state i's.
        """
        _check_call(scenes, rng, one_state=False)
        return self._decide(scenes, q_values, probs, rng,
                            self._state(state, len(scenes), "decide_batch"))

    def _decide(self, scenes: SceneBatch, q_values: npt.ArrayLike | None,
                probs: npt.ArrayLike | None, rng: np.random.Generator | None,
                state: EpisodeState | None = None) -> Decision:
        """:meth:`decide_batch` after :func:`_check_call` and the state's check."""
        q, base = self._base(len(scenes), q_values, probs)
        costs = self._costs(scenes, state)
        out = shape(base, cost=costs.cost, violation=costs.violation, method=self.method,
                    delta=self.delta, beta=self.beta, filter=self.filter)
        final = np.asarray(out.probs)
        if rng is None:
            action = np.argmax(final, axis=1).astype(np.int64)
        else:
            action = np.array([rng.choice(NUM_ACTIONS, p=row) for row in final], dtype=np.int64)
        return Decision(
            action=action, q_values=q, base=base, filtered=np.asarray(out.filtered), probs=final,
            beta=np.asarray(out.beta), kl=np.asarray(out.kl), branch=np.asarray(out.branch),
            permissible=np.asarray(out.permissible), violation=costs.violation, cost=costs.cost,
            constraints=dict(costs.constraints), norms=dict(costs.norms),
            ttc_front_s=costs.ttc_front_s, state=state,
            next_state=None if state is None else advance(self.terms(), state, scenes, costs,
                                                          action))

    def _base(self, n_states: int, q_values: npt.ArrayLike | None,
              probs: npt.ArrayLike | None) -> tuple[FloatArray, FloatArray]:
        """(Q-values or (B, 0), base distribution), both (B, K) float64."""
        if (q_values is None) == (probs is None):
            raise FieldError("q_values", ": give exactly one of {q_values} and {probs}",
                             refs=("q_values", "probs"))
        name, given = ("q_values", q_values) if q_values is not None else ("probs", probs)
        values = _floats(name, given)
        if values.shape != (n_states, NUM_ACTIONS):
            raise FieldError(name, f"must have shape ({n_states}, {NUM_ACTIONS}) for "
                             f"{n_states} states and the {NUM_ACTIONS} actions "
                             f"{', '.join(ACTION_NAMES)}; got {values.shape}")
        if not np.isfinite(values).all():
            raise FieldError(name, f"must be finite, got {values[~np.isfinite(values)][0]!r}")
        if name == "q_values":
            return values, softmax(values, self.temperature)
        return np.zeros((n_states, 0)), values  # shape() checks the rows of probs


def _check_call(scenes: object, rng: object, *, one_state: bool) -> None:
    """The scene and generator arguments of :meth:`Supervisor.decide` (``one_state``: a
    SceneBatch of exactly one state) and :meth:`Supervisor.decide_batch` (any SceneBatch)."""
    if one_state and not (isinstance(scenes, SceneBatch) and len(scenes) == 1):
        got = f"{len(scenes)} states" if isinstance(scenes, SceneBatch) else type(scenes).__name__
        raise FieldError("scene", f"must be a SceneBatch of one state, got {got} "
                         "(decide_batch takes B states)")
    if not isinstance(scenes, SceneBatch):
        raise FieldError("scenes", f"must be a SceneBatch, got {type(scenes).__name__}")
    if rng is not None and not isinstance(rng, np.random.Generator):
        raise FieldError("rng", f"must be a numpy.random.Generator or None, got "
                         f"{type(rng).__name__}")


def _floats(name: str, values: object) -> FloatArray:
    try:
        return np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise FieldError(name, f"must be an array of numbers: {err}") from None


def _vector(name: str, values: npt.ArrayLike) -> FloatArray:
    array = _floats(name, values)
    if array.ndim != 1:
        raise FieldError(name, f"must be a 1-D array of {NUM_ACTIONS} values, got shape "
                         f"{array.shape} (decide_batch takes (B, K))")
    return array
