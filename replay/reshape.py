"""Re-shaping logged decisions offline: pure, batched, no simulation.

The inputs are a log's own columns: the base distribution ``probs_base`` (or, at another softmax
temperature, the logged ``q_values``), and the constraint and norm costs. With the log's profile
the logged costs are used as they are (``scps verify`` checks they recompute identically); with
another profile every constraint and norm is recomputed from the logged scenes
(:func:`record.sim.scenes.recost`). All selected steps are then shaped in one batched
:func:`scps.shaping.shape` call.

Stateful terms (norms with memory) are re-costed by re-running the logged history: each
selected episode from its first step, with the logged executed actions. A replay with another
method, budget or profile therefore keeps the logged history: at each step it computes the
counterfactual decision in the logged state, whose memory holds what the logged episode did
before that step (not what the replayed decisions would have done).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from record.logs import metadata as run_metadata
from record.sim.scenes import history, recost
from scps.costs import CONSTRAINT_NAMES, NORM_NAMES, profile_terms
from scps.errors import FieldError, ScpsError
from scps.history import SEPARATOR
from scps.profiles import Profile, load_profile
from scps.settings import ShapingSettings, positive
from scps.shaping import ShapeResult, shape
from scps.supervisor import softmax

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class ReplaySettings:
    """Everything that determines a re-shaping.

    Attributes:
        method: one of :data:`scps.settings.METHODS` (with delta, beta, filter and temperature
            the :class:`~scps.settings.ShapingSettings`, :meth:`shaping`).
        delta: KL budget (nats, > 0) of ``adaptive``.
        beta: temperature (> 0) of ``fixed``.
        filter: apply the permissible-action filter.
        profile: behaviour profile whose constraints and norms give the costs.
        temperature: softmax temperature turning Q-values into the base distribution.
        dt_s: the log's policy period [s] (stateful terms advance their state by it).
    """

    method: str
    delta: float
    beta: float
    filter: bool
    profile: Profile
    temperature: float
    dt_s: float = 1.0

    def shaping(self) -> ShapingSettings:
        """The shaping settings (everything but the profile)."""
        return ShapingSettings(method=self.method, delta=self.delta, beta=self.beta,
                               filter=self.filter, temperature=self.temperature)

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly form (the profile by name)."""
        return {"method": self.method, "delta": self.delta, "beta": self.beta,
                "filter": self.filter, "profile": self.profile.name,
                "temperature": self.temperature}


@dataclass(frozen=True)
class StepCosts:
    """Per-step, per-action costs under one profile.

    Attributes:
        violation: (N, 5) weighted hard-constraint violation.
        cost: (N, 5) weighted norm cost phi.
        constraints: name -> (N, 5) 0/1 for each active constraint.
        norms: name -> (N, 5) 0/1 for each norm.
        recomputed: True if recomputed from the scenes, False if read from the log.
        states: ``<term>.<name>`` -> (N, ...) state of the stateful terms each step was
            costed in (logged, or re-run from the logged history); empty without any.
    """

    violation: FloatArray
    cost: FloatArray
    constraints: dict[str, FloatArray]
    norms: dict[str, FloatArray]
    recomputed: bool
    states: dict[str, FloatArray] = field(default_factory=dict)


def logged_settings(metadata: Mapping[str, str], source: str | Path = "the log") -> ReplaySettings:
    """The settings a log was recorded with (its ``scps.run`` metadata).

    Args:
        metadata: the record as read.
        source: the log, for messages.

    Raises:
        LogError: the metadata lacks a key or holds a bad or contradictory value
            (:func:`record.logs.metadata.parse`).
    """
    meta = run_metadata.parse(metadata, source)
    config = meta.config
    return ReplaySettings(method=config.method, delta=float(config.delta),
                          beta=float(config.beta), filter=config.filter, profile=meta.profile,
                          temperature=float(config.temperature), dt_s=meta.dt_s)


def override_settings(logged: ReplaySettings, *, method: str | None = None,
                      delta: float | None = None, beta: float | None = None,
                      filter: bool | None = None, profile: str | None = None,
                      temperature: float | None = None) -> ReplaySettings:
    """The logged settings with the given ones replaced (None keeps the logged value).

    Args:
        logged: the log's own settings.
        method: shaping method.
        delta: KL budget, > 0.
        beta: fixed temperature, > 0.
        filter: permissible-action filter on or off.
        profile: shipped profile name or TOML path.
        temperature: softmax temperature, > 0.

    Raises:
        FieldError: a bad setting (:meth:`scps.settings.ShapingSettings.validate`).
        ScpsError: an unknown or invalid profile.
    """
    shaping = logged.shaping().replace(method=method, delta=delta, beta=beta, filter=filter,
                                       temperature=temperature)
    return ReplaySettings(
        method=shaping.method, delta=shaping.delta, beta=shaping.beta, filter=shaping.filter,
        profile=logged.profile if profile is None else load_profile(profile),
        temperature=shaping.temperature,
        dt_s=logged.dt_s,
    )


def logged_costs(columns: Mapping[str, np.ndarray], profile: Profile | None = None) -> StepCosts:
    """The costs stored in the log (valid for the profile it was recorded with).

    Args:
        columns: log step columns of N steps; a constraint the profile did not enable is
            logged as an (N, 0) column and left out.
        profile: the log's own profile; its custom terms' columns are included by name
            (nothing is imported or run).
    """
    custom = () if profile is None else (*profile.custom_constraints, *profile.custom_norms)
    missing = [name for name in ("violation", "cost", *CONSTRAINT_NAMES, *NORM_NAMES,
                                 *(t.name for t in custom)) if name not in columns]
    if missing:
        raise ScpsError(f"the log lacks the cost column(s) {', '.join(missing)} of its own "
                        "profile (a damaged log, or metadata that does not match its steps)")
    constraints = {name: columns[name] for name in CONSTRAINT_NAMES if columns[name].shape[1]}
    norms = {name: columns[name] for name in NORM_NAMES}
    if profile is not None:
        constraints.update((t.name, columns[t.name]) for t in profile.custom_constraints)
        norms.update((t.name, columns[t.name]) for t in profile.custom_norms)
    names = {t.name for t in profile.custom_norms + profile.custom_constraints} \
        if profile is not None else set()
    states = {name: values for name, values in columns.items()
              if name.partition(SEPARATOR)[0] in names and SEPARATOR in name}
    return StepCosts(columns["violation"], columns["cost"], constraints, norms, recomputed=False,
                     states=states)


def recomputed_costs(columns: Mapping[str, np.ndarray], profile: Profile,
                     dt_s: float | None = None) -> StepCosts:
    """Every constraint and norm recomputed from the logged scenes under ``profile``.

    Args:
        columns: log step columns of N steps (with the ragged ``scene_*`` columns), whole
            episodes in logged order.
        profile: the profile to evaluate.
        dt_s: the log's policy period [s]; stateful terms re-run the logged history with it.
    """
    if any(term.stateful is not None for term in profile_terms(profile)):
        rerun = history(columns, profile, dt_s)
        breakdown, states = rerun.costs, rerun.states
    else:
        breakdown, states = recost(columns, profile), {}
    return StepCosts(breakdown.violation, breakdown.cost, breakdown.constraints,
                     breakdown.norms, recomputed=True, states=states)


def step_costs(columns: Mapping[str, np.ndarray], logged: ReplaySettings,
               settings: ReplaySettings) -> StepCosts:
    """Logged costs if the profile is the log's own, else costs recomputed from the scenes
    (stateful terms along the logged history)."""
    if settings.profile == logged.profile:
        return logged_costs(columns, logged.profile)
    return recomputed_costs(columns, settings.profile, logged.dt_s)


def base_distribution(columns: Mapping[str, np.ndarray], logged: ReplaySettings,
                      settings: ReplaySettings) -> FloatArray:
    """(N, 5) base distribution: ``probs_base`` as logged, or the softmax of the logged
    ``q_values`` when the temperature differs from the log's."""
    if settings.temperature == logged.temperature:
        return np.asarray(columns["probs_base"], dtype=np.float64)
    if not columns["q_values"].shape[1]:
        raise FieldError("temperature", "other than the log's re-derives probs_base from the "
                         "logged Q-values, but this log has none (its agent gave action "
                         "probabilities)")
    return softmax(columns["q_values"], settings.temperature)


def prepare(columns: Mapping[str, np.ndarray], logged: ReplaySettings,
            settings: ReplaySettings) -> tuple[FloatArray, StepCosts]:
    """The (N, 5) base distributions and the costs that re-shaping N steps needs."""
    return base_distribution(columns, logged, settings), step_costs(columns, logged, settings)


def reshape(base: FloatArray, costs: StepCosts, settings: ReplaySettings,
            delta: float | None = None) -> ShapeResult:
    """Shape every step in one batched call.

    Args:
        base: (N, 5) base distributions.
        costs: the steps' costs.
        settings: method, budget, temperature and filter.
        delta: KL budget overriding ``settings.delta`` (for sweeps).

    Returns:
        The :class:`scps.shaping.ShapeResult`, (N, 5) / (N,) arrays.
    """
    return shape(base, cost=costs.cost, violation=costs.violation, method=settings.method,
                 delta=settings.delta if delta is None else delta, beta=settings.beta,
                 filter=settings.filter)


def sweep(base: FloatArray, costs: StepCosts, settings: ReplaySettings,
          deltas: Sequence[float]) -> list[ShapeResult]:
    """:func:`reshape` once per KL budget.

    Raises:
        ScpsError: the method is not ``adaptive`` (the only one that uses the budget), no
            budget is given, or a budget is not a finite number > 0.
    """
    if settings.method != "adaptive":
        raise FieldError("deltas", f": a sweep varies the KL budget, which only method 'adaptive' "
                         f"uses (the replay method is {settings.method!r}; set {{method}} to "
                         "adaptive)",
                         refs=("method",))
    if not deltas:
        raise FieldError("deltas", ": no KL budget given")
    return [reshape(base, costs, settings, positive("deltas", d)) for d in deltas]


@dataclass(frozen=True)
class Replay:
    """One re-shaping of the selected steps of a log.

    Attributes:
        columns: log step columns of the N selected steps.
        logged: the settings the log was recorded with.
        settings: the replay's settings.
        costs: costs under ``settings.profile``.
        base: (N, 5) base distributions.
        result: the re-shaped decisions.
    """

    columns: dict[str, np.ndarray]
    logged: ReplaySettings
    settings: ReplaySettings
    costs: StepCosts
    base: FloatArray
    result: ShapeResult


def replay(columns: Mapping[str, np.ndarray], logged: ReplaySettings,
           settings: ReplaySettings) -> Replay:
    """Re-cost (if the profile changed) and re-shape the given steps.

    Args:
        columns: log step columns of N steps.
        logged: the log's settings (:func:`logged_settings`).
        settings: the replay's settings (:func:`override_settings`).
    """
    base, costs = prepare(columns, logged, settings)
    return Replay(dict(columns), logged, settings, costs, base, reshape(base, costs, settings))
