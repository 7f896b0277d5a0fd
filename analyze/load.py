"""Loading SCPS logs into pandas DataFrames: one row per step, per episode and per run.

A *run* is one log file: one (configuration, experiment). :func:`load` reads any mix of files
and directories (searched recursively for ``*.mcap`` and ``*.mcap.partial``) with the fast
reader of :mod:`record.logs.logread` and builds every column from numpy arrays directly.

Configuration columns (steps, episodes, runs): ``config`` (the label of the run's typed
:class:`ConfigId`, :attr:`Dataset.configs`: the slug of its :class:`record.runner.config.ConfigKey`,
e.g. ``in-distribution__adaptive__cautious__delta0.1``, with ``__model<sha8>`` /
``__seed<base>`` appended when runs of one key differ in model or base seed), ``method``,
``profile``, ``delta`` (KL budget; NaN unless adaptive), ``beta`` (fixed temperature; NaN unless
fixed), ``filter`` (whether the permissible-action filter acts: False for unsupervised,
:func:`filter_acts`), ``env``, ``experiment``, ``run`` (row of the runs table) and ``dt_s``
(policy period [s]).

Step columns: the log's scalar fields (``episode``, ``step``, ``is_first``, ``is_last``,
``is_terminal``, ``sim_time_s``, ``kl``, ``branch``, ``action``, ``reward``, ``speed`` [m/s],
``crashed``, ``ttc_front`` [s], ``seed``, ``truncated``; the solved temperature ``beta`` is
renamed ``beta_solved``), the ego's ``lane`` id and ``lanes_count`` (from the logged scene), and
the executed action's costs: ``cost_exec`` (weighted norm cost), ``violation_exec`` (weighted
constraint violation) and ``<Rule>_exec`` (0/1) for every constraint and norm class name (NaN
when the run did not evaluate that constraint). With ``per_action=True`` every per-action field
is also spread into five columns ``<field>_<ACTION>``, e.g. ``probs_shaped_FASTER``,
``SpeedNorm_LANE_LEFT`` (NaN when not logged). Observations and scenes stay in the log.

Episode columns: the ``Episode`` summary (``episode``, ``seed``, ``length``, ``crashed``,
``truncated``, ``return``, ``cost``, ``violations``, ``mean_speed``) plus the configuration.

Re-costing (:class:`RecostPlan`): while a run's scenes are in memory, its executed actions can be
re-costed under other profiles (:func:`record.sim.scenes.recost`). The result,
:attr:`Dataset.recosted`, is a steps-like frame of *virtual runs*: the recorded run's rows (same
``config``) with the cost columns and ``profile`` of the other profile; each virtual run is a
row of the runs table with ``recosted_from`` (the recorded profile) and ``source_run``.

Loading is two steps, :func:`read_runs` (one :class:`LoadedRun` per file) and :func:`assemble`
(the frames); :mod:`analyze.dataset` builds the same :class:`LoadedRun` objects from a results
dataset instead of logs, so both give identical frames.
"""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from record.logs import metadata as run_metadata
from record.logs.logfile import LogError
from record.logs.logread import RawLog, completeness_note, find_logs, read_log
from record.logs.schema import ACTION_FIELDS, SCALAR_FIELDS, SCENE_COLUMNS, Kind, fields_of
from record.runner.config import ConfigKey, model_suffix
from record.sim.envs import NAMED_ENVS
from scps.costs import ACTION_NAMES, CONSTRAINT_NAMES, NORM_NAMES, custom_term_names
from scps.errors import ScpsError
from scps.profiles import Profile, load_profile, profile_to_toml, shipped_profiles

RULE_NAMES: tuple[str, ...] = CONSTRAINT_NAMES + NORM_NAMES
#: methods whose behaviour does not depend on the norms (filter: on the constraints only)
PROFILE_INDEPENDENT = ("unsupervised", "filter")
#: methods in which no permissible-action filter acts, whatever the recorder's filter flag
UNFILTERED_METHODS = ("unsupervised",)


def filter_acts(method: str, recorded: bool) -> bool:
    """The ``filter`` column of a run: whether the permissible-action filter acts in it.

    The recorder's flag (``recorded``, also part of the slug) for a method in
    UNFILTERED_METHODS is ignored by the shaping (unsupervised returns the base policy), so the
    column is False there; a no-filter *ablation* is a filtering method with it False
    (:func:`is_ablation`).
    """
    return recorded and method not in UNFILTERED_METHODS


def is_ablation(method: str, filter_column: bool) -> bool:
    """Whether a configuration is a no-filter ablation (Table 5): a method that filters, run
    without the filter."""
    return not filter_column and method not in UNFILTERED_METHODS
#: log scalar column -> step frame column (the field table's ``frame`` names)
STEP_SCALARS: dict[str, str] = {f.name: f.frame or f.name for f in fields_of(Kind.STEP)
                                if f.frame is not None}
COST_COLUMNS: tuple[str, ...] = ("cost_exec", "violation_exec",
                                 *(f"{name}_exec" for name in RULE_NAMES))
#: dtypes of the step columns derived from the scene and the costs (the scalars keep the log's)
DERIVED_DTYPES: dict[str, np.dtype] = {"lane": np.dtype(np.int16),
                                       "lanes_count": np.dtype(np.int16),
                                       **dict.fromkeys(COST_COLUMNS, np.dtype(np.float64))}
#: dtype of every step column but the per-action ones
STEP_DTYPES: dict[str, np.dtype] = {
    **{frame: np.dtype(SCALAR_FIELDS[log]) for log, frame in STEP_SCALARS.items()},
    **DERIVED_DTYPES}
_SCENE_NEEDED = ("scene_lanes_count",)
#: configuration columns of every frame: categorical strings, then numbers with their dtype
STRING_CONFIG: tuple[str, ...] = ("config", "method", "profile", "env")
NUMERIC_CONFIG: dict[str, np.dtype] = {
    "delta": np.dtype(np.float64), "beta": np.dtype(np.float64), "dt_s": np.dtype(np.float64),
    "filter": np.dtype(bool), "experiment": np.dtype(np.int64)}
#: dtype of the ``run`` column (the row of the runs table)
RUN_DTYPE = np.dtype(np.int32)


# ----------------------------------------------------------------------------- runs
@dataclass(frozen=True)
class RunInfo:
    """What the ``scps.run`` metadata says about one run (see the module docstring).

    Attributes:
        path: the log file.
        key: its configuration, typed (:class:`record.runner.config.ConfigKey`).
        profile: the recorded profile (``key.profile`` is its name).
        experiment, base_seed, model_sha256, dt_s, planned_episodes: as recorded.
        env_sha256, profile_sha256: the environment configuration's and the profile's content
            digests (:class:`record.logs.metadata.RunMetadata`); "" where not known (a results
            dataset stores the names :func:`content_labels` gave).
    """

    path: Path
    key: ConfigKey
    profile: Profile
    experiment: int
    base_seed: int
    model_sha256: str
    dt_s: float
    planned_episodes: int
    env_sha256: str = ""
    profile_sha256: str = ""
    #: the log's numeric fingerprint as recorded (JSON, :mod:`scps.numerics`; empty if none)
    numerics: str = ""

    @property
    def method(self) -> str:
        return self.key.method

    @property
    def env(self) -> str:
        return self.key.env

    @property
    def filter(self) -> bool:
        """Whether the filter acts in the run (:func:`filter_acts`; ``key.filter`` is the
        recorder's flag)."""
        return filter_acts(self.key.method, self.key.filter)

    @property
    def delta(self) -> float:
        """The KL budget, NaN unless adaptive."""
        return math.nan if self.key.delta is None else self.key.delta

    @property
    def beta(self) -> float:
        """The fixed temperature, NaN unless fixed."""
        return math.nan if self.key.beta is None else self.key.beta

    @property
    def slug(self) -> str:
        """The recorder's directory name of the configuration."""
        return self.key.slug()

    @classmethod
    def from_metadata(cls, path: Path, metadata: dict[str, str]) -> RunInfo:
        """Parse and check the metadata of the log at ``path`` (:func:`record.logs.metadata.parse`).

        Raises:
            LogError: a required key is missing, malformed or contradicts another.
        """
        meta = run_metadata.parse(metadata, path)
        return cls(path=path, key=meta.key, profile=meta.profile, experiment=meta.experiment,
                   base_seed=meta.config.base_seed, model_sha256=meta.model_sha256,
                   dt_s=meta.dt_s, planned_episodes=meta.config.episodes,
                   env_sha256=meta.env_sha256, profile_sha256=meta.profile_sha256,
                   numerics=json.dumps(meta.numerics, sort_keys=True) if meta.numerics else "")


@functools.lru_cache(maxsize=1)
def _canonical_sha256() -> tuple[dict[str, str], dict[str, str]]:
    """Content digests of the named environments and of the shipped profiles, by name."""
    envs = {name: run_metadata.content_sha256(run_metadata.ENV_CONFIG.encode(config))
            for name, config in NAMED_ENVS.items()}
    profiles = {name: run_metadata.content_sha256(profile_to_toml(load_profile(name)))
                for name in shipped_profiles()}
    return envs, profiles


def content_labels(infos: Sequence[RunInfo]) -> list[RunInfo]:
    """The runs with environment and profile names that identify their content.

    A run keeps its environment's (profile's) name when its content is the named environment's
    (the shipped profile's) or, for another name, when every run of that name has the same
    content; otherwise the name becomes ``<name>@<sha8>`` (the first 8 hex digits of the
    content's sha256), in the key, the ``env`` / ``profile`` columns and the profile itself. So
    runs that simulate or cost differently are never pooled under one configuration, and a
    copy of a shipped profile with other thresholds never stands for the shipped one. A run
    without digests (from a results dataset) keeps its names.
    """
    named_envs, shipped = _canonical_sha256()
    env_digests: dict[str, set[str]] = {}
    profile_digests: dict[str, set[str]] = {}
    for info in infos:
        env_digests.setdefault(info.key.env, set()).add(info.env_sha256)
        profile_digests.setdefault(info.key.profile, set()).add(info.profile_sha256)

    def label(name: str, digest: str, canonical: dict[str, str],
              seen: dict[str, set[str]]) -> str:
        if not digest:
            return name
        same = digest == canonical[name] if name in canonical else len(seen[name] - {""}) == 1
        return name if same else f"{name}@{digest[:8]}"

    out = []
    for info in infos:
        env = label(info.key.env, info.env_sha256, named_envs, env_digests)
        profile = label(info.key.profile, info.profile_sha256, shipped, profile_digests)
        out.append(replace(info, key=replace(info.key, env=env, profile=profile),
                           profile=replace(info.profile, name=profile)))
    return out


@dataclass(frozen=True)
class RecostPlan:
    """Which runs to re-cost under which profiles while loading.

    Attributes:
        every_run: re-cost every run under this profile (``--profile``); None for none.
        stand_ins: re-cost runs of profile-independent methods under these profiles, to stand
            in for configurations that were not recorded (the paper's Table 2 re-costs the
            cautious unsupervised and filter-only runs under the efficient profile). Filter-only
            runs only stand in for a profile with the same constraints.
        export: also re-cost every run under these profiles, for the results dataset
            (:mod:`analyze.dataset`), without making virtual runs of them.
    """

    every_run: Profile | None = None
    stand_ins: tuple[Profile, ...] = ()
    export: tuple[Profile, ...] = ()

    def profiles_for(self, run: RunInfo) -> list[Profile]:
        """The profiles (other than its own) to re-cost ``run`` under."""
        chosen: list[Profile] = []
        if self.every_run is not None:
            chosen.append(self.every_run)
        if run.method in PROFILE_INDEPENDENT:
            chosen += [p for p in self.stand_ins
                       if run.method == "unsupervised" or same_constraints(p, run.profile)]
        return _others(chosen, run)

    def computed_for(self, run: RunInfo) -> list[Profile]:
        """The profiles to re-cost ``run`` under while loading: :meth:`profiles_for` + export."""
        return _others([*self.profiles_for(run), *self.export], run)


def _others(profiles: Sequence[Profile], run: RunInfo) -> list[Profile]:
    """``profiles`` without the run's own, the first of each name."""
    unique: dict[str, Profile] = {}
    for profile in profiles:
        if profile != run.profile:
            unique.setdefault(profile.name, profile)
    return list(unique.values())


def custom_terms_in(steps: pd.DataFrame) -> list[str]:
    """Names of the custom terms with a ``<name>_exec`` column in ``steps``, in column order."""
    built_in = {f"{name}_exec" for name in RULE_NAMES} | {"cost_exec", "violation_exec"}
    return [c[: -len("_exec")] for c in steps.columns if c.endswith("_exec") and c not in built_in]


def custom_norm_weights(runs: pd.DataFrame) -> list[str]:
    """The ``weight_<name>`` columns of custom norms in a runs (or configs) table."""
    built_in = {f"weight_{name}" for name in NORM_NAMES}
    return [c for c in runs.columns if c.startswith("weight_") and c not in built_in]


def same_constraints(a: Profile, b: Profile) -> bool:
    """Whether two profiles make the same actions permissible (threshold, weights, options)."""
    return (a.collision_ttc_s == b.collision_ttc_s and a.envelope_constraints ==
            b.envelope_constraints and a.authors_rear_gap == b.authors_rear_gap
            and dict(a.constraint_weights) == dict(b.constraint_weights)
            and a.custom_constraints == b.custom_constraints)


# ----------------------------------------------------------------------------- step arrays
def _executed(columns: dict[str, np.ndarray], rows: np.ndarray, action: np.ndarray,
              name: str) -> np.ndarray:
    values = columns.get(name)
    if values is None or values.shape[1] == 0:
        return np.full(len(rows), np.nan)
    return values[rows, action].astype(np.float64)


def step_arrays(columns: dict[str, np.ndarray], *, per_action: bool = False,
                custom: Sequence[str] = ()) -> dict[str, np.ndarray]:
    """The per-step columns of one run (module docstring) from its log columns.

    Args:
        columns: log columns of N steps (``record.logs.logread.read_columns`` layout); the ego lane
            is ``ego_lane`` (``record.logs.logread.upgrade_columns`` derives it for older
            logs) and
            ``scene_lanes_count`` gives the lane count.
        per_action: also spread every (N, 5) per-action field into ``<field>_<ACTION>``.
        custom: the run's custom term names: their ``<name>_exec`` columns are added.

    Returns:
        name -> (N,) array.
    """
    out = {frame: columns[log] for log, frame in STEP_SCALARS.items()}
    steps = len(out["step"])
    rows, action = np.arange(steps), out["action"].astype(np.intp)
    out["lane"] = columns["ego_lane"].astype(DERIVED_DTYPES["lane"])
    out["lanes_count"] = columns["scene_lanes_count"].astype(DERIVED_DTYPES["lanes_count"])
    out.update(executed_costs(columns, rows, action, custom))
    if per_action:
        for name in ACTION_FIELDS:
            values = columns[name]
            for k, label in enumerate(ACTION_NAMES):
                out[f"{name}_{label}"] = (values[:, k] if values.shape[1] > k
                                          else np.full(steps, np.nan))
    return out


def executed_costs(columns: dict[str, np.ndarray], rows: np.ndarray, action: np.ndarray,
                   custom: Sequence[str] = ()) -> dict[str, np.ndarray]:
    """COST_COLUMNS of the executed actions: (N, 5) cost columns picked at (rows, action), then
    ``<name>_exec`` of each custom term in ``custom``."""
    out = {"cost_exec": _executed(columns, rows, action, "cost"),
           "violation_exec": _executed(columns, rows, action, "violation")}
    for name in (*RULE_NAMES, *custom):
        out[f"{name}_exec"] = _executed(columns, rows, action, name)
    return out


def recost_arrays(columns: dict[str, np.ndarray], profile: Profile,
                  dt_s: float | None = None) -> dict[str, np.ndarray]:
    """COST_COLUMNS of the logged executed actions, re-evaluated under ``profile``.

    Args:
        columns: log columns with every scene column and ``action``.
        profile: the profile to evaluate the logged scenes under.
        dt_s: the log's policy period [s]; stateful terms re-run the logged history with it.

    Returns:
        name -> (N,) array; a constraint the profile does not enable is NaN.
    """
    from record.sim.scenes import recost

    breakdown = recost(columns, profile, dt_s)
    as_columns = {"cost": breakdown.cost, "violation": breakdown.violation,
                  **breakdown.constraints, **breakdown.norms}
    action = columns["action"].astype(np.intp)
    return executed_costs(as_columns, np.arange(len(action)), action, custom_term_names(profile))


# ----------------------------------------------------------------------------- dataset
@dataclass
class Dataset:
    """Everything loaded (see the module docstring for the columns).

    Attributes:
        steps: one row per step of every recorded run.
        episodes: one row per finished episode.
        runs: one row per run: the recorded files, then the virtual re-costed runs
            (``recosted_from`` = the recorded profile, ``source_run`` = the recorded row).
        recosted: steps of the virtual re-costed runs (same columns as ``steps``).
        profiles: profile name -> Profile, for every profile seen or re-costed under.
        notes: human-readable remarks: skipped files, incomplete episodes left out.
        configs: ``config`` label -> the typed :class:`ConfigId` of every recorded
            configuration.
    """

    steps: pd.DataFrame
    episodes: pd.DataFrame
    runs: pd.DataFrame
    recosted: pd.DataFrame
    profiles: dict[str, Profile] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    configs: dict[str, ConfigId] = field(default_factory=dict)


@dataclass(frozen=True)
class FileState:
    """What a log file held beyond its steps: completeness and its episodes' summaries."""

    path: Path
    episodes: int
    truncated: bool
    incomplete_episodes: int
    summaries: dict[str, np.ndarray]

    @classmethod
    def of(cls, raw: RawLog) -> FileState:
        """The state of a read log (the decoded messages themselves are not kept)."""
        return cls(raw.path, len(raw.episodes), raw.truncated, raw.incomplete_episodes,
                   raw.summaries())


@dataclass
class LoadedRun:
    """One recorded run before assembly (:func:`read_runs`, :func:`assemble`).

    Attributes:
        info: its metadata.
        raw: completeness and episode summaries.
        steps: its step columns (:func:`step_arrays`); empty without a finished episode.
        recosted: profile name -> COST_COLUMNS of its executed actions under that profile.
    """

    info: RunInfo
    raw: FileState
    steps: dict[str, np.ndarray]
    recosted: dict[str, dict[str, np.ndarray]]


def _load_one(path: Path, plan: RecostPlan, per_action: bool) -> LoadedRun:
    # scenes are read only to re-cost; the data-section CRC still covers their chunks
    raw = read_log(path, scenes=False)
    info = RunInfo.from_metadata(path, raw.metadata)
    profiles = plan.computed_for(info)
    if profiles:
        raw = read_log(path)
    custom = custom_term_names(info.profile)
    needed = {*STEP_SCALARS, "cost", "violation", *RULE_NAMES, *custom, *_SCENE_NEEDED,
              "ego_lane"}
    if per_action:
        needed.update(ACTION_FIELDS)
    if profiles:
        needed.update(SCENE_COLUMNS)
    columns = raw.columns(needed)
    if not columns:
        return LoadedRun(info, FileState.of(raw), {}, {})
    missing = sorted(needed - set(columns) - set(RULE_NAMES))
    if missing:
        raise LogError(f"{path}: SCPS log lacks step column(s) {', '.join(missing)}")
    steps = step_arrays(columns, per_action=per_action, custom=custom)
    recosted = {p.name: recost_arrays(columns, p, info.dt_s) for p in profiles}
    return LoadedRun(info, FileState.of(raw), steps, recosted)


def load(paths: Sequence[str | Path], *, per_action: bool = False, skip_bad: bool = False,
         recost: RecostPlan | None = None,
         warn: Callable[[str], None] | None = None) -> Dataset:
    """Load logs into a :class:`Dataset` (:func:`read_runs`, then :func:`assemble`).

    Args:
        paths: files and directories (searched recursively).
        per_action: add the ``<field>_<ACTION>`` columns to ``steps``.
        skip_bad: leave out unreadable files (with a note and a ``warn`` call) instead of
            raising, as long as at least one file is readable.
        recost: which runs to re-cost under which profiles.
        warn: called with the note on each skipped file as it arises (e.g. print to stderr).

    Returns:
        The dataset.

    Raises:
        ScpsError: no logs found; an unreadable file (without ``skip_bad``, naming it); no
            readable file at all; two files of the same configuration and experiment.
    """
    plan = recost or RecostPlan()
    loaded, notes = read_runs(paths, per_action=per_action, skip_bad=skip_bad, recost=plan,
                              warn=warn)
    return assemble(loaded, plan, notes)


def read_runs(paths: Sequence[str | Path], *, per_action: bool = False, skip_bad: bool = False,
              recost: RecostPlan | None = None, warn: Callable[[str], None] | None = None
              ) -> tuple[list[LoadedRun], list[str]]:
    """Read logs into one :class:`LoadedRun` each (arguments and errors as :func:`load`).

    Returns:
        (the runs in file order, the notes on skipped files and incomplete logs).
    """
    plan = recost or RecostPlan()
    notes: list[str] = []

    def note(text: str, *, problem: bool = False) -> None:
        notes.append(text)
        if problem and warn is not None:
            warn(text)

    loaded: list[LoadedRun] = []
    bad: list[str] = []
    for path in find_logs(paths):
        try:
            loaded.append(_load_one(path, plan, per_action))
        except ScpsError as err:
            if not skip_bad:
                raise
            bad.append(str(err))
            note(f"skipped {err}", problem=True)
    if not loaded:
        raise ScpsError("no readable SCPS log: " + "; ".join(bad))
    for item in loaded:
        _note_incomplete(item, note)
    _note_numerics([item.info for item in loaded], note)
    return loaded, notes


def _note_numerics(infos: Sequence[RunInfo], note: Callable[[str], None]) -> None:
    """One note when the logs come from different numeric fingerprints (:mod:`scps.numerics`):
    the same seeds may then give values that differ in their last bits."""
    from scps import numerics

    groups: dict[str, list[RunInfo]] = {}
    for info in infos:
        identity = numerics.identity(numerics.decode(info.numerics)) if info.numerics else {}
        groups.setdefault(json.dumps(identity, sort_keys=True), []).append(info)
    if len(groups) < 2:
        return
    first, *others = sorted(groups.values(), key=len, reverse=True)
    reference = numerics.decode(first[0].numerics)

    def described(group: list[RunInfo]) -> str:
        other = numerics.differences(numerics.decode(group[0].numerics), reference)
        return f"{len(group)} log(s) such as {group[0].path.name} ({', '.join(other)})"

    note(f"the logs come from {len(groups)} numeric fingerprints: {len(first)} log(s) such as "
         f"{first[0].path.name}, and {'; '.join(described(g) for g in others)} against it; the "
         "same seeds may give values differing in their last bits between them")


def _note_incomplete(item: LoadedRun, note: Callable[[str], None]) -> None:
    raw = item.raw
    text = completeness_note(raw.path, raw.episodes, item.info.planned_episodes,
                             truncated=raw.truncated, incomplete=raw.incomplete_episodes)
    if text is not None:
        note(text)


@dataclass(frozen=True)
class ConfigId:
    """One configuration of the analysis: a recorded :class:`record.runner.config.ConfigKey`, plus the
    model and base seed where runs of that key differ in them.

    Attributes:
        key: the configuration.
        model_sha256: the model, where it is not the shipped DQN or runs of the key used several
            (else None).
        base_seed: the base seed, where runs of the key used several (else None).
    """

    key: ConfigKey
    model_sha256: str | None = None
    base_seed: int | None = None

    def label(self) -> str:
        """The ``config`` column: the key's slug, ``__model<sha8>`` appended for a model other
        than the shipped DQN (``record.runner.config.model_suffix``, the recorder's folder
        rule) and ``__seed<base>`` where set (a name only, never parsed)."""
        model = model_suffix(self.model_sha256)
        seed = f"__seed{self.base_seed}" if self.base_seed is not None else ""
        return self.key.slug() + model + seed

    def with_profile(self, profile: str) -> ConfigId:
        """The same configuration under another profile (a re-costed stand-in)."""
        return replace(self, key=self.key.with_profile(profile))


def config_ids(infos: Sequence[RunInfo]) -> list[ConfigId]:
    """The configuration of each recorded run (see the module docstring).

    Raises:
        ScpsError: two runs of the same configuration and experiment.
    """
    models: dict[ConfigKey, set[str]] = {}
    seeds: dict[ConfigKey, set[int]] = {}
    for info in infos:
        models.setdefault(info.key, set()).add(info.model_sha256)
        seeds.setdefault(info.key, set()).add(info.base_seed)
    ids = [ConfigId(info.key,
                    info.model_sha256 if len(models[info.key]) > 1 or
                    model_suffix(info.model_sha256) else None,
                    info.base_seed if len(seeds[info.key]) > 1 else None) for info in infos]
    seen: dict[tuple[ConfigId, int], Path] = {}
    for config, info in zip(ids, infos, strict=True):
        other = seen.setdefault((config, info.experiment), info.path)
        if other != info.path:
            raise ScpsError(f"two logs of configuration {config.label()} experiment "
                            f"{info.experiment}: {other} and {info.path}")
    return ids


@dataclass
class _Entry:
    """One row of the runs table: a recorded run or a re-costed virtual one."""

    config: ConfigId
    profile: Profile
    item: LoadedRun
    steps: dict[str, np.ndarray]
    source: int | None = None


def assemble(loaded: Sequence[LoadedRun], plan: RecostPlan, notes: Sequence[str]) -> Dataset:
    """The :class:`Dataset` of read runs.

    Args:
        loaded: the recorded runs, in order (rows of the runs table).
        plan: the virtual runs to make: each run under the profiles of
            :meth:`RecostPlan.profiles_for` that it was re-costed under.
        notes: the dataset's notes.

    Raises:
        ScpsError: two runs of the same configuration and experiment.
    """
    loaded = [replace(item, info=info)
              for item, info in zip(loaded, content_labels([i.info for i in loaded]), strict=True)]
    ids = config_ids([item.info for item in loaded])
    profiles = {item.info.profile.name: item.info.profile for item in loaded}
    profiles.update({p.name: p for p in (*plan.stand_ins, *filter(None, [plan.every_run]))})
    recorded = [_Entry(config, item.info.profile, item, item.steps)
                for config, item in zip(ids, loaded, strict=True)]
    virtual = [_Entry(ids[index], profiles[p.name], item, {**item.steps, **item.recosted[p.name]},
                      index)
               for index, item in enumerate(loaded) for p in plan.profiles_for(item.info)
               if p.name in item.recosted]
    rows = _run_rows(recorded + virtual)
    dtypes = {name: pd.CategoricalDtype(list(dict.fromkeys(row[name] for row in rows)))
              for name in STRING_CONFIG}
    first = len(recorded)
    steps = _frame(rows[:first], 0, dtypes, [e.steps for e in recorded], "step")
    recosted = _frame(rows[first:], first, dtypes, [e.steps for e in virtual], "step")
    episodes = _frame(rows[:first], 0, dtypes, [item.raw.summaries for item in loaded],
                      "episode")
    return Dataset(steps, episodes, pd.DataFrame(rows), recosted, profiles, list(notes),
                   {config.label(): config for config in ids})


def _run_rows(entries: list[_Entry]) -> list[dict[str, Any]]:
    """The rows of the runs table."""
    rows = []
    for entry in entries:
        info, raw = entry.item.info, entry.item.raw
        rows.append({
            "config": entry.config.label(), "method": info.method, "profile": entry.profile.name,
            "delta": info.delta, "beta": info.beta, "filter": info.filter, "env": info.env,
            "experiment": info.experiment, "base_seed": info.base_seed,
            "model_sha256": info.model_sha256, "dt_s": info.dt_s, "path": str(info.path),
            "planned_episodes": info.planned_episodes, "episodes": raw.episodes,
            "steps": len(entry.steps.get("step", ())), "truncated": raw.truncated,
            "incomplete_episodes": raw.incomplete_episodes,
            "variant": entry.config.key.variant(),
            "recosted_from": None if entry.source is None else info.profile.name,
            "source_run": -1 if entry.source is None else entry.source,
            **{f"weight_{norm}": float(entry.profile.norm_weights[norm]) for norm in NORM_NAMES},
            **{f"weight_{term.name}": term.weight for term in entry.profile.custom_norms},
        })
    return rows


def _config_columns(rows: list[dict[str, Any]], first: int,
                    dtypes: dict[str, pd.CategoricalDtype], run_index: np.ndarray
                    ) -> dict[str, Any]:
    """Configuration columns of the runs ``rows[run_index]`` (numbered from ``first``)."""
    out: dict[str, Any] = {}
    for name, dtype in dtypes.items():
        code = {value: k for k, value in enumerate(dtype.categories)}
        codes = np.array([code[row[name]] for row in rows], dtype=np.int32)
        out[name] = pd.Categorical.from_codes(codes[run_index], dtype=dtype)
    for name, numeric in NUMERIC_CONFIG.items():
        out[name] = np.array([row[name] for row in rows], dtype=numeric)[run_index]
    out["run"] = (run_index + first).astype(RUN_DTYPE)
    return out


def _frame(rows: list[dict[str, Any]], first: int, dtypes: dict[str, pd.CategoricalDtype],
           parts: list[dict[str, np.ndarray]], length: str) -> pd.DataFrame:
    """Configuration columns plus the concatenated ``parts`` (one per run of ``rows``)."""
    lengths = np.array([len(p[length]) if p else 0 for p in parts], dtype=np.int64)
    run_index = np.repeat(np.arange(len(rows)), lengths)
    # custom terms' columns exist only in the runs of their profile: NaN elsewhere
    names = list(dict.fromkeys(name for p in parts for name in p))
    data = {name: np.concatenate([p[name] if name in p else np.full(len(p[length]), np.nan)
                                  for p in parts if p]) for name in names}
    return pd.DataFrame({**_config_columns(rows, first, dtypes, run_index), **data}, copy=False)
