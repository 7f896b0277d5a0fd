"""Cost terms: one interface for the built-in norms and constraints and for your own.

A *term* is a vectorised function called as ``function(scene, context, **params)`` that returns
an (N, 5) array of violations >= 0, one row per scene of the :class:`~scps.scene.SceneBatch`
``scene`` and one column per meta-action (``scps.actions.ACTION_NAMES`` order). ``context`` is the
:class:`ActionContext` of the batch: what the core already predicts per action (next
speed and lane, whether the action changes lane, and the gaps and TTCs to the front and rear
neighbour of the lane the action is judged in). ``params`` are the term's keyword arguments.

A profile's *norms* are summed, weighted, into the norm cost phi_N; its *constraints* into the
hard-constraint violation (0 = permissible). The six built-in norms and the constraints are
registered here with :func:`register_builtin` and evaluated exactly like user terms; their
parameters are fields of the :class:`~scps.profiles.Profile` (e.g. ``SpeedNorm`` gets
``speed_limit_mps``).

A *stateful* term (a norm with memory, e.g. "no lane change within 2 s of the previous one") is a
:class:`StatefulTerm`: three vectorised functions over N rows, each row its own episode history::

    initial(n_rows, /, **params) -> state                         # at an episode's start
    cost(state, scene, context, dt_s, /, **params) -> (N, 5)      # like a stateless term
    update(state, scene, context, action, dt_s, /, **params) -> state  # after the executed action

A *state* is a dict of named numpy arrays (bool, integer or float, no NaN), each with one row per
episode (shape (N, ...)); it is explicit, deterministic and serialisable
(:class:`scps.history.EpisodeState` carries the states of a profile's stateful terms). ``update``
gets the scene and context the decision was taken in, the (N,) executed actions and the policy
period ``dt_s`` [s] (the time from this decision to the next; ``cost`` gets it too, to look
ahead), and returns the state the next decision is taken in; it must not modify its input.
Online, the supervisor keeps the state per episode and row; offline,
:func:`scps.history.evaluate_history` re-runs the logged history in logged order.

User terms (:class:`CustomTerm`) are named in a profile as ``module:function``. Importing them
runs code: a term is imported only from a profile the user passes (``load_profile(path)``, or a
``Profile`` built in Python), never from the profile text stored in a log.

Every term's output is checked on every call: an exception, a wrong shape, a non-numeric dtype,
NaN, an infinite or a negative value raises :class:`CostTermError` naming the term, its function
and the profile file.
"""

from __future__ import annotations

import importlib
import importlib.util
import json
import re
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from types import MappingProxyType
from typing import Any, Literal, Protocol

import numpy as np

from scps.actions import NUM_ACTIONS
from scps.errors import ScpsError
from scps.scene import BoolArray, FloatArray, IntArray, SceneBatch

TermKind = Literal["norm", "constraint"]
TERM_KINDS: tuple[TermKind, ...] = ("norm", "constraint")
#: a term name: a Python identifier (it becomes a column name, a JSON key and a Rerun path)
NAME_PATTERN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
#: ``module.path:function``
FUNCTION_PATTERN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*:"
                              r"[A-Za-z_][A-Za-z0-9_]*\Z")


#: ``function(scene, context, **params) -> (N, 5)`` violations >= 0
TermFunction = Callable[..., Any]
#: one stateful term's state: name -> (N, ...) array, row i = episode i
State = dict[str, np.ndarray]


@dataclass(frozen=True)
class StatefulTerm:
    """A term with memory, named in a profile like a function (``module:NAME``).

    Example::

        lane_change_cooldown = StatefulTerm(initial=_initial, cost=_cost, update=_update)

    Attributes:
        initial: ``initial(n_rows, /, **params) -> state``: the state of ``n_rows`` episodes at
            their start.
        cost: ``cost(state, scene, context, dt_s, /, **params) -> (N, 5)`` violations >= 0 of
            the N rows' scenes given their states (``dt_s``: the policy period [s]).
        update: ``update(state, scene, context, action, dt_s, /, **params) -> state``: the state
            after each row executed ``action[i]`` in ``scene[i]``, ``dt_s`` seconds later.
    """

    initial: Callable[..., Any]
    cost: Callable[..., Any]
    update: Callable[..., Any]


def as_stateful(value: Any) -> StatefulTerm | None:
    """``value`` as a :class:`StatefulTerm` (also any object, e.g. a class, with callable
    ``initial``, ``cost`` and ``update`` attributes), or None for a plain term function."""
    if isinstance(value, StatefulTerm):
        return value
    initial, cost, update = (getattr(value, name, None) for name in ("initial", "cost", "update"))
    if callable(initial) and callable(cost) and callable(update):
        return StatefulTerm(initial, cost, update)
    return None


class CostTermError(ScpsError):
    """A cost term that cannot be imported or returned a bad value; names term and profile."""


# ---------------------------------------------------------------------------- context
EgoSpeed = Literal["next", "conservative"]


class TermProfile(Protocol):
    """What the costs read of a behaviour profile (:class:`scps.profiles.Profile` is one).

    The built-in terms' parameters are further attributes, read by name
    (:attr:`BuiltinTerm.params`, :attr:`BuiltinTerm.option`).
    """

    @property
    def authors_rear_gap(self) -> bool:
        """The rear distance rules use the authors' gap (:func:`scps.costs.rear_gap_m`)."""

    @property
    def norm_weights(self) -> Mapping[str, float]:
        """Built-in norm name -> weight."""

    @property
    def constraint_weights(self) -> Mapping[str, float]:
        """Built-in constraint name -> weight."""

    @property
    def custom_constraints(self) -> tuple[CustomTerm, ...]:
        """The profile's own constraints, in file order."""

    @property
    def custom_norms(self) -> tuple[CustomTerm, ...]:
        """The profile's own norms, in file order."""


class TermStates(Protocol):
    """What the costs read of an episode state (:class:`scps.history.EpisodeState` is one)."""

    @property
    def dt_s(self) -> float:
        """The policy period [s]."""

    @property
    def terms(self) -> Mapping[str, State]:
        """Stateful term name -> its state."""


@dataclass(frozen=True)
class SideMetrics:
    """Gap and TTCs between the ego and one neighbour of each action's evaluation lane.

    Attributes:
        distance_m: (N, 5) x-distance to the neighbour [m], inf if none.
        gap_m: (N, 5) gap of the distance rules [m] (for the rear, as ``authors_rear_gap``
            says), inf if none.
        ttc_next_s: (N, 5) TTC [s] with the ego at its predicted next speed (true gap).
        ttc_conservative_s: (N, 5) TTC [s] with the ego at max(current, predicted next) speed.
    """

    distance_m: FloatArray
    gap_m: FloatArray
    ttc_next_s: FloatArray
    ttc_conservative_s: FloatArray

    def ttc_s(self, ego_speed: EgoSpeed) -> FloatArray:
        """The TTC for ``ego_speed`` ("next" or "conservative")."""
        return self.ttc_next_s if ego_speed == "next" else self.ttc_conservative_s


@dataclass(frozen=True)
class ActionContext:
    """Everything the costs read, per scene and action: the ``context`` of every term function.

    ``front`` / ``rear`` are measured in the lane each action is judged in: the ego's current
    lane for the actions that keep it, the target lane for the lane-changing ones. Terms share
    it, so every array in it is read-only (``scps.costs.action_context``): a term that writes
    into one fails with its name (``scps profiles check`` reports it), instead of changing the
    costs of the terms after it.

    Attributes:
        profile: the behaviour profile (its options shaped the context; terms get their
            thresholds as keyword ``params``).
        next_speed_mps: (N, 5) predicted next speed [m/s].
        next_lane: (N, 5) predicted next lane id.
        changes_lane: (N, 5) bool, next lane != the ego's target lane.
        eval_lane: (N, 5) lane the action is judged in (next lane if it changes lane, else the
            ego's current lane).
        front: metrics to the front neighbour of ``eval_lane``.
        rear: metrics to the rear neighbour of ``eval_lane``.
        vehicle_length_m: (N, 1) vehicle length L [m].
        lanes_count: (N, 1) number of lanes.
        ttc_front_s: (N,) TTC to the front neighbour in the ego's current lane, ego at its
            current speed (:func:`front_ttc_s`).
    """

    profile: TermProfile
    next_speed_mps: FloatArray
    next_lane: IntArray
    changes_lane: BoolArray
    eval_lane: IntArray
    front: SideMetrics
    rear: SideMetrics
    vehicle_length_m: FloatArray
    lanes_count: IntArray
    ttc_front_s: FloatArray

    def take(self, rows: IntArray) -> ActionContext:
        """The context of the scenes ``rows`` (an index array), as if computed on them alone
        (every field is per scene: selecting rows commutes with computing it)."""
        def pick(value: Any) -> Any:
            if isinstance(value, SideMetrics):
                return SideMetrics(*(pick(getattr(value, f.name)) for f in fields(value)))
            return value[rows] if isinstance(value, np.ndarray) else value

        return ActionContext(**{f.name: pick(getattr(self, f.name)) for f in fields(self)})



# ---------------------------------------------------------------------------- terms
@dataclass(frozen=True)
class CostTerm:
    """One weighted term of a profile, ready to call.

    Attributes:
        name: the term's name (a built-in's class-like name, or the profile's table name).
        kind: "norm" or "constraint".
        function: the callable.
        weight: its weight in the profile's sum (>= 0).
        params: keyword arguments passed on every call.
        spec: ``module:function`` of the callable (for messages and logs).
        source: the profile file (or "Profile"), for messages.
        builtin: the term is one of the registered built-ins.
        stateful: the three functions of a stateful term (``function`` is then its ``cost``);
            None for a stateless one.
    """

    name: str
    kind: TermKind
    function: TermFunction
    weight: float
    params: Mapping[str, Any]
    spec: str
    source: str = "Profile"
    builtin: bool = False
    stateful: StatefulTerm | None = None

    def label(self) -> str:
        """``<source>: <kind> '<name>' (<spec>)``, the prefix of every message about the term."""
        return f"{self.source}: {self.kind} '{self.name}' ({self.spec})"

    def _run(self, what: str, function: Callable[..., Any], *args: Any) -> Any:
        """``function(*args, **params)``, any exception reported as a CostTermError."""
        try:
            return function(*args, **self.params)
        except Exception as err:  # noqa: BLE001 - user code: report any failure by term
            raise CostTermError(f"{self.label()}: {what}raised {type(err).__name__}: {err}"
                                ) from err

    def __call__(self, scene: SceneBatch, context: ActionContext) -> FloatArray:
        """The checked (N, 5) float64 violations of ``scene`` (a stateless term).

        Raises:
            CostTermError: the function raised, or returned a bad value; the term is stateful.
        """
        if self.stateful is not None:
            raise CostTermError(f"{self.label()}: a stateful term needs each row's episode "
                                "state (scps.history: Supervisor.decide(..., state=...) online, "
                                "evaluate_history offline)")
        return checked_output(self, self._run("", self.function, scene, context), len(scene))

    def _functions(self) -> StatefulTerm:
        if self.stateful is None:
            raise CostTermError(f"{self.label()}: not a stateful term")
        return self.stateful

    def initial(self, n_rows: int) -> State:
        """The checked state of ``n_rows`` episodes at their start (a stateful term)."""
        value = self._run("initial() ", self._functions().initial, n_rows)
        return checked_state(self, value, n_rows, "initial()")

    def cost(self, state: State, scene: SceneBatch, context: ActionContext,
             dt_s: float) -> FloatArray:
        """The checked (N, 5) violations of ``scene`` in ``state`` (a stateful term)."""
        value = self._run("cost() ", self._functions().cost, state, scene, context, dt_s)
        return checked_output(self, value, len(scene))

    def update(self, state: State, scene: SceneBatch, context: ActionContext,
               action: np.ndarray, dt_s: float) -> State:
        """The checked state after the (N,) executed ``action`` (a stateful term)."""
        value = self._run("update() ", self._functions().update, state, scene, context,
                          action, dt_s)
        return checked_state(self, value, len(scene), "update()", like=state)


def checked_output(term: CostTerm, value: Any, n_scenes: int) -> FloatArray:
    """``value`` as an (N, 5) float64 array, or a :class:`CostTermError` saying what is wrong.

    Args:
        term: the term that returned ``value`` (for the message).
        value: what it returned.
        n_scenes: N.

    Returns:
        (N, 5) float64 (``value`` itself when it already is one).
    """
    expected = (n_scenes, NUM_ACTIONS)
    if not isinstance(value, np.ndarray):
        raise CostTermError(f"{term.label()}: returned {type(value).__name__}, expected a numpy "
                            f"array of shape {expected}")
    if value.shape != expected:
        raise CostTermError(f"{term.label()}: returned shape {value.shape}, expected {expected}")
    if value.dtype.kind not in "biuf":
        raise CostTermError(f"{term.label()}: returned dtype {value.dtype}, expected bool, "
                            "integer or float")
    out = np.asarray(value, dtype=np.float64)
    if not out.size or (out.min() >= 0 and out.max() < np.inf):  # NaN fails both
        return out
    good = out >= 0
    if not good.all():
        row, action = (int(i) for i in np.argwhere(~good)[0])
        problem = "NaN" if np.isnan(out[row, action]) else "a negative value"
        raise CostTermError(f"{term.label()}: returned {problem} ({float(out[row, action])!r} at scene "
                            f"{row}, action {action}); violations must be >= 0")
    if not np.isfinite(out).all():
        raise CostTermError(f"{term.label()}: returned inf; violations must be finite")
    return out


def checked_state(term: CostTerm, value: Any, n_rows: int, what: str,
                  like: Mapping[str, np.ndarray] | None = None) -> State:
    """``value`` as a state of ``n_rows`` rows (read-only copies), or a :class:`CostTermError`.

    A state is a dict of identifier -> (n_rows, ...) bool, integer or float array without NaN;
    ``like`` (the state ``update`` was given) fixes its names, trailing shapes and dtype kinds.
    """
    where = f"{term.label()}: {what} returned"
    if not isinstance(value, Mapping):
        raise CostTermError(f"{where} {type(value).__name__}, expected a dict of name -> numpy "
                            f"array with {n_rows} rows")
    if like is not None and sorted(value) != sorted(like):
        raise CostTermError(f"{where} a state named {sorted(value)}, expected the names "
                            f"{sorted(like)} of the state it was given")
    if not value:
        raise CostTermError(f"{where} an empty state; a stateful term keeps at least one array")
    out: State = {}
    for key, array in value.items():
        if not isinstance(key, str) or not NAME_PATTERN.match(key):
            raise CostTermError(f"{where} state name {key!r}; names must be Python identifiers")
        if not isinstance(array, np.ndarray) or array.dtype.kind not in "biuf":
            raise CostTermError(f"{where} state {key!r} of type "
                                f"{getattr(array, 'dtype', type(array).__name__)}, expected a "
                                "numpy array of bool, integer or float")
        if array.ndim == 0 or array.shape[0] != n_rows:
            raise CostTermError(f"{where} state {key!r} of shape {array.shape}, expected "
                                f"({n_rows}, ...): one row per episode")
        if like is not None and (array.shape[1:] != like[key].shape[1:]
                                 or array.dtype.kind != like[key].dtype.kind):
            raise CostTermError(f"{where} state {key!r} of shape {array.shape} and dtype "
                                f"{array.dtype}, expected rows like {like[key].shape[1:]} of "
                                f"dtype {like[key].dtype}")
        if array.dtype.kind == "f" and np.isnan(array).any():
            raise CostTermError(f"{where} NaN in state {key!r}; a state must be comparable")
        copy = np.array(array)
        copy.flags.writeable = False
        out[key] = copy
    return out


# ---------------------------------------------------------------------------- built-in registry
@dataclass(frozen=True)
class BuiltinTerm:
    """A registered built-in term.

    Attributes:
        name: e.g. "SpeedNorm".
        kind: "norm" or "constraint".
        function: the term function.
        params: the Profile fields passed to it as keyword arguments of the same name.
        option: a boolean Profile field that must be true for the term to be active ("" = always).
    """

    name: str
    kind: TermKind
    function: TermFunction
    params: tuple[str, ...] = ()
    option: str = ""

    @property
    def spec(self) -> str:
        """``module:function`` of the term function."""
        return f"{self.function.__module__}:{getattr(self.function, '__name__', '?')}"


#: name -> built-in term, in registration order (constraints and norms each keep their order)
BUILTIN_TERMS: dict[str, BuiltinTerm] = {}


def register_builtin(name: str, kind: TermKind, params: tuple[str, ...] = (),
                     option: str = "") -> Callable[[TermFunction], TermFunction]:
    """Decorator registering a built-in term function under ``name``."""

    def decorate(function: TermFunction) -> TermFunction:
        if name in BUILTIN_TERMS:
            raise ValueError(f"built-in term {name!r} registered twice")
        BUILTIN_TERMS[name] = BuiltinTerm(name, kind, function, params, option)
        return function

    return decorate


def builtin_names(kind: TermKind) -> tuple[str, ...]:
    """Names of the built-in terms of ``kind``, in registration order."""
    return tuple(name for name, term in BUILTIN_TERMS.items() if term.kind == kind)


# ---------------------------------------------------------------------------- user terms
ParamValue = str | int | float | bool | tuple[Any, ...]


def _frozen_param(value: Any, where: str) -> ParamValue:
    """A parameter value as stored: scalars as they are, lists as tuples (recursively)."""
    if isinstance(value, str | bool | int | float):
        return value
    if isinstance(value, list | tuple):
        return tuple(_frozen_param(item, where) for item in value)
    raise ScpsError(f"{where}: parameters must be strings, numbers, booleans or arrays of them "
                     f"(got {type(value).__name__})")


@dataclass(frozen=True)
class CustomTerm:
    """A user term named in a profile (``[norms.custom.NAME]`` / ``[constraints.custom.NAME]``).

    Equality and hashing compare the name, function, weight and params only, so the profile
    stored in a log equals the file it was recorded from.

    Attributes:
        name: the table name, a Python identifier not used by a built-in.
        function: ``module:function``; the module is imported with ``code_dir`` first on
            ``sys.path``.
        weight: >= 0, default 1.0.
        params: keyword arguments (strings, numbers, booleans, arrays as tuples).
        source: the profile file, for messages.
        code_dir: the folder searched first for the module (the profile file's folder).
        trusted: the user passed this profile, so its code may run. False for a profile read
            back from a log: evaluating it raises :class:`CostTermError` until the user passes
            the profile file.
    """

    name: str
    function: str
    weight: float = 1.0
    params: Mapping[str, Any] = field(default_factory=dict)
    source: str = field(default="Profile", compare=False)
    code_dir: str | None = field(default=None, compare=False)
    trusted: bool = field(default=True, compare=False)

    def __post_init__(self) -> None:
        where = f"{self.source}: custom term {self.name!r}"
        if not isinstance(self.name, str) or not NAME_PATTERN.match(self.name):
            raise ScpsError(f"{where}: a name must be a Python identifier")
        if not isinstance(self.function, str) or not FUNCTION_PATTERN.match(self.function):
            raise ScpsError(f"{where}: 'function' must be 'module:function' "
                             f"(got {self.function!r})")
        if not isinstance(self.params, Mapping):
            raise ScpsError(f"{where}: 'params' must be a table (got {self.params!r})")
        params = {}
        for key, value in self.params.items():
            if not isinstance(key, str) or not key.isidentifier():
                raise ScpsError(f"{where}: parameter name {key!r} is not a Python identifier")
            params[key] = _frozen_param(value, f"{where}: params.{key}")
        object.__setattr__(self, "params", MappingProxyType(params))

    def __hash__(self) -> int:
        return hash((self.name, self.function, self.weight, tuple(sorted(self.params.items()))))

    def params_json(self) -> str:
        """The params as a JSON object (keys sorted)."""
        return json.dumps(dict(self.params), sort_keys=True)


#: (function spec, code_dir) -> the imported callable (or StatefulTerm)
_IMPORTED: dict[tuple[str, str | None], Any] = {}


def _import_module(module_name: str, code_dir: str | None) -> Any:
    """Import ``module_name``, looking in ``code_dir`` first."""
    if code_dir is None:
        return importlib.import_module(module_name)
    path = Path(code_dir, *module_name.split("."))
    file = path / "__init__.py" if path.is_dir() else path.with_suffix(".py")
    loaded = sys.modules.get(module_name)
    if loaded is not None and file.is_file():
        if Path(getattr(loaded, "__file__", "") or "").resolve() != file.resolve():
            raise ImportError(f"a different module {module_name!r} is already imported "
                              f"from {getattr(loaded, '__file__', '?')}")
        return loaded
    sys.path.insert(0, code_dir)
    try:
        return importlib.import_module(module_name)
    finally:
        sys.path.remove(code_dir)


def load_custom(term: CustomTerm, kind: TermKind) -> CostTerm:
    """Import a user term's function (runs the module's code) and make it a :class:`CostTerm`.

    Raises:
        CostTermError: the profile came from a log (not trusted), the module or the function
            is missing, or the module raised while importing.
    """
    spec = f"{term.source}: {kind} '{term.name}' ({term.function})"
    if not term.trusted:
        raise CostTermError(f"{spec}: custom terms of a logged profile are code and never run "
                            "from the log; pass the profile file (--profile FILE) to run them")
    key = (term.function, term.code_dir)
    if key not in _IMPORTED:
        module_name, function_name = term.function.split(":")
        try:
            module = _import_module(module_name, term.code_dir)
        except Exception as err:  # noqa: BLE001 - user code: report any failure by term
            where = f" (searched {term.code_dir} and sys.path)" if term.code_dir else ""
            raise CostTermError(f"{spec}: cannot import module {module_name!r}{where}: "
                                f"{type(err).__name__}: {err}") from None
        function = getattr(module, function_name, None)
        if not callable(function) and as_stateful(function) is None:
            raise CostTermError(f"{spec}: module {module_name!r} ({module.__file__}) has no "
                                f"function {function_name!r}")
        _IMPORTED[key] = function
    loaded = _IMPORTED[key]
    stateful = as_stateful(loaded)
    return CostTerm(term.name, kind, loaded if stateful is None else stateful.cost, term.weight,
                    term.params, term.function, term.source, stateful=stateful)
