"""Behaviour profiles: the thresholds, weights and options of the constraints and norms.

A profile is a TOML file (schema below; the shipped ones are ``scps/data/profiles/cautious.toml``
and ``scps/data/profiles/efficient.toml``, the paper's Table 1). Every key is checked strictly: an unknown
key at any level, a missing required key, a wrong type (a boolean is not a number), a negative,
NaN or infinite number, weights whose sum overflows a float (every reachable cost must be
finite), a minimum TTC <= 0 or an unknown lane preference raises
:class:`ProfileError` with one message naming the file, the key and the bad value.

Schema (``*`` = required; all numbers are floats or integers)::

    name* = "cautious"                 # str, non-empty
    description = "..."                # str, default ""
    [norms]
    speed_limit_mps* = 25.0            # SpeedNorm: next speed above this violates, >= 0
    following_distance_m* = 15.0       # (LaneChange)TailgatingNorm: gap below this violates, >= 0
    min_ttc_s* = 3.0                   # (LaneChange)BrakingNorm: TTC below this violates, > 0
    lane_preference* = "right"         # LaneKeepingNorm: "right" | "left" | "none"
    [norms.weights]                    # one per norm name, >= 0, default 1.0
    SpeedNorm = 1.0                    # ... TailgatingNorm, BrakingNorm, LaneChangeTailgatingNorm,
                                       #     LaneChangeBrakingNorm, LaneKeepingNorm
    [constraints]
    collision_ttc_s = 1.0              # both TTC constraints: TTC below this violates, > 0
    [constraints.weights]              # one per constraint name, >= 0, default 1.0
    CollisionConstraint = 1.0          # ... LaneChangeCollisionConstraint, SafetyEnvelope-
                                       #     Constraint, LaneChangeSafetyEnvelopeConstraint
    [options]
    authors_rear_gap = false           # rear distance rules: |x_rear - x_ego - L| (authors' code;
                                       #     TTCs keep the true gap)
    envelope_constraints = false       # add the authors' two one-car-length constraints
    [norms.custom.KeepOffLeftLane]     # your own norm (any identifier not used by a built-in)
    function* = "my_norms:keep_off_left"   # module:function (see scps.terms)
    weight = 1.0                       # >= 0
    params = { margin_m = 2.0 }        # keyword arguments: strings, numbers, booleans, arrays
    [constraints.custom.MinGap]        # your own constraint, same keys
    function* = "my_norms:min_gap"

One threshold, ``collision_ttc_s``, serves both TTC constraints (the paper uses 1 s for both).

**A profile with custom terms is code.** :func:`load_profile` on a file imports every custom
term's module (from the file's folder first, then ``sys.path``), which runs it; load only
profiles you would run as a script. A profile read back from a log (:func:`parse_profile`
without ``code_dir``) keeps its custom terms as names only and never imports them.

"""

from __future__ import annotations

import math
import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, Literal

from scps.costs import CONSTRAINT_NAMES, NORM_NAMES, profile_terms
from scps.errors import ScpsError, read_small_file
from scps.resources import shipped_path
from scps.terms import BUILTIN_TERMS, CustomTerm

#: where the shipped profiles live
PROFILES_DIR = shipped_path("scps", "data", "profiles")
#: where the shipped example profiles live (found by bare file name, e.g. ``keep_right.toml``)
EXAMPLES_DIR = shipped_path("scps", "examples")
LANE_PREFERENCES: tuple[str, ...] = ("right", "left", "none")

Kind = Literal["str", "number", "bool", "preference"]
Bound = Literal["", ">=0", ">0"]


class ProfileError(ScpsError):
    """An invalid profile; the message names the file, the key and the bad value.

    Attributes:
        source: the file (or "Profile" for a directly constructed one).
        key: dotted TOML key (or Profile field), "" for file-level problems.
        value: the offending value (None when missing or not applicable).
    """

    def __init__(self, source: str, key: str, problem: str, value: Any = None,
                 show_value: bool = True) -> None:
        self.source, self.key, self.value = source, key, value
        where = f"{source}: key '{key}'" if key else source
        shown = f" (got {_short_repr(value)})" if show_value else ""
        super().__init__(f"{where}: {problem}{shown}")


def _short_repr(value: Any, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


# ---------------------------------------------------------------------------- leaf checks
@dataclass(frozen=True)
class _Leaf:
    """One scalar key: the Profile field it fills (``attr`` or ``attr[item]``) and its checks."""

    attr: str
    kind: Kind
    required: bool = False
    bound: Bound = ""
    item: str | None = None


def _check_number(value: Any, bound: Bound, key: str, source: str) -> float:
    """A finite int or float (not a bool) within ``bound``, as a float."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ProfileError(source, key, "expected a number", value)
    number = float(value)
    if not math.isfinite(number):
        raise ProfileError(source, key, "must be finite", value)
    if bound == ">=0" and number < 0:
        raise ProfileError(source, key, "must be >= 0", value)
    if bound == ">0" and number <= 0:
        raise ProfileError(source, key, "must be > 0", value)
    return number


def _check_leaf(leaf: _Leaf, value: Any, key: str, source: str) -> Any:
    """Validate one scalar value; returns it normalised (numbers as float)."""
    if leaf.kind == "number":
        return _check_number(value, leaf.bound, key, source)
    if leaf.kind == "bool":
        if not isinstance(value, bool):
            raise ProfileError(source, key, "expected true or false", value)
        return value
    if not isinstance(value, str):
        raise ProfileError(source, key, "expected a string", value)
    if leaf.kind == "preference" and value not in LANE_PREFERENCES:
        raise ProfileError(source, key, f"must be one of {list(LANE_PREFERENCES)}", value)
    if leaf.required and not value.strip():
        raise ProfileError(source, key, "must not be empty", value)
    return value


@dataclass(frozen=True)
class _Custom:
    """A ``custom`` table: name -> {function, weight, params}, filling ``attr`` (a tuple)."""

    attr: str


CUSTOM_KEYS: tuple[str, ...] = ("function", "weight", "params")

Schema = dict[str, "_Leaf | _Custom | Schema"]


def _weights_schema(attr: str, names: tuple[str, ...]) -> Schema:
    """A table of one >= 0 weight per name, filling ``attr[name]``."""
    return {name: _Leaf(attr, "number", bound=">=0", item=name) for name in names}


@dataclass(frozen=True)
class Threshold:
    """One threshold of the built-in terms: a :class:`Profile` field, the TOML key of the same
    name in its table, and the keyword parameter of the built-ins that use it.

    Attributes:
        name: field, key and parameter name (its unit in the name).
        table: ``norms`` or ``constraints``.
        kind: ``number`` or ``preference`` (one of LANE_PREFERENCES).
        bound: ``>=0`` or ``>0`` for a number.
        required: the TOML file must give it (else the Profile field's default).
        column: its column header in ``scps profiles``.
    """

    name: str
    table: str
    kind: Kind
    bound: Bound
    required: bool
    column: str

    def users(self) -> tuple[str, ...]:
        """The built-in terms it is a parameter of, in registration order."""
        return tuple(term.name for term in BUILTIN_TERMS.values() if self.name in term.params)


#: every threshold, in TOML order: the one table the schema, ``scps profiles`` and the checks
#: of the Profile fields and of the built-in terms' parameters (tests/test_profiles.py) use
THRESHOLDS: tuple[Threshold, ...] = (
    Threshold("speed_limit_mps", "norms", "number", ">=0", True, "speed m/s"),
    Threshold("following_distance_m", "norms", "number", ">=0", True, "follow m"),
    Threshold("min_ttc_s", "norms", "number", ">0", True, "min TTC s"),
    Threshold("lane_preference", "norms", "preference", "", True, "lanes"),
    Threshold("collision_ttc_s", "constraints", "number", ">0", False, "hard TTC s"),
)


def _thresholds_schema(table: str) -> Schema:
    """The threshold keys of one TOML table."""
    return {t.name: _Leaf(t.name, t.kind, t.required, t.bound) for t in THRESHOLDS
            if t.table == table}


#: the TOML layout: tables are dicts, keys are _Leaf
SCHEMA: Schema = {
    "name": _Leaf("name", "str", required=True),
    "description": _Leaf("description", "str"),
    "norms": {
        **_thresholds_schema("norms"),
        "weights": _weights_schema("norm_weights", NORM_NAMES),
        "custom": _Custom("custom_norms"),
    },
    "constraints": {
        **_thresholds_schema("constraints"),
        "weights": _weights_schema("constraint_weights", CONSTRAINT_NAMES),
        "custom": _Custom("custom_constraints"),
    },
    "options": {
        "authors_rear_gap": _Leaf("authors_rear_gap", "bool"),
        "envelope_constraints": _Leaf("envelope_constraints", "bool"),
    },
}


def _leaves(schema: Schema, prefix: str = "") -> list[tuple[str, _Leaf]]:
    """(dotted key, leaf) of every scalar key, in schema order."""
    out: list[tuple[str, _Leaf]] = []
    for key, spec in schema.items():
        if isinstance(spec, _Leaf):
            out.append((prefix + key, spec))
        elif isinstance(spec, dict):
            out.extend(_leaves(spec, f"{prefix}{key}."))
    return out


def _custom_term(table: Any, key: str, source: str, code_dir: str | None) -> CustomTerm:
    """One ``[norms.custom.NAME]`` table as a :class:`CustomTerm`."""
    name = key.rsplit(".", 1)[1]
    if not isinstance(table, dict):
        raise ProfileError(source, key, "expected a table with 'function' (and optional "
                           "'weight', 'params')", table)
    unknown = [k for k in table if k not in CUSTOM_KEYS]
    if unknown:
        raise ProfileError(source, f"{key}.{unknown[0]}",
                           f"unknown key (allowed here: {list(CUSTOM_KEYS)})", table[unknown[0]])
    if "function" not in table:
        raise ProfileError(source, f"{key}.function", "required key is missing", show_value=False)
    weight = _check_number(table.get("weight", 1.0), ">=0", f"{key}.weight", source)
    try:
        return CustomTerm(name, table["function"], weight, table.get("params", {}), source=source,
                          code_dir=code_dir, trusted=code_dir is not None)
    except ValueError as err:
        raise ProfileError(source, key, str(err).split(": ", 2)[-1], show_value=False) from None


def _check_custom(terms: Any, attr: str, taken: set[str], source: str) -> tuple[CustomTerm, ...]:
    """A tuple of CustomTerm with new, unique names and valid weights."""
    if not isinstance(terms, tuple | list) or not all(isinstance(t, CustomTerm) for t in terms):
        raise ProfileError(source, attr, "expected a tuple of scps.terms.CustomTerm", terms)
    for term in terms:
        if term.name in taken:
            raise ProfileError(source, f"{attr}.{term.name}", "name already used by another "
                               "term (built-in or custom)", term.name)
        taken.add(term.name)
        _check_number(term.weight, ">=0", f"{attr}.{term.name}.weight", source)
    return tuple(terms)


# ---------------------------------------------------------------------------- the profile
def _full_weights(weights: Mapping[str, float], names: tuple[str, ...], attr: str,
                  source: str) -> MappingProxyType[str, float]:
    """Validate a partial name -> weight mapping and fill the missing names with 1.0."""
    if not isinstance(weights, Mapping):
        raise ProfileError(source, attr, "expected a mapping of name -> weight", weights)
    unknown = [name for name in weights if name not in names]
    if unknown:
        raise ProfileError(source, f"{attr}.{unknown[0]}", f"unknown name (known: {list(names)})",
                           weights[unknown[0]])
    full = {name: _check_number(weights.get(name, 1.0), ">=0", f"{attr}.{name}", source)
            for name in names}
    return MappingProxyType(full)


@dataclass(frozen=True, kw_only=True)
class Profile:
    """A behaviour profile (validated on construction; raises :class:`ProfileError`).

    Attributes:
        name: short name, e.g. "cautious".
        description: one-line description.
        speed_limit_mps: SpeedNorm threshold [m/s].
        following_distance_m: TailgatingNorm / LaneChangeTailgatingNorm threshold [m].
        min_ttc_s: BrakingNorm / LaneChangeBrakingNorm threshold [s], > 0.
        lane_preference: "right", "left" or "none" (LaneKeepingNorm).
        collision_ttc_s: threshold of both TTC constraints [s], > 0.
        norm_weights: norm name -> weight (read-only, every name of NORM_NAMES; default 1.0).
        constraint_weights: constraint name -> weight (every name of CONSTRAINT_NAMES).
        authors_rear_gap: the rear distance rules (lane-change tailgating, rear safety envelope)
            use the authors' |x_rear - x_ego - L| (= true gap + 2 L); TTCs keep the true gap.
        envelope_constraints: also enforce the authors' one-car-length envelope constraints.
        custom_norms: your own norms (:class:`~scps.terms.CustomTerm`), summed after the
            built-ins in this order.
        custom_constraints: your own constraints, likewise.
    """

    name: str
    description: str = ""
    speed_limit_mps: float
    following_distance_m: float
    min_ttc_s: float
    lane_preference: str
    collision_ttc_s: float = 1.0
    norm_weights: Mapping[str, float] = field(default_factory=dict)
    constraint_weights: Mapping[str, float] = field(default_factory=dict)
    authors_rear_gap: bool = False
    envelope_constraints: bool = False
    custom_norms: tuple[CustomTerm, ...] = ()
    custom_constraints: tuple[CustomTerm, ...] = ()

    def __post_init__(self) -> None:
        source = "Profile"
        for _, leaf in _leaves(SCHEMA):
            if leaf.item is None:
                value = _check_leaf(leaf, getattr(self, leaf.attr), leaf.attr, source)
                object.__setattr__(self, leaf.attr, value)
        object.__setattr__(self, "norm_weights", _full_weights(
            self.norm_weights, NORM_NAMES, "norm_weights", source))
        object.__setattr__(self, "constraint_weights", _full_weights(
            self.constraint_weights, CONSTRAINT_NAMES, "constraint_weights", source))
        taken = set(NORM_NAMES + CONSTRAINT_NAMES)
        for attr in ("custom_norms", "custom_constraints"):
            object.__setattr__(self, attr, _check_custom(getattr(self, attr), attr, taken, source))
        for attr in ("norm_weights", "constraint_weights"):
            _check_reachable_sum(getattr(self, attr), attr, source, self)

    def __hash__(self) -> int:
        return hash(tuple(
            tuple(sorted(value.items())) if isinstance(value, Mapping) else value
            for value in (getattr(self, name) for name in self.__dataclass_fields__)
        ))


def _check_reachable_sum(weights: Mapping[str, float], attr: str, source: str,
                         profile: Profile | None = None) -> None:
    """Every reachable cost (a 0/1 vector of the terms times the weights, summed in any
    order) must be finite: the weights' exact sum, with a margin for rounding, must be
    (custom terms' weights of ``profile`` included)."""
    custom = () if profile is None else (
        profile.custom_norms if attr == "norm_weights" else profile.custom_constraints)
    try:
        total = math.fsum([*weights.values(), *(term.weight for term in custom)])
    except OverflowError:
        total = math.inf
    if not math.isfinite(total * (1 + 1e-12)):
        raise ProfileError(source, attr, "weights too large: an action violating every term "
                           "would cost more than a float holds", dict(weights))


# ---------------------------------------------------------------------------- parsing
def _walk(table: Mapping[str, Any], schema: Schema, prefix: str, source: str,
          found: dict[str, Any], code_dir: str | None) -> None:
    """Check every key of ``table`` against ``schema``; collect dotted key -> value in ``found``
    (a ``custom`` table's attr -> tuple of CustomTerm)."""
    for key, value in table.items():
        path = prefix + key
        spec = schema.get(key)
        if spec is None:
            raise ProfileError(source, path, f"unknown key (allowed here: {list(schema)})", value)
        if isinstance(spec, _Leaf):
            found[path] = _check_leaf(spec, value, path, source)
        elif isinstance(spec, _Custom) and isinstance(value, dict):
            found[spec.attr] = tuple(_custom_term(term, f"{path}.{name}", source, code_dir)
                                     for name, term in value.items())
        elif isinstance(value, dict) and isinstance(spec, dict):
            _walk(value, spec, path + ".", source, found, code_dir)
        else:
            raise ProfileError(source, path, "expected a table", value)


def parse_profile(text: str, source: str = "<profile>", code_dir: str | None = None) -> Profile:
    """Parse and validate the TOML text of a profile (imports nothing).

    Args:
        text: TOML document.
        source: file name used in error messages.
        code_dir: the folder of the profile file when the user passed it: its custom terms may
            then be imported (from this folder first). None (e.g. a profile stored in a log):
            custom terms are kept by name and refuse to run.

    Returns:
        The :class:`Profile`.

    Raises:
        ProfileError: invalid TOML, or a key/value that breaks the schema.
    """
    try:
        document = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ProfileError(source, "", f"invalid TOML: {err}", show_value=False) from None
    except RecursionError:
        raise ProfileError(source, "", "nested too deeply", show_value=False) from None
    found: dict[str, Any] = {}
    try:
        _walk(document, SCHEMA, "", source, found, code_dir)
    except RecursionError:  # the value shown in an error message nests too deeply to print
        raise ProfileError(source, "", "nested too deeply", show_value=False) from None
    kwargs: dict[str, Any] = {"norm_weights": {}, "constraint_weights": {}}
    for attr in ("custom_norms", "custom_constraints"):
        kwargs[attr] = found.get(attr, ())
    for path, leaf in _leaves(SCHEMA):
        if path not in found:
            if leaf.required:
                raise ProfileError(source, path, "required key is missing", show_value=False)
        elif leaf.item is None:
            kwargs[leaf.attr] = found[path]
        else:
            kwargs[leaf.attr][leaf.item] = found[path]
    taken = set(NORM_NAMES + CONSTRAINT_NAMES)
    for attr, key in (("custom_norms", "norms.custom"), ("custom_constraints", "constraints.custom")):
        _check_custom(kwargs[attr], key, taken, source)
    for attr, key in (("norm_weights", "norms.weights"),
                      ("constraint_weights", "constraints.weights")):
        _check_reachable_sum(kwargs[attr], key, source)
    return Profile(**kwargs)


def profile_file(name_or_path: str | os.PathLike[str]) -> Path:
    """A shipped profile's file, or the given path; a bare file name that is not in the working
    folder but is a shipped example's (``keep_right.toml``) is that example."""
    text = os.fspath(name_or_path)
    if not isinstance(name_or_path, str) or "/" in text or os.sep in text:
        return Path(text)
    if text.endswith(".toml"):
        example = EXAMPLES_DIR / text
        return example if not Path(text).exists() and example.is_file() else Path(text)
    if text not in shipped_profiles():
        raise ProfileError(str(PROFILES_DIR), "", f"unknown profile {text!r}: shipped profiles "
                           f"are {shipped_profiles()}, or give the path of a .toml file",
                           show_value=False)
    return PROFILES_DIR / f"{text}.toml"


def load_profile(name_or_path: str | os.PathLike[str]) -> Profile:
    """Load a shipped profile by name ("cautious", "efficient") or a profile file by path.

    A file with custom terms is code: their modules are imported here (the file's folder first,
    then ``sys.path``), so a missing module or function fails now, naming the term.

    Args:
        name_or_path: a name from :func:`shipped_profiles`, or a path (anything with a "/" or a
            ".toml" suffix, or a ``PathLike``). A bare ``NAME.toml`` that is not in the working
            folder names the shipped example ``scps/examples/NAME.toml`` if there is one.

    Returns:
        The validated :class:`Profile`.

    Raises:
        ProfileError: unknown name, unreadable file or invalid profile.
        CostTermError: a custom term's module or function cannot be imported.
    """
    path = profile_file(name_or_path)
    try:
        text = read_small_file(path, "profile").decode("utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise ProfileError(str(path), "", f"cannot read profile: {err}", show_value=False) from None
    profile = parse_profile(text, source=str(path), code_dir=str(path.resolve().parent))
    profile_terms(profile)  # import the custom terms now
    return profile


def shipped_profiles() -> list[str]:
    """Names of the profiles shipped in ``scps/data/profiles/``, sorted."""
    return sorted(path.stem for path in PROFILES_DIR.glob("*.toml"))


# ---------------------------------------------------------------------------- writing
def _toml_string(text: str) -> str:
    """A TOML basic string (quotes, backslashes and control characters escaped)."""
    out = []
    for char in text:
        if char in '"\\':
            out.append("\\" + char)
        elif ord(char) < 0x20 or ord(char) == 0x7F:
            out.append(f"\\u{ord(char):04x}")
        else:
            out.append(char)
    return '"' + "".join(out) + '"'


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return _toml_string(value)
    return repr(float(value))


def _toml_param(value: Any) -> str:
    """A parameter value: integers stay integers, tuples become arrays."""
    if isinstance(value, tuple):
        return "[" + ", ".join(_toml_param(item) for item in value) + "]"
    if isinstance(value, int) and not isinstance(value, bool):
        return str(value)
    return _toml_value(value)


def _emit_custom(terms: tuple[CustomTerm, ...], header: str, lines: list[str]) -> None:
    """Append one ``[header.NAME]`` table per custom term."""
    for term in terms:
        lines.extend(["", f"[{header}.{term.name}]", f"function = {_toml_string(term.function)}",
                      f"weight = {_toml_value(term.weight)}"])
        if term.params:
            pairs = ", ".join(f"{k} = {_toml_param(v)}" for k, v in term.params.items())
            lines.append(f"params = {{ {pairs} }}")


def _leaf_value(profile: Profile, leaf: _Leaf) -> Any:
    value = getattr(profile, leaf.attr)
    return value if leaf.item is None else value[leaf.item]


def _emit(profile: Profile, schema: Schema, header: str, lines: list[str]) -> None:
    """Append ``[header]`` (if any), its keys, then its sub-tables."""
    if header:
        lines.extend(["", f"[{header}]"])
    for key, spec in schema.items():
        if isinstance(spec, _Leaf):
            lines.append(f"{key} = {_toml_value(_leaf_value(profile, spec))}")
    for key, spec in schema.items():
        sub = f"{header}.{key}" if header else key
        if isinstance(spec, _Custom):
            _emit_custom(getattr(profile, spec.attr), sub, lines)
        elif isinstance(spec, dict):
            _emit(profile, spec, sub, lines)


def profile_to_toml(profile: Profile) -> str:
    """The profile as a complete TOML document; ``parse_profile(profile_to_toml(p)) == p``.

    A profile without custom terms gives the same text as before custom terms existed."""
    lines: list[str] = []
    _emit(profile, SCHEMA, "", lines)
    return "\n".join(lines) + "\n"
