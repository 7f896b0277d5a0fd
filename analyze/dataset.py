"""The results dataset: a compact Parquet copy of a set of logs that ``scps analyze`` reads instead.

A dataset directory (``docs/results-dataset.md`` lists every column) holds:

* ``steps.parquet``: one row per finished step of every log, in log order: the configuration
  columns, the step columns the metrics, tables and figures read (:data:`STEP_COLUMNS`), and
  the executed action's costs re-evaluated under every stored profile
  (``<cost column>__<profile>``, e.g. ``cost_exec__efficient``: the logged value for a run
  recorded under that very profile), since the dataset has no scenes to re-cost;
* ``episodes.parquet``: one row per finished episode (the ``Episode`` summary);
* ``runs.parquet``: one row per log (:data:`RUNS_SCHEMA`);
* ``manifest.json``: format and schema version, the command that wrote it, the common root of
  its inputs, every Parquet file's sha256, the recorded and the stored re-costing profiles (as
  TOML), the loader's notes, and every log's path (relative to the root), configuration, step
  and episode counts and sha256.

:func:`write_dataset` writes it from runs read by :func:`analyze.load.read_runs` (with
``RecostPlan(export=...)``, so every run was re-costed under every stored profile);
:func:`load_dataset` rebuilds the same :class:`analyze.load.LoadedRun` objects from it and
assembles them with :func:`analyze.load.assemble`, so the :class:`analyze.load.Dataset` equals
the logs' one in every column it keeps (same values, dtypes and order) and every table, figure
and JSON number comes out the same. Every float is stored as float64 (exactly as logged).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from analyze.dataset_layout import (
    DATA_FILES,
    EPISODES_FILE,
    MANIFEST,
    RUNS_FILE,
    STEPS_FILE,
)
from analyze.load import (
    COST_COLUMNS,
    NUMERIC_CONFIG,
    RUN_DTYPE,
    STEP_DTYPES,
    STRING_CONFIG,
    UNFILTERED_METHODS,
    Dataset,
    FileState,
    LoadedRun,
    RecostPlan,
    RunInfo,
    assemble,
)
from record.logs.hashing import sha256_file as file_sha256
from record.logs.schema import SUMMARY_FIELDS
from record.runner.config import ConfigKey
from scps.costs import NORM_NAMES
from scps.errors import ScpsError, read_user_file
from scps.outputs import atomic_directory
from scps.profiles import Profile, parse_profile, profile_to_toml

FORMAT = "scps-results-dataset"
SCHEMA_VERSION = 2
#: versions this reader reads: 1 lacks runs.parquet's ``temperature`` and ``sample``
READABLE_VERSIONS = (1, 2)
#: step columns of analyze.load that no metric, table or figure reads: not stored
UNUSED_STEP_COLUMNS = ("is_first", "is_terminal", "sim_time_s", "seed", "truncated")
#: step columns stored, in the loader's order: identifiers and everything analyze.metrics reads
STEP_COLUMNS: tuple[str, ...] = tuple(n for n in STEP_DTYPES if n not in UNUSED_STEP_COLUMNS)
#: continuous columns, written without a Parquet dictionary (it would only make them larger)
CONTINUOUS = ("reward", "speed", "ttc_front", "kl", "beta_solved")
COMPRESSION, COMPRESSION_LEVEL = "zstd", 9
_STRING = pa.dictionary(pa.int32(), pa.string())
#: top-level manifest keys -> their JSON type
_MANIFEST_KEYS: dict[str, tuple[type, str]] = {
    "command": (str, "string"), "root": (str, "string"), "files": (dict, "object"),
    "profiles": (dict, "object"), "recost_profiles": (dict, "object"), "notes": (list, "array"),
    "logs": (list, "array")}


def _arrow(dtype: np.dtype) -> pa.DataType:
    return pa.from_numpy_dtype(dtype)


def _config_fields() -> list[pa.Field]:
    """``run`` and the configuration columns of :mod:`analyze.load` (strings as dictionaries)."""
    return [pa.field("run", _arrow(RUN_DTYPE)), *(pa.field(n, _STRING) for n in STRING_CONFIG),
            *(pa.field(n, _arrow(dtype)) for n, dtype in NUMERIC_CONFIG.items())]


def recost_column(column: str, profile: str) -> str:
    """The steps.parquet column of a COST_COLUMNS entry under a stored profile."""
    return f"{column}__{profile}"


def steps_schema(recost_profiles: Sequence[str]) -> pa.Schema:
    """Columns of steps.parquet for datasets storing costs under ``recost_profiles``."""
    return pa.schema([*_config_fields(),
                      *(pa.field(n, _arrow(STEP_DTYPES[n])) for n in STEP_COLUMNS),
                      *(pa.field(recost_column(c, p), pa.float64())
                        for p in recost_profiles for c in COST_COLUMNS)])


EPISODES_SCHEMA = pa.schema([*_config_fields(), *(pa.field(n, _arrow(np.dtype(dtype)))
                                                  for n, dtype in SUMMARY_FIELDS.items())])
#: runs.parquet: the recorded rows of the loader's runs table, plus the recorder's ``slug`` and
#: the configuration's typed ``temperature`` and ``sample`` (``record.runner.config.ConfigKey``)
RUNS_SCHEMA = pa.schema([
    pa.field("run", _arrow(RUN_DTYPE)),
    *(pa.field(n, pa.string()) for n in ("config", "slug", *STRING_CONFIG[1:], "variant",
                                         "model_sha256", "path")),
    *(pa.field(n, _arrow(dtype)) for n, dtype in NUMERIC_CONFIG.items()),
    *(pa.field(n, pa.int64()) for n in ("base_seed", "planned_episodes", "episodes", "steps",
                                        "incomplete_episodes")),
    pa.field("truncated", pa.bool_()),
    *(pa.field(f"weight_{n}", pa.float64()) for n in NORM_NAMES),
    pa.field("temperature", pa.float64()), pa.field("sample", pa.bool_()),
    pa.field("recorded_filter", pa.bool_())])
#: runs.parquet columns new in version 2 -> their value in version 1 (the paper's settings,
#: temperature 1 and arg-max, which the stored ``slug`` must then confirm); a version 1
#: ``recorded_filter`` is its ``filter`` column
RUN_COLUMNS_SINCE_2: dict[str, Any] = {"temperature": 1.0, "sample": False}
_VERSION_2_COLUMNS = (*RUN_COLUMNS_SINCE_2, "recorded_filter")


def runs_schema(version: int) -> pa.Schema:
    """The columns of runs.parquet in a dataset of schema ``version``."""
    if version >= 2:
        return RUNS_SCHEMA
    return pa.schema([f for f in RUNS_SCHEMA if f.name not in _VERSION_2_COLUMNS])


# ----------------------------------------------------------------------------- writing
def common_root(paths: Sequence[str | os.PathLike[str]]) -> Path:
    """The deepest directory holding every input path (a file counts by its directory)."""
    dirs = [p if p.is_dir() else p.parent for p in map(Path, paths)]
    try:
        return Path(os.path.commonpath(dirs))
    except ValueError:  # relative and absolute paths mixed
        return Path(os.path.commonpath([d.resolve() for d in dirs]))


def _array(values: Any, kind: pa.DataType) -> pa.Array:
    """One column as Arrow: a categorical as a dictionary, strings, or numbers (NaN kept)."""
    if pa.types.is_dictionary(kind):
        categorical = pd.Categorical(values)
        return pa.DictionaryArray.from_arrays(
            pa.array(categorical.codes.astype(np.int32)),
            pa.array([str(c) for c in categorical.categories], pa.string()))
    if pa.types.is_string(kind):
        return pa.array([str(v) for v in values], pa.string())
    return pa.array(np.asarray(values, dtype=kind.to_pandas_dtype()), kind)


def _table(columns: Mapping[str, Any], schema: pa.Schema) -> pa.Table:
    """The table of ``schema`` from name -> values (Series, Categorical or array)."""
    return pa.table([_array(columns[f.name], f.type) for f in schema], schema=schema)


def _costs_under(run: LoadedRun, profile: Profile) -> dict[str, np.ndarray]:
    """COST_COLUMNS of a run's executed actions under ``profile``.

    Raises:
        ValueError: the run was not re-costed under it (read without ``RecostPlan.export``).
    """
    if profile == run.info.profile:
        return {c: run.steps[c] for c in COST_COLUMNS}
    if profile.name not in run.recosted:
        raise ValueError(f"{run.info.path} was not re-costed under {profile.name}: read the "
                         "runs with RecostPlan(export=...)")
    return run.recosted[profile.name]


def _recost_columns(runs: Sequence[LoadedRun], stored: Mapping[str, Profile]
                    ) -> dict[str, np.ndarray]:
    """Every ``<cost column>__<profile>`` column of steps.parquet, over all runs' steps."""
    out = {}
    for name, profile in stored.items():
        parts = [_costs_under(run, profile) for run in runs if run.steps]
        for column in COST_COLUMNS:
            out[recost_column(column, name)] = np.concatenate(
                [part[column] for part in parts]) if parts else np.zeros(0)
    return out


def _profile_texts(profiles: Sequence[Profile]) -> dict[str, str]:
    """Name -> TOML of each distinct profile.

    Raises:
        ScpsError: two different profiles share a name.
    """
    out: dict[str, str] = {}
    for profile in profiles:
        text = profile_to_toml(profile)
        if out.setdefault(profile.name, text) != text:
            raise ScpsError(f"runs recorded under two different profiles named "
                            f"{profile.name!r}: a results dataset holds one profile per name")
    return out


def _encoded(table: pa.Table, dictionary: Sequence[str] | bool) -> bytes:
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, compression=COMPRESSION, compression_level=COMPRESSION_LEVEL,
                   use_dictionary=dictionary)
    return bytes(sink.getvalue().to_pybytes())


def _log_entries(runs_frame: pd.DataFrame, paths: Sequence[str], hashes: Sequence[str]
                 ) -> list[dict[str, Any]]:
    """The manifest's ``logs``: one entry per log, in run order."""
    keys = ("config", "method", "profile", "delta", "beta", "filter", "env", "experiment",
            "steps", "episodes")
    return [{"path": path, **{k: row[k] for k in keys}, "sha256": sha}
            for path, sha, row in zip(paths, hashes, runs_frame.to_dict("records"), strict=True)]


def write_dataset(directory: Path, runs: Sequence[LoadedRun], notes: Sequence[str], *,
                  recost_profiles: Sequence[Profile], root: Path, command: str,
                  logs: Sequence[tuple[str, str]] | None = None,
                  reexported_by: str | None = None) -> dict[str, Any]:
    """Write the results dataset of read runs (module docstring).

    Args:
        directory: the dataset directory, replaced as a set (:func:`scps.outputs.atomic_directory`:
            built beside it and switched in with one rename, so a kill or a full disk leaves
            the previous dataset whole); it may hold only a dataset's files.
        runs: the runs of :func:`analyze.load.read_runs`, read with
            ``RecostPlan(export=recost_profiles)``.
        notes: the notes of ``read_runs`` (shown again when the dataset is analysed).
        recost_profiles: profiles to store the executed actions' costs under (``scps analyze``:
            the shipped ones).
        root: the common root of the inputs (:func:`common_root`); log paths are stored
            relative to it.
        command: the command line that produced the dataset from the logs.
        logs: (path relative to ``root``, sha256) of every run's log, when the runs were not
            read from the logs (a re-export, :func:`reexport`); default: from the files.
        reexported_by: the command line of a re-export (manifest key ``reexported_by``).

    Returns:
        The manifest written.

    Raises:
        ScpsError: ``directory`` holds logs or other files than a dataset's; two different
            recorded profiles share a name.
        ValueError: a run was not re-costed under a profile of ``recost_profiles``.
    """
    if directory.is_dir() and next(directory.rglob("*.mcap*"), None) is not None:
        raise ScpsError(f"{directory} holds logs: write the results dataset to a directory of "
                        "its own")
    from analyze.report import clean

    frames = assemble(runs, RecostPlan(), notes)
    stored = {p.name: p for p in recost_profiles}
    if logs is None:
        paths = [Path(os.path.relpath(run.info.path, root)).as_posix() for run in runs]
        hashes = [file_sha256(run.info.path) for run in runs]
    else:
        paths, hashes = [path for path, _ in logs], [sha for _, sha in logs]
    recorded = frames.runs.assign(run=np.arange(len(runs)), path=paths,
                                  slug=[run.info.slug for run in runs],
                                  temperature=[run.info.key.temperature for run in runs],
                                  sample=[run.info.key.sample for run in runs],
                                  recorded_filter=[run.info.key.filter for run in runs])
    schema = steps_schema(list(stored))
    tables: dict[str, tuple[pa.Table, list[str] | bool]] = {
        STEPS_FILE: (_table({**dict(frames.steps.items()), **_recost_columns(runs, stored)},
                            schema), [n for n in schema.names if n not in CONTINUOUS]),
        EPISODES_FILE: (_table(dict(frames.episodes.items()), EPISODES_SCHEMA), True),
        RUNS_FILE: (_table(dict(recorded.items()), RUNS_SCHEMA), True),
    }
    manifest: dict[str, Any] = {
        "format": FORMAT, "schema_version": SCHEMA_VERSION, "command": command,
        **({"reexported_by": reexported_by} if reexported_by is not None else {}),
        "root": str(root), "files": {},
        "profiles": _profile_texts([run.info.profile for run in runs]),
        "recost_profiles": {name: profile_to_toml(p) for name, p in stored.items()},
        "notes": list(notes), "logs": _log_entries(frames.runs, paths, hashes)}
    with atomic_directory(directory, allowed=(*DATA_FILES, MANIFEST)) as staging:
        for name, (table, dictionary) in tables.items():
            data = _encoded(table, dictionary)
            (staging / name).write_bytes(data)
            manifest["files"][name] = {"sha256": hashlib.sha256(data).hexdigest(),
                                       "rows": table.num_rows, "bytes": len(data)}
        text = json.dumps(clean(manifest), indent=1, allow_nan=False) + "\n"
        (staging / MANIFEST).write_bytes(text.encode("utf-8"))
    return manifest


# ----------------------------------------------------------------------------- reading
def read_manifest(directory: str | os.PathLike[str]) -> dict[str, Any]:
    """The manifest of a dataset directory, checked.

    Raises:
        ScpsError: missing, unreadable or not JSON; not a dataset manifest; another schema
            version; a key missing or of the wrong type.
    """
    path = Path(directory) / MANIFEST
    manifest = read_user_file(path, "results dataset manifest", json.loads, "JSON")
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise ScpsError(f"{path}: not a results dataset manifest (no \"format\": \"{FORMAT}\")")
    version = manifest.get("schema_version")
    if version not in READABLE_VERSIONS:
        raise ScpsError(f"{path}: results dataset schema version {version}; this scps reads "
                        f"versions {', '.join(map(str, READABLE_VERSIONS))} (export the dataset "
                        "again from the logs)")
    for key, (kind, label) in _MANIFEST_KEYS.items():
        if not isinstance(manifest.get(key), kind):
            raise ScpsError(f"{path}: malformed manifest: {key!r} is missing or not a JSON "
                            f"{label}")
    for name in DATA_FILES:
        entry = manifest["files"].get(name)
        if not isinstance(entry, dict) or not isinstance(entry.get("sha256"), str):
            raise ScpsError(f"{path}: malformed manifest: no sha256 of {name}")
    return manifest


def _read_table(directory: Path, name: str, manifest: dict[str, Any], schema: pa.Schema
                ) -> pa.Table:
    """One Parquet file of the dataset, checked against its sha256 and ``schema``.

    Raises:
        ScpsError: missing, changed since the manifest was written, unreadable, or columns
            missing, unexpected or of another type.
    """
    path = directory / name
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ScpsError(f"results dataset {directory}: {name} is missing") from None
    except OSError as err:
        raise ScpsError(f"results dataset {directory}: {name} cannot be read: {err}") from None
    if hashlib.sha256(data).hexdigest() != manifest["files"][name]["sha256"]:
        raise ScpsError(f"results dataset {directory}: {name} does not match the sha256 in "
                        f"{MANIFEST} (changed or corrupt; export the dataset again)")
    try:
        table = pq.read_table(pa.BufferReader(data))
    except (OSError, pa.ArrowException) as err:
        raise ScpsError(f"results dataset {directory}: {name} is not readable Parquet ({err})"
                        ) from None
    _check_columns(f"results dataset {directory}: {name}", table.schema, schema,
                   manifest["schema_version"])
    return table


def _check_columns(what: str, actual: pa.Schema, expected: pa.Schema, version: int) -> None:
    """Raise ScpsError naming every missing, unexpected or mistyped column."""
    problems = []
    missing = [n for n in expected.names if n not in actual.names]
    unexpected = [n for n in actual.names if n not in expected.names]
    wrong = [f"{n} is {actual.field(n).type} (expected {expected.field(n).type})"
             for n in expected.names if n in actual.names
             and actual.field(n).type != expected.field(n).type]
    if missing:
        problems.append("lacks column(s) " + ", ".join(missing))
    if unexpected:
        problems.append("has unexpected column(s) " + ", ".join(unexpected))
    if wrong:
        problems.append("; ".join(wrong))
    if problems:
        raise ScpsError(f"{what} does not match schema version {version}: "
                        + "; ".join(problems))


def _offsets(what: str, run: np.ndarray, counts: Sequence[int]) -> np.ndarray:
    """Row offsets of each run's block in a table whose ``run`` column must follow ``counts``.

    Raises:
        ScpsError: the rows are not the runs' blocks in order, of the runs table's sizes.
    """
    expected = np.repeat(np.arange(len(counts), dtype=RUN_DTYPE), counts)
    if not np.array_equal(run, expected):
        raise ScpsError(f"{what}: its rows do not match {RUNS_FILE} (runs in order, with the "
                        "counts of the runs table)")
    return np.concatenate([[0], np.cumsum(np.asarray(counts, dtype=np.int64))])


def _parse_profiles(directory: Path, texts: Mapping[str, Any], key: str) -> dict[str, Profile]:
    out = {}
    for name, text in texts.items():
        if not isinstance(text, str):
            raise ScpsError(f"results dataset {directory}: {MANIFEST} {key}.{name} is not text")
        out[name] = parse_profile(text, f"{directory / MANIFEST} ({key}.{name})")
    return out


def _config_key(row: dict[str, Any]) -> ConfigKey:
    """The typed configuration of a runs.parquet row.

    A version 1 row lacks ``recorded_filter``; its ``filter`` is the recorder's flag, except for
    a method the filter does not act in (UNFILTERED_METHODS), whose flag some version 1 writers
    replaced by False: there the flag whose key has the stored slug is taken.
    """
    settings = {name: row.get(name, default) for name, default in RUN_COLUMNS_SINCE_2.items()}

    def key(recorded_filter: bool) -> ConfigKey:
        return ConfigKey.of(env=row["env"], method=row["method"], profile=row["profile"],
                            filter=recorded_filter, delta=row["delta"], beta=row["beta"],
                            **settings)

    if "recorded_filter" in row:
        return key(row["recorded_filter"])
    if row["method"] in UNFILTERED_METHODS:
        return next((key(flag) for flag in (True, False) if key(flag).slug() == row["slug"]),
                    key(row["filter"]))
    return key(row["filter"])


def _run_info(row: dict[str, Any], profiles: Mapping[str, Profile], directory: Path) -> RunInfo:
    if row["profile"] not in profiles:
        raise ScpsError(f"results dataset {directory}: profile {row['profile']!r} of "
                        f"{row['path']} is not in {MANIFEST}")
    key = _config_key(row)
    if key.slug() != row["slug"]:
        raise ScpsError(f"results dataset {directory}: {RUNS_FILE} row of {row['path']} records "
                        f"slug {row['slug']!r} but the configuration {key.slug()!r} (a dataset "
                        "of another version: export it again)")
    return RunInfo(path=Path(row["path"]), key=key, profile=profiles[row["profile"]],
                   experiment=row["experiment"], base_seed=row["base_seed"],
                   model_sha256=row["model_sha256"], dt_s=row["dt_s"],
                   planned_episodes=row["planned_episodes"])


def _numpy(table: pa.Table, names: Sequence[str]) -> dict[str, np.ndarray]:
    return {name: table.column(name).to_numpy() for name in names}


def _loaded_runs(directory: Path, manifest: dict[str, Any], tables: Mapping[str, pa.Table],
                 stored: Mapping[str, Profile]) -> list[LoadedRun]:
    """The :class:`LoadedRun` of every log of the dataset (each re-costed under ``stored``)."""
    rows = tables[RUNS_FILE].to_pylist()
    listed = [log.get("path") if isinstance(log, dict) else None for log in manifest["logs"]]
    if [row["path"] for row in rows] != listed or [row["run"] for row in rows] != list(
            range(len(rows))):
        raise ScpsError(f"results dataset {directory}: {RUNS_FILE} does not list the logs of "
                        f"{MANIFEST}")
    profiles = _parse_profiles(directory, manifest["profiles"], "profiles")
    names = [*STEP_COLUMNS, *(recost_column(c, p) for p in stored for c in COST_COLUMNS)]
    steps, summaries = _numpy(tables[STEPS_FILE], names), \
        _numpy(tables[EPISODES_FILE], list(SUMMARY_FIELDS))
    step_at, episode_at = (
        _offsets(f"results dataset {directory}: {name}", tables[name].column("run").to_numpy(),
                 [row[count] for row in rows])
        for name, count in ((STEPS_FILE, "steps"), (EPISODES_FILE, "episodes")))
    out = []
    for k, row in enumerate(rows):
        info = _run_info(row, profiles, directory)
        block = slice(step_at[k], step_at[k + 1])
        raw = FileState(info.path, row["episodes"], row["truncated"], row["incomplete_episodes"],
                        {n: v[episode_at[k]:episode_at[k + 1]] for n, v in summaries.items()})
        run_steps: dict[str, np.ndarray] = {}
        recosted: dict[str, dict[str, np.ndarray]] = {}
        if row["steps"]:
            run_steps = {n: steps[n][block] for n in STEP_COLUMNS}
            recosted = {p: {c: steps[recost_column(c, p)][block] for c in COST_COLUMNS}
                        for p, profile in stored.items() if profile != info.profile}
        out.append(LoadedRun(info, raw, run_steps, recosted))
    return out


def _check_profile(profile: Profile, stored: Mapping[str, Profile]) -> None:
    if stored.get(profile.name) == profile:
        return
    if profile.name in stored:
        raise ScpsError(f"profile {profile.name!r} differs from the {profile.name} profile the "
                        "results dataset stores costs under; re-cost from the logs")
    raise ScpsError(f"profile {profile.name!r}: the dataset stores costs under "
                    f"{', '.join(stored) or 'no profile'} only; re-cost from the logs")


def load_dataset(directory: str | os.PathLike[str], *, profile: Profile | None = None
                 ) -> Dataset:
    """Load a results dataset into the :class:`analyze.load.Dataset` its logs would give.

    The runs of profile-independent methods stand in for other profiles as with
    ``scps analyze`` on the logs (``RecostPlan(stand_ins=<stored profiles>)``).

    Args:
        directory: the dataset directory.
        profile: also re-cost every run under this profile (``--profile``); it must be one the
            dataset stores costs under.

    Returns:
        The dataset: steps with the configuration columns and :data:`STEP_COLUMNS`; log paths
        relative to the manifest's root; the notes of the export.

    Raises:
        ScpsError: a missing, changed or unreadable file, another schema version, columns that
            do not match, inconsistent files, or a profile the dataset has no costs under.
    """
    directory = Path(directory)
    manifest, stored, runs = _read_dataset(directory, profile)
    plan = RecostPlan(every_run=profile, stand_ins=tuple(stored.values()))
    return assemble(runs, plan, [str(note) for note in manifest["notes"]])


def _read_dataset(directory: Path, profile: Profile | None = None
                  ) -> tuple[dict[str, Any], dict[str, Profile], list[LoadedRun]]:
    """(manifest, stored re-costing profiles, runs) of a dataset directory, checked."""
    manifest = read_manifest(directory)
    stored = _parse_profiles(directory, manifest["recost_profiles"], "recost_profiles")
    if profile is not None:
        _check_profile(profile, stored)
    schemas = {STEPS_FILE: steps_schema(list(stored)), EPISODES_FILE: EPISODES_SCHEMA,
               RUNS_FILE: runs_schema(manifest["schema_version"])}
    tables = {name: _read_table(directory, name, manifest, schema)
              for name, schema in schemas.items()}
    return manifest, stored, _loaded_runs(directory, manifest, tables, stored)


def reexport(source: str | os.PathLike[str], directory: str | os.PathLike[str], *,
             command: str) -> dict[str, Any]:
    """Write a results dataset again, from a dataset instead of the logs.

    The runs :func:`load_dataset` rebuilds are written by :func:`write_dataset` with the
    source's stored profiles, root, notes, export command and log hashes: the result is what
    exporting the same logs with this version of scps gives (byte for byte; a change in how
    the loader derives a column, e.g. ``filter``, is the only difference), plus the manifest key
    ``reexported_by``.

    Args:
        source: the dataset directory to read.
        directory: where to write (another directory).
        command: the command line of the re-export.

    Returns:
        The manifest written.

    Raises:
        ScpsError: what :func:`load_dataset` raises; ``directory`` is ``source``.
    """
    source, directory = Path(source), Path(directory)
    if directory.resolve() == source.resolve():
        raise ScpsError(f"{directory} is the dataset being read: re-export to another directory")
    manifest, stored, runs = _read_dataset(source)
    logs = [(str(log["path"]), str(log["sha256"])) for log in manifest["logs"]]
    return write_dataset(directory, runs, [str(n) for n in manifest["notes"]],
                         recost_profiles=list(stored.values()), root=Path(manifest["root"]),
                         command=manifest["command"], logs=logs, reexported_by=command)
