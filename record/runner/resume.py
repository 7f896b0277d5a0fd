"""Resume: whether a task's output already holds its complete log, refusing foreign files."""

from __future__ import annotations

import json

from record.logs import metadata
from record.logs.logfile import LogError
from record.logs.logread import read_log
from record.runner.config import Task
from scps import numerics
from scps.errors import ScpsError


def configuration_differences(recorded: metadata.RunMetadata, task: Task,
                              model_sha256: str) -> list[str]:
    """What differs between the configuration a log records and ``task``'s, one
    ``"<field> <recorded> (wanted <value>)"`` per field (the model by content, not by path);
    empty when the log records ``task``."""
    logged = json.loads(recorded.config.to_json())
    wanted = json.loads(task.config.to_json())
    logged.pop("model", None)
    wanted.pop("model", None)
    logged["experiment"], wanted["experiment"] = recorded.experiment, task.experiment
    logged["model_sha256"], wanted["model_sha256"] = recorded.model_sha256, model_sha256
    return [f"{key} {logged.get(key)!r} (wanted {wanted.get(key)!r})"
            for key in sorted(set(logged) | set(wanted)) if logged.get(key) != wanted.get(key)]


def task_status(task: Task, model_sha256: str) -> str:
    """``done`` (a complete log of this configuration exists) or ``todo``.

    Args:
        task: the task.
        model_sha256: sha256 of the task's model file; a log of the same model under another
            path counts as the same configuration.

    Raises:
        ScpsError: the output exists but is not an SCPS log, or records another configuration.
    """
    if not task.path.exists():
        return "todo"
    try:
        contents = read_log(task.path)
        recorded = metadata.parse(contents.metadata, task.path)
    except LogError as err:
        raise ScpsError(f"output {task.path} exists and is not a usable SCPS log ({err}); "
                        "refusing to overwrite it") from None
    differences = configuration_differences(recorded, task, model_sha256)
    if differences:
        raise ScpsError(f"output {task.path} holds another configuration "
                        f"({'; '.join(differences)}); choose another output or remove it")
    other = numerics.differences(numerics.decode(contents.metadata.get("numerics")),
                                 numerics.fingerprint())
    if other:
        raise ScpsError(f"output {task.path} was recorded under other numerics "
                        f"({'; '.join(other)}, recorded vs here); the logs would mix them: "
                        "record to another output, or remove it")
    if len(contents.episodes) != task.config.episodes or contents.truncated:
        raise ScpsError(f"output {task.path} is an incomplete log; remove it to record again")
    return "done"
