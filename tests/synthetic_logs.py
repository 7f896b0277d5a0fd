"""Hand-made SCPS logs: simulator-free episodes, for tests and benchmarks.

:func:`episode_record` builds an episode from a few per-step numbers (actions, ego speed and
lane, the gap to one leading vehicle), so every metric of the analysis can be worked out by hand;
its scene columns are real (the ego and at most one front vehicle), and its constraint / norm
columns are those of :func:`scps.costs.evaluate` on these scenes unless overridden, so re-costing
the log under its own profile reproduces it. :func:`random_episode` builds busy random traffic
(costs evaluated, shaping applied) for benchmarks. :func:`run_metadata` writes the ``scps.run``
record of a configuration the way the recorder does; :func:`write_log` writes the file,
:func:`write_grid` a directory of configurations. :func:`raw_episodes` / :func:`write_raw_log`
copy a log's messages under new metadata without re-encoding them (fast, for big benchmarks).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from record.logs import schema
from record.logs.logfile import EpisodeRecord, LogWriter
from record.logs.schema import ACTION_FIELDS, SCALAR_FIELDS
from record.runner.config import shipped_model_sha256
from record.sim.scenes import ego_lanes, scenes_from_columns
from scps.costs import ACTION_NAMES, CONSTRAINT_NAMES, CostBreakdown, evaluate, front_ttc_s
from scps.profiles import Profile, load_profile

VEHICLE_LENGTH_M = 5.0
LANE_WIDTH_M = 4.0
TARGET_SPEEDS_MPS = (20.0, 25.0, 30.0)
#: synthetic runs claim the shipped DQN, so their configuration names are the paper's ones
#: (``record.runner.config.model_suffix``: any other model adds ``__model<sha8>``)
SYNTHETIC_MODEL_SHA256 = shipped_model_sha256()


def run_metadata(*, method: str = "unsupervised", profile: str = "cautious",
                 env: str = "in-distribution", experiment: int = 0, episodes: int = 1,
                 delta: float = 0.1, beta: float = 0.1, filter: bool = True,
                 base_seed: int = 239, temperature: float = 1.0, sample: bool = False,
                 env_config: Mapping[str, Any] | None = None) -> dict[str, str]:
    """The ``scps.run`` metadata of one synthetic (configuration, experiment), written by the
    recorder's own writer (:func:`record.logs.metadata.write`).

    Args:
        method, profile, delta, beta, filter, base_seed, temperature, sample, episodes: the
            :class:`record.runner.config.RunConfig` fields.
        env: a named environment (``in-distribution``, ``zero-shot``) or any name together
            with ``env_config``.
        experiment: experiment index.
        env_config: highway-env overrides (default: those of the named environment).

    Returns:
        str -> str metadata with every key the recorder writes (a synthetic model digest, no
        package versions, git commit ``synthetic``).
    """
    from record.logs import metadata
    from record.runner.config import RunConfig
    from record.sim.envs import resolve_env
    from scps.costs import describe_terms

    config = RunConfig(env=env, method=method, profile=profile, delta=delta, beta=beta,
                       filter=filter, model=Path("synthetic.zip"), episodes=episodes,
                       base_seed=base_seed, temperature=temperature, sample=sample)
    env_overrides = dict(env_config) if env_config is not None else resolve_env(env)[1]
    prof = load_profile(profile)
    return metadata.write(metadata.RunMetadata(
        config=config, profile=prof, terms=describe_terms(prof), env=Path(env).stem,
        env_config=env_overrides, model_path="synthetic.zip",
        model_sha256=SYNTHETIC_MODEL_SHA256, agent="DQN", experiment=experiment,
        package_versions={}, git_commit="synthetic"))


def _per_step(value: npt.ArrayLike, steps: int, dtype: Any = np.float64) -> np.ndarray:
    return np.broadcast_to(np.asarray(value, dtype=dtype), (steps,)).copy()


def _action_ids(actions: Sequence[int | str]) -> np.ndarray:
    return np.array([ACTION_NAMES.index(a) if isinstance(a, str) else int(a) for a in actions],
                    dtype=np.uint32)


def _scene_columns(vehicles: Sequence[Mapping[str, np.ndarray]], lanes_count: int,
                   ego: np.ndarray) -> dict[str, np.ndarray]:
    """Ragged scene columns from per-step vehicle tables (each field (V_t,))."""
    steps = len(vehicles)
    columns: dict[str, np.ndarray] = {
        "scene_count": np.array([len(v["x_m"]) for v in vehicles], dtype=np.uint32),
        "scene_ego": ego.astype(np.uint32),
        "scene_lanes_count": np.full(steps, lanes_count, dtype=np.uint32),
        "scene_lane_width_m": np.full(steps, LANE_WIDTH_M),
        "scene_vehicle_length_m": np.full(steps, VEHICLE_LENGTH_M),
        "scene_target_speeds_mps": np.tile(TARGET_SPEEDS_MPS, (steps, 1)),
    }
    for f in schema.fields_of(schema.Kind.VEHICLE):
        columns[f"{schema.SCENE_PREFIX}{f.name}"] = np.concatenate(
            [v[f.name] for v in vehicles]).astype(f.dtype)
    return columns


def _vehicle_table(x: npt.ArrayLike, lane: npt.ArrayLike, speed: npt.ArrayLike
                   ) -> dict[str, np.ndarray]:
    lanes = np.asarray(lane, dtype=np.int32)
    return {"x_m": np.asarray(x, dtype=np.float64), "y_m": lanes * LANE_WIDTH_M,
            "vx_mps": np.asarray(speed, dtype=np.float64),
            "speed_mps": np.asarray(speed, dtype=np.float64),
            "heading_rad": np.zeros(len(lanes)), "lane": lanes, "target_lane": lanes}


def _assemble(episode: int, seed: int, scene: dict[str, np.ndarray], costs: CostBreakdown,
              action: np.ndarray, probs: dict[str, np.ndarray], crashed: bool, dt_s: float,
              extra: Mapping[str, npt.ArrayLike]) -> EpisodeRecord:
    """Every step column and the summary of one episode (the recorder's conventions)."""
    steps = len(action)
    speed = np.asarray(extra.get("speed", np.zeros(steps)), dtype=np.float64)
    last = np.arange(steps) == steps - 1
    columns: dict[str, np.ndarray] = {
        "episode": np.full(steps, episode, dtype=np.uint32),
        "step": np.arange(steps, dtype=np.uint32),
        "is_first": np.arange(steps) == 0, "is_last": last, "is_terminal": last & crashed,
        "sim_time_s": np.arange(steps) * dt_s, "beta": np.full(steps, np.nan),
        "kl": np.zeros(steps), "branch": np.zeros(steps, dtype=np.int8), "action": action,
        "reward": np.where(last & crashed, -1.0, 0.4 * np.clip((speed - 20.0) / 10.0, 0, 1)),
        "speed": speed, "crashed": last & crashed,
        "ttc_front": front_ttc_s(scenes_from_columns(scene)), "ego_lane": ego_lanes(scene),
        "seed": np.full(steps, seed, dtype=np.uint64), "truncated": last & (not crashed),
        **probs, "violation": costs.violation, "cost": costs.cost,
        **costs.norms,
    }
    for name in CONSTRAINT_NAMES:
        columns[name] = costs.constraints.get(name, np.zeros((steps, 0)))
    for name, value in extra.items():
        if name != "speed":
            columns[name] = np.asarray(value)
    for name, dtype in SCALAR_FIELDS.items():
        columns[name] = _per_step(columns[name], steps, np.dtype(dtype))
    for name in ACTION_FIELDS:
        columns[name] = np.asarray(columns[name], dtype=np.float64)
    columns["observation"] = np.zeros((steps, 5, 5), dtype=np.float32)
    columns.update(scene)
    rows = np.arange(steps)
    executed = columns["action"].astype(np.int64)
    summary = {
        "episode": episode, "seed": seed, "length": steps, "crashed": bool(crashed),
        "truncated": not crashed, "return": float(columns["reward"].sum()),
        "cost": float(columns["cost"][rows, executed].sum()),
        "violations": int((columns["violation"][rows, executed] > 0).sum()),
        "mean_speed": float(speed.mean()),
    }
    return EpisodeRecord(columns, summary)


def episode_record(episode: int, actions: Sequence[int | str], *,
                   speed_mps: npt.ArrayLike = 25.0, lane: npt.ArrayLike = 3,
                   crashed: bool = False, front_gap_m: npt.ArrayLike = np.inf,
                   front_speed_mps: npt.ArrayLike = 25.0, lanes_count: int = 4,
                   profile: Profile | str = "cautious", seed: int | None = None,
                   dt_s: float = 1.0, overrides: Mapping[str, npt.ArrayLike] | None = None
                   ) -> EpisodeRecord:
    """One hand-made episode of T = len(actions) steps.

    The scene of step t holds the ego (slot 0) driving straight in ``lane[t]`` at
    ``speed_mps[t]`` and, where ``front_gap_m[t]`` is finite, one vehicle ahead in the same lane
    at that bumper-to-bumper gap [m] driving at ``front_speed_mps[t]``. The executed action has
    probability 0.6 in ``probs_shaped`` (the others 0.1), the base and filtered distributions are
    uniform.

    Args:
        episode: episode index.
        actions: (T,) executed actions, ids or names of scps.costs.ACTION_NAMES.
        speed_mps, lane, front_gap_m, front_speed_mps: scalars or (T,) arrays.
        crashed: the episode ends in a collision (its last step has ``crashed``).
        lanes_count: lanes of the road.
        profile: profile of the logged constraint and norm columns.
        seed: reset seed (default the authors' scheme for experiment 0).
        dt_s: policy period [s].
        overrides: step columns to replace after everything was computed, e.g. ``cost`` (T, 5),
            ``SpeedNorm`` (T, 5), ``branch`` (T,), ``ttc_front`` (T,). The summary follows them.

    Returns:
        The :class:`record.logs.logfile.EpisodeRecord`.
    """
    action = _action_ids(actions)
    steps = len(action)
    speed = _per_step(speed_mps, steps)
    lanes = _per_step(lane, steps, np.int32)
    gap, front_speed = _per_step(front_gap_m, steps), _per_step(front_speed_mps, steps)
    x_ego = np.concatenate([[0.0], np.cumsum(speed * dt_s)[:-1]])
    tables = []
    for t in range(steps):
        x, ln, v = [x_ego[t]], [lanes[t]], [speed[t]]
        if np.isfinite(gap[t]):
            x.append(x_ego[t] + VEHICLE_LENGTH_M + gap[t])
            ln.append(lanes[t])
            v.append(front_speed[t])
        tables.append(_vehicle_table(x, ln, v))
    scene = _scene_columns(tables, lanes_count, np.zeros(steps, dtype=np.int64))
    prof = load_profile(profile) if isinstance(profile, str) else profile
    costs = evaluate(scenes_from_columns(scene), prof)
    shaped = np.full((steps, len(ACTION_NAMES)), 0.1)
    shaped[np.arange(steps), action] = 0.6
    uniform = np.full((steps, len(ACTION_NAMES)), 1.0 / len(ACTION_NAMES))
    probs = {"q_values": np.zeros_like(uniform), "probs_base": uniform,
             "probs_filtered": uniform, "probs_shaped": shaped}
    return _assemble(episode, 2_390_000 + episode if seed is None else seed, scene, costs,
                     action, probs, crashed, dt_s, {"speed": speed, **(overrides or {})})


def random_episode(rng: np.random.Generator, episode: int, *, length: int = 25,
                   lanes_count: int = 4, vehicles: int = 20, profile: Profile | str = "cautious",
                   method: str = "adaptive", delta: float = 0.1, beta: float = 0.1,
                   filter: bool = True, crash_probability: float = 0.3) -> EpisodeRecord:
    """One random episode in busy traffic: costs evaluated, the method's shaping applied.

    Args:
        rng: random generator.
        episode: episode index.
        length: steps T.
        lanes_count, vehicles: road and traffic size.
        profile: behaviour profile of the costs.
        method, delta, beta, filter: shaping (scps.shaping.shape) of random Q-values.
        crash_probability: chance that the episode ends in a collision.

    Returns:
        The :class:`record.logs.logfile.EpisodeRecord` (about 0.1 ms per step to build).
    """
    from scps.shaping import shape
    from scps.supervisor import softmax

    speed = rng.choice(TARGET_SPEEDS_MPS, size=length) + rng.normal(0.0, 0.5, size=length)
    x_ego = np.cumsum(speed)
    tables = []
    for t in range(length):
        x = np.concatenate([[x_ego[t]], x_ego[t] + rng.uniform(-40.0, 160.0, vehicles - 1)])
        ln = rng.integers(0, lanes_count, size=vehicles)
        v = np.concatenate([[speed[t]], rng.uniform(18.0, 28.0, vehicles - 1)])
        tables.append(_vehicle_table(x, ln, v))
    scene = _scene_columns(tables, lanes_count, np.zeros(length, dtype=np.int64))
    prof = load_profile(profile) if isinstance(profile, str) else profile
    costs = evaluate(scenes_from_columns(scene), prof)
    q_values = rng.normal(0.0, 1.0, size=(length, len(ACTION_NAMES)))
    base = softmax(q_values, 1.0)
    out = shape(base, cost=costs.cost, violation=costs.violation, method=method, delta=delta,
                beta=beta, filter=filter)
    probs = {"q_values": q_values, "probs_base": base, "probs_filtered": np.asarray(out.filtered),
             "probs_shaped": np.asarray(out.probs)}
    action = np.argmax(out.probs, axis=1).astype(np.uint32)
    extra = {"speed": speed, "beta": out.beta, "kl": out.kl, "branch": out.branch}
    crashed = bool(rng.random() < crash_probability)
    return _assemble(episode, 2_390_000 + episode, scene, costs, action, probs, crashed, 1.0,
                     extra)


def write_log(path: Path, metadata: Mapping[str, str], records: Iterable[EpisodeRecord], *,
              complete: bool = True) -> Path:
    """Write a log with :class:`record.logs.logfile.LogWriter`.

    Args:
        path: final file name.
        metadata: the ``scps.run`` record (:func:`run_metadata`).
        records: the episodes, in order.
        complete: mark the log complete (else it stays ``<path>.partial``, with a footer).

    Returns:
        The path written (``path`` or ``<path>.partial``).
    """
    writer = LogWriter(Path(path), metadata)
    with writer as log:
        for record in records:
            log.write_episode(record)
        if complete:
            log.mark_complete()
    return writer.path if complete else writer.partial


def write_grid(directory: Path, configs: Iterable[Any], *, experiments: int = 2,
               episodes: int = 3, length: tuple[int, int] = (4, 9), vehicles: int = 8,
               seed: int = 0) -> list[Path]:
    """Random-episode logs of several configurations, laid out as ``scps record`` does.

    Args:
        directory: output root (``<root>/<slug>/exp<k>.mcap``).
        configs: :class:`record.runner.config.RunConfig` objects with a named ``env``.
        experiments: experiments per configuration.
        episodes: episodes per experiment.
        length: episode lengths are drawn from [low, high).
        vehicles: vehicles per scene (the ego included).
        seed: random seed (the same seed gives the same files).

    Returns:
        The paths written.
    """
    from record.runner.config import task_path
    from record.sim.envs import resolve_env

    rng = np.random.default_rng(seed)
    paths = []
    for config in configs:
        lanes = int(resolve_env(config.env)[1]["lanes_count"])
        for experiment in range(experiments):
            records = [random_episode(rng, e, length=int(rng.integers(*length)),
                                      lanes_count=lanes, vehicles=vehicles,
                                      profile=config.profile, method=config.method,
                                      delta=config.delta, beta=config.beta,
                                      filter=config.filter)
                       for e in range(episodes)]
            metadata = run_metadata(method=config.method, profile=config.profile,
                                    env=config.env, experiment=experiment, episodes=episodes,
                                    delta=config.delta, beta=config.beta, filter=config.filter)
            paths.append(write_log(task_path(directory, config, experiment), metadata, records))
    return paths


#: one episode's raw payloads: step messages, its SceneColumns message (None in older logs),
#: its Episode message
RawEpisode = tuple[list[bytes], bytes | None, bytes]


def raw_episodes(path: Path) -> list[RawEpisode]:
    """The raw payloads of every episode of a log, in order."""
    from mcap.reader import make_reader

    episodes: list[RawEpisode] = []
    steps: list[bytes] = []
    scene: bytes | None = None
    with path.open("rb") as handle:
        for _, channel, message in make_reader(handle).iter_messages():
            if channel.topic == schema.STEP_TOPIC:
                steps.append(message.data)
            elif channel.topic == schema.SCENE_TOPIC:
                scene = message.data
            elif channel.topic == schema.EPISODE_TOPIC:  # other topics (the road view) are not
                episodes.append((steps, scene, message.data))  # SCPS records: left out
                steps, scene = [], None
    return episodes


def write_raw_log(path: Path, metadata: Mapping[str, str], episodes: Sequence[RawEpisode], *,
                  split: bool = True) -> None:
    """Write ``episodes`` (raw payloads, :func:`raw_episodes`) under new metadata with
    LogWriter's record layout (fast: nothing is re-encoded).

    With ``split`` (LogWriter's layout) each episode's steps, scene columns and summary go into
    separate chunks; without, into one chunk (the layout of the first logs, still readable).
    """
    from mcap.writer import CompressionType, Writer

    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as stream:
        writer = Writer(stream, chunk_size=64 * 1024 * 1024, compression=CompressionType.ZSTD)
        writer.start(profile="scps", library="scps-synth")
        channels = {}
        for topic, message in ((schema.STEP_TOPIC, "Step"), (schema.SCENE_TOPIC, "SceneColumns"),
                               (schema.EPISODE_TOPIC, "Episode")):
            schema_id = writer.register_schema(name=f"{schema.PACKAGE}.{message}",
                                               encoding="protobuf",
                                               data=schema.file_descriptor_set(message))
            channels[topic] = writer.register_channel(topic=topic, message_encoding="protobuf",
                                                      schema_id=schema_id)
        writer.add_metadata(schema.RUN_METADATA,
                            {"schema_version": str(schema.SCHEMA_VERSION), **metadata})
        writer.flush()
        time_ns = 0
        for sequence, (steps, scene, episode) in enumerate(episodes):
            for step in steps:
                writer.add_message(channels[schema.STEP_TOPIC], log_time=time_ns, data=step,
                                   publish_time=time_ns)
                time_ns += 1_000_000_000
            if scene is not None:
                if split:
                    writer.flush()
                writer.add_message(channels[schema.SCENE_TOPIC], log_time=time_ns, data=scene,
                                   publish_time=time_ns, sequence=sequence)
            if split:
                writer.flush()
            writer.add_message(channels[schema.EPISODE_TOPIC], log_time=time_ns, data=episode,
                               publish_time=time_ns, sequence=sequence)
            writer.flush()
        writer.finish()
