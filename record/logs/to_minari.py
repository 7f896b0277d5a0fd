"""SCPS logs as a Minari dataset, for offline RL (``scps export minari LOGS... --dataset-id ID``).

One Minari episode per logged episode, built from the log alone through
``minari.create_dataset_from_buffers`` (no environment is created, reset or stepped):

* ``observations`` (T+1, 5, 5) float32: the T logged observations, then the observation after
  the last step. The log does not hold that one (its last step is the last decision), so it is
  re-simulated: the batch simulator resets every episode from its logged seed and replays its
  logged actions, and the export is refused unless the re-simulation gives every logged
  observation, reward, termination and truncation back exactly (``==``).
* ``actions`` (T,) int64, ``rewards`` (T,) float64, ``terminations`` (T,) (the ego crashed),
  ``truncations`` (T,) (the duration was reached), as logged.
* ``infos``, T+1 entries aligned with the observations (Minari's convention; entry t describes
  the decision taken at observation t, the final entry has none): ``q_values``, ``probs_base``,
  ``probs_filtered``, ``probs_shaped``, ``violation``, ``cost`` (T+1, 5) float64; ``beta``,
  ``kl`` (T+1,) float64; ``branch`` (T+1,) integers (``scps.Branch`` codes); ``cost_<term>``
  every active term's (T+1, 5) per-action values, by term name; ``action_mask`` (T+1, 5) bool,
  the permissible set the supervisor's filter takes from the logged violations (all True with
  the filter off); ``has_decision`` (T+1,) bool. The final entry is NaN / -1 / False, and
  ``q_values`` is NaN throughout for agents that give probabilities (PPO, A2C, MaskablePPO).
* the environment spec (highway-env's id with ``config`` = the logged overrides), so that
  ``dataset.recover_environment()`` builds the environment the logs were recorded in.

Minari is an optional dependency (``pip install "scps[minari]"``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from record.logs import metadata as run_metadata
from record.logs.metadata import RunMetadata
from scps.errors import ScpsError

#: per-action (T, 5) info fields, copied from the log's columns of the same name
ACTION_INFOS = ("q_values", "probs_base", "probs_filtered", "probs_shaped", "violation", "cost")
#: per-step float info fields
STEP_INFOS = ("beta", "kl")
#: info key of each term's per-action values: ``cost_<term name>``, flat because Minari 0.5's
#: arrow format does not read nested info dicts back and its hdf5 format splits keys at "/"
COST_PREFIX = "cost_"
#: data formats Minari stores (hdf5 needs h5py)
DATA_FORMATS = ("arrow", "hdf5")


class ExportError(ScpsError):
    """Logs that cannot be exported as asked."""


@dataclass(frozen=True)
class LoggedEpisode:
    """One finished episode's columns, with what the export needs of its log."""

    path: Path
    index: int
    seed: int
    columns: dict[str, np.ndarray]
    terms: tuple[str, ...]
    filter: bool


def env_of(meta: RunMetadata) -> tuple[str, dict[str, Any]]:
    """(highway-env id, config overrides) a log was recorded in: the overrides apply to
    ``highway-fast-v0`` unless the logged environment name is another id of the family."""
    from record.sim.batchsim import ENV_IDS
    from record.sim.envs import ENV_ID

    return (meta.env if meta.env in ENV_IDS else ENV_ID), dict(meta.env_config)


def read_episodes(paths: list[Path]) -> tuple[str, dict[str, Any], list[LoggedEpisode]]:
    """Every finished episode of the logs, which must share one environment.

    Raises:
        ExportError: no finished episode, or logs of different environments.
        LogError: an unreadable log (as ``scps analyze``).
    """
    from record.logs.logread import read_columns

    env: tuple[str, dict[str, Any]] | None = None
    episodes: list[LoggedEpisode] = []
    for path in paths:
        raw, columns = read_columns(path)
        meta = run_metadata.parse(raw.metadata, path)
        this = env_of(meta)
        if env is not None and this != env:
            raise ExportError(f"{path} was recorded in {this[0]} with config {this[1]}, the logs "
                              f"before it in {env[0]} with {env[1]}: a Minari dataset has one "
                              "environment; export them separately")
        env = this
        terms = tuple(t["name"] for t in meta.terms)
        filter_on = meta.config.filter
        ends = np.cumsum([e.length for e in raw.episodes])
        for k, (episode, end) in enumerate(zip(raw.episodes, ends, strict=True)):
            rows = slice(int(end - episode.length), int(end))
            per_step = {name: values[rows] for name, values in columns.items()
                        if not name.startswith("scene_")}
            episodes.append(LoggedEpisode(path, k, int(episode.seed), per_step, terms, filter_on))
    if env is None or not episodes:
        raise ExportError("no finished episode in the logs given")
    return env[0], env[1], episodes


def final_observations(env_id: str, config: dict[str, Any],
                       episodes: list[LoggedEpisode]) -> list[np.ndarray]:
    """The observation after each episode's last step, re-simulated from its seed and actions
    by the batch simulator, which must give back every logged observation, reward, termination
    and truncation exactly.

    Raises:
        ExportError: a configuration the batch simulator does not reproduce, or an episode that
            does not re-simulate to its log (recorded with another simulator build or machine).
    """
    from record.sim.batchsim import BatchHighway, unsupported_reason

    reason = unsupported_reason(env_id, config)
    if reason is not None:
        raise ExportError(f"the final observations are re-simulated by the batch simulator, "
                          f"which cannot simulate this environment: {reason}")
    sim = BatchHighway(config, len(episodes), env_id=env_id)
    obs = sim.reset([e.seed for e in episodes])
    lengths = np.array([len(e.columns["action"]) for e in episodes])
    finals: list[np.ndarray | None] = [None] * len(episodes)
    for step in range(int(lengths.max())):
        alive = lengths > step
        for row in np.flatnonzero(alive):
            _check(episodes[row], "observation", step, obs[row], episodes[row].columns["observation"][step])
        actions = np.array([e.columns["action"][min(step, len(e.columns["action"]) - 1)]
                            for e in episodes], dtype=np.int64)
        obs, reward, terminated, truncated, _ = sim.step(actions)
        for row in np.flatnonzero(alive):
            columns = episodes[row].columns
            _check(episodes[row], "reward", step, reward[row], columns["reward"][step])
            _check(episodes[row], "is_terminal", step, terminated[row], columns["is_terminal"][step])
            _check(episodes[row], "truncated", step, truncated[row], columns["truncated"][step])
            if step == lengths[row] - 1:
                finals[row] = obs[row].copy()
    return [f for f in finals if f is not None]


def _check(episode: LoggedEpisode, name: str, step: int, simulated: Any, logged: Any) -> None:
    if not np.array_equal(np.asarray(simulated), np.asarray(logged)):
        raise ExportError(
            f"{episode.path} episode {episode.index} (seed {episode.seed}) step {step}: the "
            f"re-simulated {name} differs from the logged one, so its final observation cannot "
            "be re-simulated exactly (was it recorded on another kind of machine? see "
            "docs/log-format.md, Reproducibility)")


def episode_buffer(episode: LoggedEpisode, final_observation: np.ndarray, episode_id: int) -> Any:
    """The Minari ``EpisodeBuffer`` of one logged episode (module docstring)."""
    from minari.data_collector import EpisodeBuffer

    from scps.shaping import shape

    c = episode.columns
    n = len(c["action"])

    def padded(values: np.ndarray, fill: Any) -> np.ndarray:
        out = np.full((n + 1, *values.shape[1:]), fill, dtype=values.dtype)
        out[:n] = values
        return out

    def per_action(name: str) -> np.ndarray:
        values = np.asarray(c[name], dtype=np.float64)
        if values.shape[1:] == (0,):  # an agent without Q-values
            values = np.full((n, 5), np.nan)
        return padded(values, np.nan)

    violation = np.asarray(c["violation"], dtype=np.float64)
    permissible = shape(np.full(violation.shape, 1.0 / violation.shape[1]), cost=c["cost"],
                        violation=violation, method="filter", filter=episode.filter).permissible
    infos: dict[str, Any] = {name: per_action(name) for name in ACTION_INFOS}
    infos.update({name: padded(np.asarray(c[name], dtype=np.float64), np.nan) for name in STEP_INFOS})
    infos["branch"] = padded(np.asarray(c["branch"], dtype=np.int8), -1)
    infos.update({f"{COST_PREFIX}{name}": per_action(name) for name in episode.terms})
    infos["action_mask"] = padded(np.asarray(permissible, dtype=bool), False)
    infos["has_decision"] = padded(np.ones(n, dtype=bool), False)
    observations = np.concatenate([c["observation"], final_observation[None]]).astype(np.float32)
    return EpisodeBuffer(id=episode_id, seed=episode.seed, observations=observations,
                         actions=np.asarray(c["action"], dtype=np.int64),
                         rewards=np.asarray(c["reward"], dtype=np.float64),
                         terminations=np.asarray(c["is_terminal"], dtype=bool),
                         truncations=np.asarray(c["truncated"], dtype=bool),
                         infos=_minari_leaves(infos))


def _minari_leaves(infos: dict[str, np.ndarray]) -> dict[str, Any]:
    """1-D arrays as lists (Minari's arrow format records a 1-D array's shape as '' and cannot
    read it back); 2-D arrays stay arrays."""
    return {k: v.tolist() if v.ndim == 1 else v for k, v in infos.items()}


def env_spec(env_id: str, config: dict[str, Any]) -> Any:
    """highway-env's spec of ``env_id`` with ``config`` as its keyword argument."""
    import copy

    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the ids)

    spec = copy.deepcopy(gym.spec(env_id))
    spec.kwargs = {"config": copy.deepcopy(config)}
    return spec


def _spec_carrier(spec: Any) -> Any:
    """What ``create_dataset_from_buffers`` reads of an environment (spec and spaces), without
    building one (highway-env's constructor resets, i.e. simulates, its environment)."""
    import gymnasium as gym

    from record.sim.vector import observation_space

    class LoggedEnvironment(gym.Env):
        """The environment the logs were recorded in, as its spec only: never reset."""

        def __init__(self) -> None:
            self.spec = spec
            self.observation_space = observation_space()
            self.action_space = gym.spaces.Discrete(5)

    return LoggedEnvironment()


def export_minari(paths: list[Path], dataset_id: str, *, data_format: str = "arrow",
                  author: str | None = None, description: str | None = None) -> Any:
    """Write the logs' finished episodes as the Minari dataset ``dataset_id``.

    Everything is read and checked before Minari writes anything; a dataset that fails while
    being written is removed.

    Returns:
        The ``minari.MinariDataset``.

    Raises:
        ExportError: Minari not installed, a dataset id Minari refuses or that exists, logs of
            different environments, an episode that does not re-simulate to its log.
    """
    try:
        import minari
    except ImportError:
        raise ExportError("the Minari export needs minari: pip install 'scps[minari]'") from None
    import importlib.util
    import shutil

    from minari.storage import get_dataset_path

    if data_format not in DATA_FORMATS:
        raise ExportError(f"data format must be one of {', '.join(DATA_FORMATS)}, got {data_format!r}")
    if data_format == "hdf5" and importlib.util.find_spec("h5py") is None:
        raise ExportError("Minari's hdf5 format needs h5py: pip install h5py (or --data-format arrow)")
    env_id, config, episodes = read_episodes(paths)
    finals = final_observations(env_id, config, episodes)
    buffers = [episode_buffer(e, f, i) for i, (e, f) in enumerate(zip(episodes, finals, strict=True))]
    target = Path(get_dataset_path(dataset_id))
    existed = target.exists()
    try:
        return minari.create_dataset_from_buffers(
            dataset_id, buffers, env=_spec_carrier(env_spec(env_id, config)),
            algorithm_name="SCPS-supervised agent (scps record)", author=author,
            description=description or f"{len(buffers)} SCPS-logged episodes of {env_id}",
            data_format=data_format)
    except BaseException as err:
        if not existed:  # no half-written dataset that looks like one
            shutil.rmtree(target, ignore_errors=True)
        if isinstance(err, ValueError | ImportError):
            raise ExportError(f"Minari refused dataset {dataset_id!r}: {err}") from None
        raise
