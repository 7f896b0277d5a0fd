"""One recording configuration, its episode seeds and its place on disk."""

from __future__ import annotations

import json
import os
import tomllib
from dataclasses import asdict, dataclass, replace
from functools import lru_cache
from pathlib import Path
from typing import Any, Final

from record.agents.policy import OUTPUTS
from record.logs.hashing import sha256_file
from record.sim.envs import IN_DISTRIBUTION_NAME
from scps.errors import FieldError
from scps.resources import shipped_path
from scps.settings import DEFAULTS, ShapingSettings

#: the shipped base policy (record/data/models/README.md)
DEFAULT_MODEL = shipped_path("record", "data", "models", "highway_dqn", "model.zip")
#: the authors' base seed: episode seed = (239 * 10 + experiment) * 1000 + episode
AUTHORS_BASE_SEED = 239


@lru_cache(maxsize=1)
def shipped_model_sha256() -> str:
    """sha256 of the shipped DQN's zip (:data:`DEFAULT_MODEL`)."""
    return sha256_file(DEFAULT_MODEL)


@lru_cache(maxsize=64)
def _file_sha256(path: str, size: int, mtime_ns: int) -> str:
    """sha256 of a file, cached while its size and modification time stay the same (a grid
    names its model once per task and again in its summary)."""
    return sha256_file(Path(path))


def model_suffix(model_sha256: str | None) -> str:
    """The part of a configuration's name that tells its agent: ``__model<first 8 hex digits of
    its sha256>`` for any agent but the shipped DQN, "" for the shipped DQN (and for an agent
    without a digest). One rule for the recorder's folders and ``analyze``'s labels, so that a
    model from ``scps train`` never shares the shipped model's name."""
    if not model_sha256 or model_sha256 == shipped_model_sha256():
        return ""
    return f"__model{model_sha256[:8]}"


def profile_label(profile: str) -> str:
    """The name a profile goes by in configuration names: its ``name`` (what a log's metadata
    records and ``analyze`` labels it by), read from a TOML file without importing anything;
    the file's stem if the file cannot be read (recording then refuses it with the reason)."""
    from scps.profiles import profile_file

    try:
        with profile_file(profile).open("rb") as handle:
            name = tomllib.load(handle).get("name")
    except (OSError, ValueError, RecursionError):  # refused with its reason when loaded
        name = None
    return name if isinstance(name, str) and name else Path(profile).stem

#: where episodes run: processes on this machine, or Ray tasks (record.runner.ray_backend)
BACKENDS: Final = ("local", "ray")
#: the simulators: the batch simulator where it reproduces the environment, else highway-env
#: (auto), or one of them
SIM_CHOICES: Final = ("auto", "batch", "highway-env")
#: the most worker processes the local backend starts: four per core
MAX_WORKERS: Final = 4 * (os.cpu_count() or 1)

#: the largest episode seed (seeds are stored as 64-bit integers and read as signed ones)
MAX_SEED = 2 ** 63 - 1


def episode_seed(base_seed: int, experiment: int, episode: int) -> int:
    """The reset seed of one episode: ``(base_seed * 10 + experiment) * 1000 + episode``.

    With the default base seed 239 this is the authors' scheme, so their runs replay seed for
    seed. Experiments 0-9 and episodes 0-999 never collide.
    """
    return (base_seed * 10 + experiment) * 1000 + episode


@dataclass(frozen=True)
class ConfigKey:
    """What tells one recorded configuration from another, typed (the experiment aside).

    Built from a :class:`RunConfig` (:meth:`RunConfig.key`) or from a log's ``scps.run``
    metadata (``analyze.load.RunInfo``); compared and grouped as a value. Its :meth:`slug` is a
    name for files and labels only: nothing parses it back.

    Attributes:
        env: environment name (or override file) as recorded.
        method: shaping method.
        profile: profile name (or TOML path) as recorded.
        filter: permissible-action filter on.
        delta: KL budget; None unless the method is ``adaptive``.
        beta: fixed temperature; None unless the method is ``fixed``.
        temperature: softmax temperature of the base distribution.
        sample: the executed action is drawn, not the arg-max.
    """

    env: str
    method: str
    profile: str
    filter: bool = True
    delta: float | None = None
    beta: float | None = None
    temperature: float = 1.0
    sample: bool = False

    @classmethod
    def of(cls, *, env: str, method: str, profile: str, filter: bool, delta: float, beta: float,
           temperature: float = 1.0, sample: bool = False) -> ConfigKey:
        """The key of these settings: ``delta`` / ``beta`` are kept only where the method uses
        them."""
        return cls(env=env, method=method, profile=profile, filter=bool(filter),
                   delta=float(delta) if method == "adaptive" else None,
                   beta=float(beta) if method == "fixed" else None,
                   temperature=float(temperature), sample=bool(sample))

    def with_profile(self, profile: str) -> ConfigKey:
        """The same configuration under another profile."""
        return replace(self, profile=profile)

    def variant(self) -> str:
        """The settings beyond env, method, profile and the method's parameter, as a label
        (``temp<t>``, ``sample``, joined by ``__``; "" for the paper's settings)."""
        parts = []
        if self.temperature != 1.0:
            parts.append(f"temp{self.temperature:g}")
        if self.sample:
            parts.append("sample")
        return "__".join(parts)

    def slug(self) -> str:
        """``<env>__<method>[-nofilter]__<profile>[__delta<d>][__beta<b>][__<variant>]``, env and
        profile by their file stems (docs/log-format.md, 'Layout')."""
        method = self.method if self.filter else f"{self.method}-nofilter"
        parts = [Path(self.env).stem, method, Path(self.profile).stem]
        if self.delta is not None:
            parts.append(f"delta{self.delta:g}")
        if self.beta is not None:
            parts.append(f"beta{self.beta:g}")
        if self.variant():
            parts.append(self.variant())
        return "__".join(parts)


@dataclass(frozen=True)
class RunConfig:
    """Everything that determines what one log file records (apart from the experiment index).

    Attributes:
        env: ``in-distribution``, ``zero-shot`` or a JSON file of highway-env overrides.
        method: shaping method (scps.settings.METHODS); with delta, beta, filter and
            temperature the :class:`~scps.settings.ShapingSettings` (:meth:`shaping`).
        profile: shipped profile name or TOML path.
        delta: KL budget of ``adaptive``.
        beta: temperature of ``fixed``.
        filter: apply the permissible-action filter (False = Table 5 ablation).
        model: SB3 DQN zip.
        episodes: episodes per experiment.
        base_seed: base of the episode-seed scheme (:func:`episode_seed`).
        temperature: softmax temperature turning Q-values into the base distribution.
        sample: draw the executed action from the final distribution instead of its arg-max.
        policy: ``package.module:function`` of a user's own policy (replaces ``model``), or "".
        policy_output: what ``policy`` returns, one of ``record.agents.policy.OUTPUTS``.
    """

    env: str = IN_DISTRIBUTION_NAME
    method: str = DEFAULTS.method
    profile: str = "cautious"
    delta: float = DEFAULTS.delta
    beta: float = DEFAULTS.beta
    filter: bool = DEFAULTS.filter
    model: Path = DEFAULT_MODEL
    episodes: int = 100
    base_seed: int = AUTHORS_BASE_SEED
    temperature: float = DEFAULTS.temperature
    sample: bool = False
    policy: str = ""
    policy_output: str = OUTPUTS[0]

    def validate(self) -> None:
        """Raise :class:`~scps.errors.FieldError` naming the first bad field."""
        self.shaping().validate()
        if isinstance(self.episodes, bool) or not isinstance(self.episodes, int) \
                or not 1 <= self.episodes <= 1000:
            raise FieldError("episodes", f"must be in 1..1000, got {self.episodes}")
        if isinstance(self.base_seed, bool) or not isinstance(self.base_seed, int) \
                or self.base_seed < 0:
            raise FieldError("base_seed", f"must be an integer >= 0, got {self.base_seed!r}")
        if self.policy_output not in OUTPUTS:
            raise FieldError("policy_output", f"must be {' or '.join(OUTPUTS)}, got "
                             f"{self.policy_output!r}")

    def shaping(self) -> ShapingSettings:
        """The shaping settings of this configuration (not validated)."""
        return ShapingSettings(method=self.method, delta=self.delta, beta=self.beta,
                               filter=self.filter, temperature=self.temperature)

    def key(self) -> ConfigKey:
        """The typed identity of this configuration (what its log's metadata records)."""
        return ConfigKey.of(env=self.env, method=self.method, profile=self.profile,
                            filter=self.filter, delta=self.delta, beta=self.beta,
                            temperature=self.temperature, sample=self.sample)

    def slug(self) -> str:
        """Directory name of this configuration (see docs/log-format.md, 'Layout'): the key's
        slug with the profile by its ``name`` (:func:`profile_label`), then
        :func:`model_suffix` of the agent's digest (:meth:`agent_sha256`)."""
        named = replace(self.key(), profile=profile_label(self.profile))
        return named.slug() + model_suffix(self.agent_sha256())

    def agent_sha256(self) -> str | None:
        """The digest the log will record for the agent: the model zip's sha256, or the
        ``--policy`` function's source file's (importing the module, as recording does); None
        for a model file that does not exist (recording refuses it)."""
        if self.policy:
            from record.agents.policy import load_function

            return load_function(self.policy, self.policy_output).sha256
        path = Path(self.model)
        if not path.is_file():
            return None
        stat = path.stat()
        return _file_sha256(str(path.resolve()), stat.st_size, stat.st_mtime_ns)

    def to_json(self) -> str:
        """Canonical JSON of the configuration (paths as strings).

        The user-policy fields are left out at their defaults, so the JSON of a model recording
        is what it was before they existed (resume recognises older logs).
        """
        fields = {k: str(v) if isinstance(v, Path) else v for k, v in asdict(self).items()}
        for name in _OPTIONAL_FIELDS:
            if fields[name] == getattr(RunConfig, name):
                del fields[name]
        return json.dumps(fields, sort_keys=True)

    def agent_name(self) -> str:
        """The policy function's spec, else the model path."""
        return self.policy or str(self.model)

    def with_(self, **changes: Any) -> RunConfig:
        """A copy with some fields changed."""
        return replace(self, **changes)


_OPTIONAL_FIELDS = ("policy", "policy_output")


@dataclass(frozen=True)
class Task:
    """One (configuration, experiment): the unit of work, written to its own file."""

    config: RunConfig
    experiment: int
    path: Path

    def validate_seeds(self) -> None:
        """Raise :class:`~scps.errors.FieldError` (``base_seed``) unless every episode seed is
        below :data:`MAX_SEED` (the logs store seeds as 64-bit integers, which the analysis
        reads as signed)."""
        last = episode_seed(self.config.base_seed, self.experiment, self.config.episodes - 1)
        if last > MAX_SEED:
            raise FieldError("base_seed", f"{self.config.base_seed} with experiment "
                             f"{self.experiment} gives episode seeds up to {last}, above the "
                             f"maximum {MAX_SEED} (2^63 - 1): use a {{base_seed}} of at most "
                             f"{(MAX_SEED // 1000 - self.experiment) // 10 - 1}",
                             refs=("base_seed",))

    def seeds(self) -> list[int]:
        """The reset seeds of this task's episodes, in order."""
        return [episode_seed(self.config.base_seed, self.experiment, e)
                for e in range(self.config.episodes)]


def task_path(out_dir: Path, config: RunConfig, experiment: int) -> Path:
    """``OUT/<config slug>/exp<k>.mcap``."""
    return out_dir / config.slug() / f"exp{experiment}.mcap"
