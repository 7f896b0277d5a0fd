"""The ``scps.run`` metadata record of a log: one typed value, one writer, one reader.

Every SCPS log carries one metadata record (docs/log-format.md, "Metadata record `scps.run`"):
string keys, string values. :class:`RunMetadata` is its typed form. :func:`write` turns it into
the record, with ``schema_version`` and ``metadata_sha256``, the sha256 of every other key and
value (:func:`digest`); :func:`parse` turns a record read from a file back into it and checks it
like user input: the digest, every value's type and range, and every fact the record states
twice (the ``config`` JSON against the top-level keys, ``profile`` against ``profile_toml``,
``terms`` against the profile, a named ``env`` against its configuration). A bad record raises
one :class:`~record.logs.logfile.LogError` naming the file and the key; nothing downstream
reads a raw key.

:func:`upgrade` is the one place where logs of earlier writers are brought to the current
layout (they lack the digest, ``terms``, ``agent``, ...); readers never test for a key.

Adding a key is one line: a field at the end of :class:`RunMetadata` with a default (so every
writer keeps working) and its :func:`key` (codec and, for logs written before it existed, the
text :func:`upgrade` gives them), e.g.::

    fingerprint: dict[str, Any] = field(default_factory=dict, metadata=key(JSON_OBJECT, since="{}"))

:func:`write` writes it, :func:`parse` reads and types it, and docs/log-format.md documents it.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Generic, TypeVar

from record.logs import schema
from record.logs.logfile import LogError
from record.runner.config import ConfigKey, RunConfig, Task
from record.sim.envs import NAMED_ENVS, check_env_config
from scps.costs import describe_terms
from scps.errors import ScpsError
from scps.profiles import Profile, parse_profile, profile_to_toml
from scps.shaping import METHODS

T = TypeVar("T")

#: the key of the digest of every other key and value
DIGEST_KEY = "metadata_sha256"
#: the episode seed scheme every log states (``record.runner.config.episode_seed``)
SEED_SCHEME = "(base_seed * 10 + experiment) * 1000 + episode"
#: the agents a log can name (``record.agents.policy``: zip algorithms, then a policy function)
AGENTS = ("DQN", "QR-DQN", "PPO", "A2C", "MaskablePPO", "function")
#: the ``config`` of a log written by ``record.runner.wrappers.LogRecorder`` names no env file
LIVE_ENV = "live"
#: the longest metadata value read (a profile or env config is a few kB)
MAX_VALUE_CHARS = 1 << 20


class _BadValueError(ValueError):
    """A metadata value that cannot be used (the message is the problem, without the key)."""


# ----------------------------------------------------------------------------- codecs
@dataclass(frozen=True)
class Codec(Generic[T]):
    """How one key's value is written and read back (``decode`` raises :class:`_BadValueError`)."""

    encode: Callable[[T], str]
    decode: Callable[[str], T]


def _json(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise _BadValueError(f"is not valid JSON ({err})") from None
    except RecursionError:
        raise _BadValueError("is nested too deeply") from None


def _json_object(text: str) -> dict[str, Any]:
    value = _json(text)
    if not isinstance(value, dict):
        raise _BadValueError(f"must be a JSON object, got {type(value).__name__}")
    return value


def _json_list(text: str) -> list[Any]:
    value = _json(text)
    if not isinstance(value, list):
        raise _BadValueError(f"must be a JSON list, got {type(value).__name__}")
    return value


def _text(text: str) -> str:
    return text


def _integer(text: str) -> int:
    if not re.fullmatch(r"-?[0-9]{1,19}", text):
        raise _BadValueError(f"must be an integer, got {text[:40]!r}")
    return int(text)


def _sha256(text: str) -> str:
    if text and not re.fullmatch(r"[0-9a-f]{64}", text):
        raise _BadValueError(f"must be 64 lowercase hex digits or empty, got {text[:80]!r}")
    return text


def _agent(text: str) -> str:
    if text not in AGENTS:
        raise _BadValueError(f"must be one of {', '.join(AGENTS)}, got {text[:40]!r}")
    return text


def _string_map(text: str) -> dict[str, str]:
    value = _json_object(text)
    if not all(isinstance(v, str) for v in value.values()):
        raise _BadValueError("must map names to strings")
    return value


def _env_config(text: str) -> dict[str, Any]:
    config = _json_object(text)
    try:
        check_env_config(config, source="env_config", full=False)
    except ScpsError as err:
        raise _BadValueError(f"is not a usable environment ({err})") from None
    if "policy_frequency" not in config:
        raise _BadValueError("lacks policy_frequency")
    return config


_CONFIG_TYPES: dict[str, tuple[type, ...]] = {
    "env": (str,), "method": (str,), "profile": (str,), "delta": (int, float),
    "beta": (int, float), "filter": (bool,), "model": (str,), "episodes": (int,),
    "base_seed": (int,), "temperature": (int, float), "sample": (bool,), "policy": (str,),
    "policy_output": (str,)}


def _config(text: str) -> RunConfig:
    """A :class:`RunConfig` from its JSON, every field typed and validated."""
    fields = _json_object(text)
    unknown = sorted(set(fields) - set(_CONFIG_TYPES))
    if unknown:
        raise _BadValueError(f"has unknown field(s) {', '.join(map(repr, unknown))}")
    for name, value in fields.items():
        kinds = _CONFIG_TYPES[name]
        if not isinstance(value, kinds) or (bool not in kinds and isinstance(value, bool)):
            raise _BadValueError(f"field {name!r} must be {' or '.join(k.__name__ for k in kinds)}, "
                       f"got {value!r:.60}")
    if "model" in fields:
        fields["model"] = Path(fields["model"])
    config = RunConfig(**fields)
    try:
        config.validate()
    except ScpsError as err:
        raise _BadValueError(f"is not a valid configuration ({err})") from None
    return config


@functools.lru_cache(maxsize=64)
def _profile(text: str) -> Profile:
    """The profile of a ``profile_toml`` (parsed once per distinct text: logs share profiles)."""
    try:
        return parse_profile(text, source="profile_toml")
    except ScpsError as err:
        raise _BadValueError(f"is not a valid profile ({err})") from None


TEXT: Codec[str] = Codec(str, _text)
INTEGER: Codec[int] = Codec(str, _integer)
SHA256: Codec[str] = Codec(str, _sha256)
AGENT: Codec[str] = Codec(str, _agent)
STRING_MAP: Codec[dict[str, str]] = Codec(lambda v: json.dumps(v, sort_keys=True), _string_map)
JSON_LIST: Codec[list[Any]] = Codec(json.dumps, _json_list)
JSON_OBJECT: Codec[dict[str, Any]] = Codec(lambda v: json.dumps(v, sort_keys=True), _json_object)
ENV_CONFIG: Codec[dict[str, Any]] = Codec(
    lambda v: json.dumps(v, sort_keys=True, default=str), _env_config)
CONFIG: Codec[RunConfig] = Codec(lambda c: c.to_json(), _config)
PROFILE: Codec[Profile] = Codec(profile_to_toml, _profile)


def key(codec: Codec[Any], *, name: str | None = None, since: str | None = None) -> dict[str, Any]:
    """The ``field(metadata=...)`` of a :class:`RunMetadata` field.

    Args:
        codec: how the value is written and read.
        name: the record's key, if not the field's name.
        since: the text :func:`upgrade` gives a log written before the key existed (None: every
            log has it).
    """
    return {"codec": codec, "key": name, "since": since}


# ----------------------------------------------------------------------------- the record
@dataclass(frozen=True)
class RunMetadata:
    """What one log records about its run (docs/log-format.md documents each key).

    Attributes:
        config: the recording configuration (``method``, ``filter``, ``delta``, ``beta``,
            ``base_seed``, ``episodes``, ``temperature``, ``action_selection`` are written from
            it and checked against it).
        profile: the profile the costs were computed under (``profile_toml``; ``profile`` is its
            name).
        terms: every active cost term (:func:`scps.costs.describe_terms` of ``profile``).
        env: the environment's short name.
        env_config: the highway-env configuration (overrides, or a live env's full config).
        model_path, model_sha256: the agent's file (or policy function) and its sha256.
        agent: the agent's algorithm (:data:`AGENTS`).
        experiment: the experiment index.
        package_versions: package -> version of the recording's environment.
        git_commit: the project's commit (``+dirty`` when modified).
        numerics: the recording process's numeric fingerprint (:func:`scps.numerics.fingerprint`;
            empty for a log written before it existed).
    """

    config: RunConfig = field(metadata=key(CONFIG))
    profile: Profile = field(metadata=key(PROFILE, name="profile_toml"))
    terms: list[dict[str, Any]] = field(metadata=key(JSON_LIST, since="terms"))
    env: str = field(metadata=key(TEXT))
    env_config: dict[str, Any] = field(metadata=key(ENV_CONFIG))
    model_path: str = field(metadata=key(TEXT))
    model_sha256: str = field(metadata=key(SHA256))
    agent: str = field(metadata=key(AGENT, since="DQN"))
    experiment: int = field(metadata=key(INTEGER))
    package_versions: dict[str, str] = field(metadata=key(STRING_MAP))
    git_commit: str = field(metadata=key(TEXT))
    numerics: dict[str, str] = field(default_factory=dict, metadata=key(STRING_MAP, since="{}"))

    @property
    def method(self) -> str:
        return self.config.method

    @property
    def sample(self) -> bool:
        """The executed action was drawn (``action_selection = sample``), not the arg-max."""
        return self.config.sample

    @property
    def dt_s(self) -> float:
        """The policy period [s]: 1 / ``policy_frequency``."""
        return policy_period_s(self.env_config)

    @property
    def key(self) -> ConfigKey:
        """The configuration's typed identity by names (``record.runner.config.ConfigKey``)."""
        c = self.config
        return ConfigKey.of(env=self.env, method=c.method, profile=self.profile.name,
                            filter=c.filter, delta=c.delta, beta=c.beta,
                            temperature=c.temperature, sample=c.sample)

    @property
    def env_sha256(self) -> str:
        """sha256 of the environment configuration's canonical JSON (its identity by content)."""
        return content_sha256(ENV_CONFIG.encode(self.env_config))

    @property
    def profile_sha256(self) -> str:
        """sha256 of the profile's canonical TOML (its identity by content)."""
        return content_sha256(profile_to_toml(self.profile))


def policy_period_s(env_config: Mapping[str, Any]) -> float:
    """Seconds per policy step of a highway-env configuration: 1 / ``policy_frequency``."""
    return 1.0 / float(env_config["policy_frequency"])


def content_sha256(text: str) -> str:
    """sha256 of a text's UTF-8 bytes, hex."""
    return hashlib.sha256(text.encode()).hexdigest()


#: key -> the value written from a RunMetadata, for the keys that restate another one
DERIVED: dict[str, Callable[[RunMetadata], str]] = {
    "method": lambda m: m.config.method,
    "filter": lambda m: json.dumps(m.config.filter),
    "delta": lambda m: repr(m.config.delta),
    "beta": lambda m: repr(m.config.beta),
    "profile": lambda m: m.profile.name,
    "base_seed": lambda m: str(m.config.base_seed),
    "episodes": lambda m: str(m.config.episodes),
    "seed_scheme": lambda m: SEED_SCHEME,
    "temperature": lambda m: repr(m.config.temperature),
    "action_selection": lambda m: "sample" if m.config.sample else "argmax",
}
#: what a derived key must decode to, compared with the RunMetadata's value
_DERIVED_VALUE: dict[str, Callable[[str], Any]] = {
    "filter": _json, "delta": float, "beta": float, "temperature": float,
    "base_seed": _integer, "episodes": _integer}
#: derived keys that early logs lack (upgrade() writes them from the config)
_DERIVED_SINCE = ("temperature", "action_selection")


def _fields() -> list[tuple[str, dataclasses.Field[Any]]]:
    """(record key, field) of every RunMetadata field, in writing order."""
    return [(f.metadata["key"] or f.name, f) for f in dataclasses.fields(RunMetadata)]


def digest(record: Mapping[str, str]) -> str:
    """sha256 of every key and value of ``record`` except :data:`DIGEST_KEY` (canonical JSON)."""
    body = {k: v for k, v in record.items() if k != DIGEST_KEY}
    return content_sha256(json.dumps(body, sort_keys=True, ensure_ascii=True))


def write(meta: RunMetadata) -> dict[str, str]:
    """The ``scps.run`` record of ``meta``: ``schema_version``, every key, the digest last.

    The record is parsed back before it is returned, so a writer never starts a log that the
    readers would refuse.

    Raises:
        LogError: ``meta`` holds a value :func:`parse` refuses (naming the key).
    """
    out = {"schema_version": str(schema.SCHEMA_VERSION)}
    for name, f in _fields():
        out[name] = f.metadata["codec"].encode(getattr(meta, f.name))
        if name == "config":
            out.update((k, derive(meta)) for k, derive in DERIVED.items() if k != "profile")
        elif name == "profile_toml":
            out["profile"] = DERIVED["profile"](meta)
    out[DIGEST_KEY] = digest(out)
    parse(out, "the metadata to be written")
    return out


def known_keys() -> set[str]:
    """Every key :func:`write` writes."""
    return {"schema_version", DIGEST_KEY, *DERIVED, *(name for name, _ in _fields())}


# ----------------------------------------------------------------------------- reading
def upgrade(record: Mapping[str, str], source: str) -> dict[str, str]:
    """``record`` in the current layout: the one place that knows earlier writers.

    A record with a digest was written by this version, an earlier or a later one: the digest
    must match (keys of later writers are kept; :func:`parse` ignores them; keys added after its
    writer get their ``since`` value). A record without one predates the digest: it may hold
    only keys of this version, and the keys added since get their ``since`` value (``terms``:
    derived from ``profile_toml``; ``agent``: ``DQN``; ``temperature`` and ``action_selection``:
    from ``config``, whose own JSON then lacked ``temperature`` and ``sample`` at their
    defaults).

    Raises:
        LogError: a digest that does not match, or a record without one holding keys this
            version does not write (a flipped key name).
    """
    out = dict(record)
    too_long = [k for k, v in out.items() if len(v) > MAX_VALUE_CHARS]
    if too_long:
        raise LogError(f"{source}: log metadata {too_long[0]!r} is longer than "
                       f"{MAX_VALUE_CHARS} characters")
    if DIGEST_KEY in out:
        if out[DIGEST_KEY] != digest(out):
            raise LogError(f"{source}: log metadata does not match its {DIGEST_KEY} (changed "
                           "or damaged since it was written)")
        return _with_since(out, source)  # a key added after its writer
    unknown = sorted(set(out) - known_keys())
    if unknown:
        raise LogError(f"{source}: log metadata has no {DIGEST_KEY} and unknown key(s) "
                       f"{', '.join(map(repr, unknown[:5]))} (damaged?)")
    out = _with_since(out, source)
    if "config" in out:
        try:
            config = _json_object(out["config"])
        except _BadValueError as err:
            raise LogError(f"{source}: log metadata 'config' {err}") from None
        defaults = {"temperature": RunConfig.temperature, "sample": RunConfig.sample}
        for name in defaults:
            config.setdefault(name, defaults[name])
        out["config"] = json.dumps(config, sort_keys=True)
        for name in _DERIVED_SINCE:
            out.setdefault(name, repr(float(config["temperature"])) if name == "temperature"
                           else "sample" if config["sample"] is True else "argmax")
    return out


def _with_since(record: dict[str, str], source: str) -> dict[str, str]:
    """``record`` with every key it lacks that has a ``since`` value."""
    for name, f in _fields():
        since = f.metadata["since"]
        if name not in record and since is not None:
            record[name] = _since(name, since, record, source)
    return record


def _since(name: str, since: str, record: Mapping[str, str], source: str) -> str:
    """The value an old log gets for key ``name`` (``terms``: derived from its profile)."""
    if name != "terms":
        return since
    if "profile_toml" not in record:
        return "[]"  # parse() reports the missing profile_toml
    try:
        return json.dumps(describe_terms(_profile(record["profile_toml"])))
    except _BadValueError as err:
        raise LogError(f"{source}: log metadata 'profile_toml' {err}") from None


def parse(record: Mapping[str, str], source: str | Path) -> RunMetadata:
    """The typed, checked metadata of a log (:func:`upgrade` first); the same record parsed
    again (the readers of one log) is the same value, parsed once. Treat it as read-only.

    Args:
        record: the ``scps.run`` record as read.
        source: the log, for messages.

    Raises:
        LogError: one line naming ``source`` and the first missing, malformed or contradictory
            key.
    """
    return _parse(tuple(record.items()), str(source))


@functools.lru_cache(maxsize=256)
def _parse(items: tuple[tuple[str, str], ...], where: str) -> RunMetadata:
    full = upgrade(dict(items), where)
    values: dict[str, Any] = {}
    for name, f in _fields():
        values[f.name] = _decode(full, name, f.metadata["codec"], where)
    meta = RunMetadata(**values)
    for name, derive in DERIVED.items():
        _check_derived(full, name, derive(meta), where)
    _check(meta, where)
    return meta


def _decode(record: Mapping[str, str], name: str, codec: Codec[Any], source: str) -> Any:
    if name not in record:
        raise LogError(f"{source}: log metadata lacks {name!r}")
    try:
        return codec.decode(record[name])
    except _BadValueError as err:
        raise LogError(f"{source}: log metadata {name!r} {err}") from None


def _check_derived(record: Mapping[str, str], name: str, wanted: str, source: str) -> None:
    """A restated key must say what the record's typed values say."""
    if name not in record:
        raise LogError(f"{source}: log metadata lacks {name!r}")
    text = record[name]
    convert = _DERIVED_VALUE.get(name, _text)
    try:
        same = convert(text) == convert(wanted)
    except (ValueError, OverflowError):
        same = False
    if not same:
        raise LogError(f"{source}: log metadata {name!r} is {text[:60]!r} but its "
                       f"{'profile_toml' if name == 'profile' else 'config'} says {wanted!r}")


def _fail(source: str, name: str, problem: str) -> LogError:
    return LogError(f"{source}: log metadata {name!r} {problem}")


def _check(meta: RunMetadata, source: str) -> None:
    """Cross-key facts: the experiment's seeds, the environment's name, the terms."""
    if meta.config.method not in METHODS:  # RunConfig.validate checks it; kept explicit
        raise _fail(source, "method", f"is not one of {', '.join(METHODS)}")
    if meta.experiment < 0:
        raise _fail(source, "experiment", f"must be >= 0, got {meta.experiment}")
    try:
        Task(meta.config, meta.experiment, Path(source)).validate_seeds()
    except ScpsError as err:
        raise _fail(source, "experiment", f"gives invalid episode seeds ({err})") from None
    _check_env(meta, source)
    _check_terms(meta, source)


def _check_env(meta: RunMetadata, source: str) -> None:
    spec = meta.config.env
    if spec in NAMED_ENVS:
        if meta.env != spec:
            raise _fail(source, "env", f"is {meta.env!r} but its config says {spec!r}")
        if meta.env_config != NAMED_ENVS[spec]:
            raise _fail(source, "env_config", f"is not the configuration of the named "
                        f"environment {spec!r}")
    elif spec != LIVE_ENV and meta.env != Path(spec).stem:
        raise _fail(source, "env", f"is {meta.env!r} but its config's environment file is "
                    f"{spec!r}")
    if not math.isfinite(meta.dt_s):  # policy_frequency is checked to lie in 1..100
        raise _fail(source, "env_config", "gives no finite policy period")


#: the parts of a term description a log must agree on with its profile
_TERM_PARTS = ("name", "kind", "function", "builtin", "weight")


@functools.lru_cache(maxsize=64)
def _term_parts(profile_toml: str) -> list[dict[str, Any]]:
    return [{k: t[k] for k in _TERM_PARTS} for t in describe_terms(_profile(profile_toml))]


def _check_terms(meta: RunMetadata, source: str) -> None:
    expected = _term_parts(profile_to_toml(meta.profile))
    try:
        logged = [{k: t[k] for k in _TERM_PARTS} for t in meta.terms]
    except (TypeError, KeyError):
        raise _fail(source, "terms", "is not a list of term descriptions") from None
    if logged != expected:
        raise _fail(source, "terms", "does not describe the terms of its profile_toml")
