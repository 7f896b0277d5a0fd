"""Run recording tasks: resume, parallel episodes, one MCAP file per task, a summary.

Tasks are independent (one configuration and experiment, one output file), so any executor can
run them: :func:`record_task` records one task sequentially (what a cluster engine would call);
:func:`run_tasks` is the local executor, which spreads the *episodes* of all pending tasks over
``workers`` processes and writes each file in episode order from the parent, so the step payloads
are byte-identical whatever the number of workers.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import platform
import signal
import subprocess
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from functools import lru_cache
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

from record.logs import metadata
from record.logs.logfile import EpisodeRecord, LogError, LogWriter, partial_path
from record.logs.logread import read_log
from record.runner.config import BACKENDS, MAX_WORKERS, SIM_CHOICES, RunConfig, Task
from record.sim.envs import fast_sim_installed, resolve_env
from scps import numerics
from scps.costs import describe_terms
from scps.errors import FieldError, ScpsError
from scps.outputs import check_unclaimed, refuse_inputs
from scps.profiles import Profile, load_profile

_PACKAGES = ("numpy", "scipy", "torch", "stable-baselines3", "highway-env", "gymnasium", "mcap",
             "protobuf")


# ------------------------------------------------------------------------------ metadata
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


# ------------------------------------------------------------------------------ resume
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


# ------------------------------------------------------------------------------ workers

@lru_cache(maxsize=4)
def _env_for(env_spec: str) -> Any:
    from record.sim.envs import make_env

    return make_env(resolve_env(env_spec)[1])


@lru_cache(maxsize=4)
def _agent_for(model: Path, policy: str, output: str) -> Any:
    from record.agents.policy import load_agent, load_function

    return load_function(policy, output) if policy else load_agent(model)


def agent_for(config: RunConfig) -> Any:
    """The agent of a configuration (cached): its model zip, or its ``--policy`` function."""
    return _agent_for(config.model, config.policy, config.policy_output)


@lru_cache(maxsize=64)
def _supervisor_for(config: RunConfig) -> Any:
    from record.runner.rollout import supervisor_for

    return supervisor_for(config)


def _init_worker(fast_sim: bool | None = None) -> None:
    """Set up a process that simulates episodes.

    Args:
        fast_sim: the driver's fastsim state, for a worker process (which runs highway-env as
            its driver does, also when a Ray worker is reused); None leaves it as it is (the
            driver's own process).
    """
    import torch

    torch.set_num_threads(1)
    if fast_sim is not None:
        from record.sim import fastsim

        (fastsim.install if fast_sim else fastsim.uninstall)()


def _init_pool_worker(fast_sim: bool) -> None:
    """A worker process: one torch thread, highway-env patched as its parent has it
    (``fast_sim``); Ctrl-C is the parent's to handle (it terminates the pool), so a worker never
    prints a KeyboardInterrupt traceback."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _init_worker(fast_sim)


def simulate(job: tuple[Task, int]) -> EpisodeRecord:
    """Simulate episode ``job[1]`` of task ``job[0]`` (cached env, model and supervisor)."""
    from record.runner.rollout import simulate_episode

    task, episode = job
    return simulate_episode(_env_for(task.config.env), agent_for(task.config),
                            _supervisor_for(task.config), task, episode)


def _episode_results(jobs: Sequence[tuple[Task, int]], workers: int,
                     sim: str = "auto") -> Iterator[EpisodeRecord]:
    """Every job's record, in job order: batches where :func:`uses_batch`, else highway-env."""
    groups: list[tuple[bool, list[tuple[Task, int]]]] = []
    for job in jobs:
        batched = uses_batch(job[0].config.env, sim)
        if groups and groups[-1][0] == batched and groups[-1][1][0][0].config.env == job[0].config.env:
            groups[-1][1].append(job)
        else:
            groups.append((batched, [job]))
    if workers <= 1:
        _init_worker()
        for batched, group in groups:
            yield from _batch_results(group) if batched else map(simulate, group)
        return
    context = mp.get_context("spawn")
    with numerics.workers_inherit():  # the workers start with this process's numerics
        pool = context.Pool(workers, initializer=_init_pool_worker,
                            initargs=(fast_sim_installed(),))
    with pool:
        for batched, group in groups:
            if not batched:
                yield from pool.imap(simulate, group, chunksize=1)
                continue
            size = max(1, min(BATCH_ROWS * 4, -(-len(group) // workers)))
            chunks = [group[k:k + size] for k in range(0, len(group), size)]
            for records in pool.imap(simulate_batch_chunk, chunks, chunksize=1):
                yield from records


#: environments stepped together by the batch simulator (per process)
BATCH_ROWS = 64


def uses_batch(env_spec: str, sim: str) -> bool:
    """Whether episodes of ``env_spec`` run in :mod:`record.sim.batchsim` under ``--sim sim``.

    Raises:
        FieldError: (``sim``) an unknown ``sim``, or ``batch`` for an environment it does not
            reproduce.
    """
    from record.sim.batchsim import unsupported_reason
    from record.sim.envs import ENV_ID

    if sim not in SIM_CHOICES:
        raise FieldError("sim", f"must be one of {', '.join(SIM_CHOICES)}, got {sim!r}")
    if sim == "highway-env":
        return False
    reason = unsupported_reason(ENV_ID, resolve_env(env_spec)[1])
    if reason is not None and sim == "batch":
        raise FieldError("sim", f"batch cannot simulate environment {env_spec!r}: {reason}")
    return reason is None


def _batch_results(jobs: Sequence[tuple[Task, int]]) -> Iterator[EpisodeRecord]:
    """Records of jobs of one environment, simulated B at a time in this process."""
    from record.runner.rollout import simulate_batch
    from record.sim.batchsim import BatchHighway
    from record.sim.envs import ENV_ID

    sim = BatchHighway(resolve_env(jobs[0][0].config.env)[1], min(BATCH_ROWS, len(jobs)),
                       env_id=ENV_ID)
    yield from simulate_batch(sim, jobs, lambda task: agent_for(task.config),
                              lambda task: _supervisor_for(task.config))


def simulate_batch_chunk(jobs: list[tuple[Task, int]]) -> list[EpisodeRecord]:
    """The records of a chunk of jobs of one environment (a worker's unit with the batch)."""
    return list(_batch_results(jobs))


# ------------------------------------------------------------------------------ running
@dataclass
class TaskSummary:
    """Totals of one finished task, for the summary table."""

    task: Task
    episodes: int = 0
    steps: int = 0
    collisions: int = 0
    cost: float = 0.0
    speed_sum: float = 0.0
    dt_s: float = 1.0
    skipped: bool = False

    def add(self, record: EpisodeRecord) -> None:
        """Count one episode."""
        self.episodes += 1
        self.steps += int(record.summary["length"])
        self.collisions += int(record.summary["crashed"])
        self.cost += float(record.summary["cost"])
        self.speed_sum += float(record.columns["speed"].sum())


def validate_tasks(tasks: Sequence[Task]) -> dict[str, str]:
    """Check every input before any output exists; return the agent's sha256 per agent name.

    The agent (model zip or policy function) is loaded, checked against its environment
    (action count, observation shape, a supported road) and evaluated once on the
    environment's first observation, so a mismatch or a bad policy output is refused here.
    """
    from record.agents.policy import check_agent_env
    from record.sim.scenes import check_scene_env

    hashes: dict[str, str] = {}
    checked: set[tuple[str, str]] = set()
    for task in tasks:
        config = task.config
        config.validate()
        task.validate_seeds()
        resolve_env(config.env)
        load_profile(config.profile)
        agent = agent_for(config)
        hashes[config.agent_name()] = agent.sha256
        if (config.agent_name(), config.env) not in checked:
            env = _env_for(config.env)
            obs, _ = env.reset(seed=0)
            check_agent_env(agent, env)
            check_scene_env(env)
            agent(obs)  # a policy function's output is checked here, before any output
            checked.add((config.agent_name(), config.env))
    paths = [t.path for t in tasks]
    if len(set(paths)) != len(paths):
        raise ScpsError("two tasks would write the same output file")
    inputs = {p for t in tasks for p in _input_files(t.config)}
    refuse_inputs([q for p in paths for q in (p, partial_path(p))], sorted(inputs))
    return hashes


def _input_files(config: RunConfig) -> list[Path]:
    """The files a configuration reads: the model, and profile / environment files."""
    named = [Path(config.profile), Path(config.env)]
    return [config.model, *(p for p in named if p.is_file())]


def run_tasks(tasks: Sequence[Task], *, workers: int = 1, progress: bool = True,
              backend: str = "local", ray_address: str | None = None,
              sim: str = "auto") -> list[TaskSummary]:
    """Record every task not already complete on disk.

    highway-env runs as the caller has it (worker processes too): wrap the call in
    ``record.sim.fastsim.patched()`` for the bit-exact speed-ups, as ``scps record`` does.

    The numerics are the calling process's (worker processes start with its variables): the
    logs are the same on every x86-64 CPU only if it was started in portable mode, as ``scps
    record`` is (``eval "$(python -m scps.portable)"``, :mod:`scps.numerics`); each log's
    ``numerics`` metadata says whether it was.

    Args:
        tasks: the tasks, each with its own output path.
        workers: processes simulating episodes (1 = in this process), 1..MAX_WORKERS and
            never more than there are episodes to simulate; with ``backend="ray"`` and no
            ``ray_address``, the CPUs of the local Ray instance.
        progress: show a progress bar (episodes/s and ETA).
        backend: ``local`` (processes on this machine) or ``ray`` (:mod:`record.runner.ray_backend`);
            the logs are the same either way.
        ray_address: the Ray cluster to use (default: start a local instance).
        sim: ``auto`` (:mod:`record.sim.batchsim` where it reproduces the environment, highway-env
            otherwise), ``batch`` or ``highway-env``; the logs are byte-identical either way.
            The Ray backend runs highway-env.

    Returns:
        One summary per task, in order (``skipped`` for tasks already done).
    """
    from tqdm import tqdm

    if backend not in BACKENDS:
        raise FieldError("backend", f"must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if backend == "ray" and sim == "batch":
        raise FieldError("sim", "batch is not available with {backend} ray (Ray runs highway-env)",
                         refs=("backend",))
    if backend == "ray":
        from record.runner.ray_backend import import_ray

        import_ray()
    limit = MAX_WORKERS if backend == "local" else 1 << 20
    if isinstance(workers, bool) or not isinstance(workers, int) or not 1 <= workers <= limit:
        raise FieldError("workers", f"must be an integer in 1..{limit}"
                         + (" (four per core)" if backend == "local" else "") + f", got {workers!r}")
    hashes = validate_tasks(tasks)
    for task in tasks:
        uses_batch(task.config.env, sim)  # a bad --sim fails before anything is simulated
    summaries = [TaskSummary(t, skipped=task_status(t, hashes[t.config.agent_name()]) == "done")
                 for t in tasks]
    pending = [s for s in summaries if not s.skipped]
    for summary in pending:  # fail at once if another process records one of our outputs
        check_unclaimed(partial_path(summary.task.path))
    jobs = [(s.task, e) for s in pending for e in range(s.task.config.episodes)]
    bar = tqdm(total=len(jobs), unit="episode", desc="record", disable=not progress,
               dynamic_ncols=True)
    if backend == "ray":
        from record.runner.ray_backend import ray_episode_results

        results = ray_episode_results(jobs, workers=workers, address=ray_address)
    else:
        results = _episode_results(jobs, max(1, min(workers, len(jobs))), sim)
    try:
        for number, summary in enumerate(pending, 1):
            bar.set_postfix_str(f"log {number}/{len(pending)} {summary.task.config.slug()} "
                                f"exp{summary.task.experiment}")
            _record_one(summary, hashes[summary.task.config.agent_name()], results, bar)
    finally:
        bar.close()
        close = getattr(results, "close", None)
        if close:
            close()
    return summaries


def _record_one(summary: TaskSummary, model_sha256: str, results: Iterable[EpisodeRecord],
                bar: Any) -> None:
    task = summary.task
    summary.dt_s = metadata.policy_period_s(resolve_env(task.config.env)[1])
    iterator = iter(results)
    with LogWriter(task.path, run_metadata(task, model_sha256), dt_s=summary.dt_s) as log:
        for _ in range(task.config.episodes):
            record = next(iterator)
            log.write_episode(record)
            summary.add(record)
            bar.update(1)
        log.mark_complete()


def record_task(task: Task) -> TaskSummary:
    """Record one task sequentially in this process (the executor-independent unit of work)."""
    return run_tasks([task], workers=1, progress=False)[0]


def summary_table(summaries: Sequence[TaskSummary]) -> str:
    """A plain-text table per configuration: episodes, steps, collisions per hour, weighted norm
    cost of the executed actions per hour and mean speed, labelled and scaled as the analysis
    tables print them (:mod:`scps.units`: the cost rate in 10² per hour)."""
    from scps.units import COLLISION_RATE, COST_RATE, SPEED, number

    by_config: dict[str, list[TaskSummary]] = {}
    for summary in summaries:
        by_config.setdefault(summary.task.config.slug(), []).append(summary)
    names = [q.header for q in (COLLISION_RATE, COST_RATE, SPEED)]
    widths = [len(name) for name in names]
    header = f"{'configuration':<52} {'episodes':>8} {'steps':>7} " + " ".join(names)
    lines = [header, "-" * len(header)]
    for slug, group in by_config.items():
        done = [s for s in group if not s.skipped]
        if not done:
            lines.append(f"{slug:<52} {'(already recorded: see scps analyze)':>44}")
            continue
        steps = sum(s.steps for s in done)
        hours = steps * done[0].dt_s / 3600.0
        values = (COLLISION_RATE.shown(sum(s.collisions for s in done) / hours),
                  COST_RATE.shown(sum(s.cost for s in done) / hours),
                  SPEED.shown(sum(s.speed_sum for s in done) / steps))
        lines.append(f"{slug:<52} {sum(s.episodes for s in done):>8} {steps:>7} "
                     + " ".join(f"{number(v):>{w}}" for v, w in zip(values, widths, strict=True)))
    return "\n".join(lines)
