"""Provenance of a recording: the project's git commit, the package versions that determine a
log, and the ``scps.run`` metadata record every log starts with."""

from __future__ import annotations

import json
import platform
import subprocess
from functools import lru_cache
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

from record.logs import metadata
from record.runner.config import RunConfig, Task
from record.runner.work import agent_for
from record.sim.envs import resolve_env
from scps import numerics
from scps.costs import describe_terms
from scps.profiles import Profile, load_profile

_PACKAGES = ("numpy", "scipy", "torch", "stable-baselines3", "highway-env", "gymnasium", "mcap",
             "protobuf")


#: the folder holding the ``record`` package: a git checkout's root when run from one
SOURCE_ROOT = Path(__file__).resolve().parents[2]


def _git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=SOURCE_ROOT, capture_output=True, text=True,
                          check=True, timeout=5).stdout.strip()


@lru_cache(maxsize=1)
def git_commit() -> str:
    """The project's git commit, ``+dirty`` if modified; ``unknown`` when the code does not run
    from a checkout (an installed wheel, even one inside some other git repository)."""
    try:
        if Path(_git("rev-parse", "--show-toplevel")).resolve() != SOURCE_ROOT:
            return "unknown"
        commit = _git("rev-parse", "HEAD")
        dirty = _git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return commit + ("+dirty" if dirty else "")


def package_versions() -> dict[str, str]:
    """Versions of the packages that determine a recording."""
    versions = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            versions[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def run_metadata(task: Task, model_sha256: str) -> dict[str, str]:
    """The ``scps.run`` metadata record of one task (all values strings)."""
    env_name, env_config = resolve_env(task.config.env)
    return metadata_record(task.config, task.experiment, model_sha256,
                           profile=load_profile(task.config.profile), env_name=env_name,
                           env_config=env_config, agent=agent_for(task.config).algorithm)


def metadata_record(config: RunConfig, experiment: int, model_sha256: str, *, profile: Profile,
                    env_name: str, env_config: dict[str, Any], agent: str) -> dict[str, str]:
    """The ``scps.run`` metadata record of a recording (:func:`record.logs.metadata.write`).

    Args:
        config: the configuration (its ``profile`` and ``env`` fields are only names here).
        experiment: the experiment index.
        model_sha256: sha256 of the agent.
        profile: the profile the costs are computed under.
        env_name: the environment's short name.
        env_config: the highway-env configuration (overrides, or a live env's full config).
        agent: the agent's algorithm (``DQN``, ``PPO``, ..., ``function``).
    """
    return metadata.write(metadata.RunMetadata(
        config=config, profile=profile, terms=describe_terms(profile), env=env_name,
        env_config=json.loads(json.dumps(env_config, default=str)),
        model_path=config.agent_name(), model_sha256=model_sha256, agent=agent,
        experiment=experiment, package_versions=package_versions(), git_commit=git_commit(),
        numerics=numerics.fingerprint()))
