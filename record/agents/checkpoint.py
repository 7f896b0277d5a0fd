"""Training checkpoints that ``scps train --resume`` restores without unpickling anything.

A checkpoint is three files in ``OUT/checkpoints/``::

    model-<timesteps>.zip          SB3 model zip (weights and optimiser state)
    replay_buffer-<timesteps>.npz  the replay buffer's arrays (numpy, no pickled objects)
    latest.json                    which two files make the checkpoint, their sha256 and size,
                                   the training counters and the run's identity

``latest.json`` is written last, in one rename, and names files that are complete on disk;
the files of the previous checkpoint are deleted only after it. So a run killed at any moment
leaves one consistent checkpoint.

What resume trusts (docs/guarantees.md, "Resume"): only files whose sha256 and size match what
``latest.json`` recorded when this project saved them, and even those are read without
unpickling: the model's tensors with ``torch.load(weights_only=True)`` (SB3's
``set_parameters``, which skips the zip's cloudpickled ``data`` entry), the replay buffer with
``numpy.load(allow_pickle=False)`` into a buffer built afresh, each array's dtype and shape
checked. The model object itself is built anew from the hyper-parameters, never loaded.
Checkpoints of older versions (``latest.zip`` with a pickled ``replay_buffer.pkl``) are refused.
"""

from __future__ import annotations

import json
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from record.logs.hashing import sha256_file
from scps.errors import ScpsError, read_user_file
from scps.outputs import atomic_output, write_text

FORMAT = "scps-train-checkpoint"
VERSION = 1
#: the pointer file: the one checkpoint resume reads
POINTER = "latest.json"
#: files older versions wrote (a pickled replay buffer): never read, refused
LEGACY = ("latest.zip", "replay_buffer.pkl")
#: the replay buffer's arrays a checkpoint holds
BUFFER_ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")
#: the model's counters a checkpoint restores (SB3 attribute names)
COUNTERS = ("num_timesteps", "_n_calls", "_n_updates", "_episode_num")
#: no checkpoint member is decompressed beyond this many bytes (declared sizes checked first)
MAX_MEMBER_BYTES = 1 << 30


def existing(directory: Path) -> Path | None:
    """The checkpoint file in ``directory`` that makes an output "hold a checkpoint"."""
    for name in (POINTER, *LEGACY):
        if (directory / name).exists():
            return directory / name
    return None


def save(model: Any, directory: Path, identity: dict[str, Any]) -> None:
    """Write a checkpoint of ``model`` (module docstring), then drop the previous one.

    Args:
        model: the SB3 DQN being trained.
        directory: ``OUT/checkpoints`` (created).
        identity: the run's identity (what resume must match: the training configuration's
            fields that define the run).
    """
    directory.mkdir(parents=True, exist_ok=True)
    step = int(model.num_timesteps)
    names = {"model": f"model-{step}.zip", "replay_buffer": f"replay_buffer-{step}.npz"}
    with atomic_output(directory / names["model"], follow=False) as temporary:
        model.save(temporary)
    buffer = model.replay_buffer
    arrays = {name: getattr(buffer, name) for name in BUFFER_ARRAYS}
    arrays["pos_full"] = np.array([buffer.pos, int(buffer.full)], dtype=np.int64)
    with atomic_output(directory / names["replay_buffer"], follow=False) as temporary, \
            temporary.open("wb") as handle:
        np.savez(handle, **arrays)
    pointer = {"format": FORMAT, "version": VERSION, "identity": identity,
               "counters": {name: int(getattr(model, name)) for name in COUNTERS},
               "files": {role: {"name": name, "sha256": sha256_file(directory / name),
                                "bytes": (directory / name).stat().st_size}
                         for role, name in names.items()}}
    write_text(directory / POINTER, json.dumps(pointer, indent=1) + "\n", follow=False)
    for stale in [*directory.glob("model-*.zip"), *directory.glob("replay_buffer-*.npz")]:
        if stale.name not in names.values():
            stale.unlink(missing_ok=True)


def read_pointer(directory: Path) -> dict[str, Any]:
    """``latest.json``, checked (format, version, fields and their types).

    Raises:
        ScpsError: missing, not JSON, another format, a missing or mistyped field; a checkpoint
            of an older version (pickled replay buffer), which is never read.
    """
    path = directory / POINTER
    if not path.exists():
        legacy = next((directory / n for n in LEGACY if (directory / n).exists()), None)
        if legacy is not None:
            raise ScpsError(f"{legacy} is a checkpoint of an older scps (its replay buffer is a "
                            "pickle, which --resume never loads); {force} trains anew")
    pointer = read_user_file(path, "checkpoint", json.loads, "JSON")
    if not isinstance(pointer, dict) or pointer.get("format") != FORMAT \
            or pointer.get("version") != VERSION:
        raise ScpsError(f"{path}: not a version-{VERSION} {FORMAT} file")
    files, counters = pointer.get("files"), pointer.get("counters")
    if not isinstance(pointer.get("identity"), dict) or not isinstance(counters, dict) \
            or not isinstance(files, dict):
        raise ScpsError(f"{path}: malformed checkpoint (identity, counters or files missing)")
    for name in COUNTERS:
        value = counters.get(name)
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise ScpsError(f"{path}: malformed checkpoint (counter {name} is {value!r})")
    for role in ("model", "replay_buffer"):
        entry = files.get(role)
        if not isinstance(entry, dict) or not isinstance(entry.get("name"), str) \
                or not isinstance(entry.get("sha256"), str) or not isinstance(entry.get("bytes"), int):
            raise ScpsError(f"{path}: malformed checkpoint (no name, sha256 and size of {role})")
        if Path(entry["name"]).name != entry["name"] or entry["name"].startswith("."):
            raise ScpsError(f"{path}: malformed checkpoint ({role} names {entry['name']!r}, "
                            "not a file of the checkpoint folder)")
    return pointer


def _verified(directory: Path, entry: dict[str, Any]) -> Path:
    """The checkpoint file of ``entry``, after checking its size and sha256.

    Raises:
        ScpsError: missing, a symlink or not a regular file, or changed since it was saved.
    """
    path = directory / entry["name"]
    if path.is_symlink() or not path.is_file():
        raise ScpsError(f"{path}: missing or not a regular file; cannot resume from it")
    if path.stat().st_size != entry["bytes"] or sha256_file(path) != entry["sha256"]:
        raise ScpsError(f"{path} is not the file this run saved (its sha256 differs from "
                        f"{directory / POINTER}); refusing to resume from it")
    return path


def _check_zip_sizes(path: Path) -> None:
    try:
        with zipfile.ZipFile(path) as archive:
            total = sum(info.file_size for info in archive.infolist())
    except zipfile.BadZipFile as err:
        raise ScpsError(f"{path}: not a model zip ({err})") from None
    if total > MAX_MEMBER_BYTES:
        raise ScpsError(f"{path}: its members decompress to {total} bytes, more than "
                        f"{MAX_MEMBER_BYTES}; refusing to load it")


def check(directory: Path, identity: dict[str, Any]) -> tuple[dict[str, Any], Path, Path]:
    """The checkpoint of ``directory``, checked before anything is loaded: (pointer, model zip,
    replay buffer file).

    Raises:
        ScpsError: no valid checkpoint (:func:`read_pointer`), a file changed since it was
            saved, another run's checkpoint (``identity`` differs).
    """
    pointer = read_pointer(directory)
    differences = [f"{key} {pointer['identity'].get(key)!r} (now {value!r})"
                   for key, value in identity.items() if pointer["identity"].get(key) != value]
    if differences:
        raise ScpsError(f"the checkpoint in {directory} is of another run "
                        f"({'; '.join(differences)}); {{force}} trains anew")
    zip_path = _verified(directory, pointer["files"]["model"])
    npz_path = _verified(directory, pointer["files"]["replay_buffer"])
    _check_zip_sizes(zip_path)
    _check_zip_sizes(npz_path)
    return pointer, zip_path, npz_path


def restore(model: Any, directory: Path, identity: dict[str, Any]) -> int:
    """Load the checkpoint of ``directory`` into a freshly built ``model``; return its timestep.

    Raises:
        ScpsError: what :func:`check` raises; arrays that do not fit the model's replay buffer.
    """
    pointer, zip_path, npz_path = check(directory, identity)
    try:
        model.set_parameters(str(zip_path), exact_match=True, device="cpu")
    except (ValueError, RuntimeError, KeyError, OSError) as err:
        raise ScpsError(f"{zip_path}: cannot be loaded into the model: "
                        f"{str(err).splitlines()[0]}") from None
    _restore_buffer(model.replay_buffer, npz_path)
    for name, value in pointer["counters"].items():
        setattr(model, name, value)
    return int(model.num_timesteps)


def _restore_buffer(buffer: Any, path: Path) -> None:
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in (*BUFFER_ARRAYS, "pos_full")}
    except (ValueError, KeyError, OSError, zipfile.BadZipFile) as err:
        raise ScpsError(f"{path}: not a replay buffer of this project ({err})") from None
    for name in BUFFER_ARRAYS:
        expected = getattr(buffer, name)
        if arrays[name].dtype != expected.dtype or arrays[name].shape != expected.shape:
            raise ScpsError(f"{path}: {name} is {arrays[name].dtype}{list(arrays[name].shape)}, "
                            f"the model's replay buffer takes {expected.dtype}"
                            f"{list(expected.shape)}")
    pos, full = (int(v) for v in arrays["pos_full"]) if arrays["pos_full"].shape == (2,) else (-1, 0)
    if not 0 <= pos < buffer.buffer_size or full not in (0, 1):
        raise ScpsError(f"{path}: replay buffer position {pos} / full {full} out of range")
    for name in BUFFER_ARRAYS:
        getattr(buffer, name)[...] = arrays[name]
    buffer.pos, buffer.full = pos, bool(full)


def remove_all(directory: Path) -> None:
    """Delete every checkpoint file of ``directory`` (``--force``)."""
    for pattern in (POINTER, *LEGACY, "model-*.zip", "replay_buffer-*.npz"):
        for path in directory.glob(pattern):
            path.unlink(missing_ok=True)
    if directory.is_dir() and not any(directory.iterdir()):
        os.rmdir(directory)
