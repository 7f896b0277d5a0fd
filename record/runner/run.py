"""Run recording tasks: one MCAP file per task, written in episode order as episodes arrive.

Tasks are independent (one configuration and experiment, one output file). :func:`run_tasks`
checks every input, skips tasks already complete (:mod:`record.runner.resume`), cuts the
pending tasks' episodes into units of work (:func:`record.runner.work.plan_units`) and hands
them to an executor (:mod:`record.runner.executors`: this process or a pool of processes;
:mod:`record.runner.ray_backend`: Ray). Every episode comes back as soon as it ends, and
:class:`LogSink` writes it as soon as it and every earlier episode of its log are in: several
logs can be open at once, a killed run keeps every episode written so far, and the step
payloads are byte-identical whatever the executor and the number of workers.

The other jobs of a run live beside it: provenance (:mod:`record.runner.provenance`), resume,
the simulator choice and the units (:mod:`record.runner.work`), the summary table
(:mod:`record.runner.summary`); their public names stay importable from here.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from record.logs import metadata
from record.logs.logfile import EpisodeRecord, LogWriter, partial_path
from record.runner.config import BACKENDS, MAX_WORKERS, SIM_CHOICES, RunConfig, Task
from record.runner.executors import Executor, local_executor
from record.runner.provenance import (
    SOURCE_ROOT,
    git_commit,
    metadata_record,
    package_versions,
    run_metadata,
)
from record.runner.resume import configuration_differences, task_status
from record.runner.summary import TaskSummary, summary_table
from record.runner.work import (
    BATCH_ROWS,
    agent_for,
    env_for,
    init_worker,
    plan_units,
    simulate,
    uses_batch,
)
from record.sim.envs import fast_sim_installed, resolve_env
from scps.errors import FieldError, ScpsError
from scps.outputs import check_name_fits, check_unclaimed, refuse_inputs
from scps.profiles import load_profile

__all__ = ["BACKENDS", "BATCH_ROWS", "MAX_WORKERS", "SIM_CHOICES", "SOURCE_ROOT", "LogSink",
           "TaskSummary", "agent_for", "configuration_differences", "git_commit", "init_worker",
           "metadata_record", "package_versions", "record_task", "run_metadata", "run_tasks",
           "simulate", "summary_table", "task_status", "uses_batch", "validate_tasks"]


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
            env = env_for(config.env)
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
    for path in paths:
        check_name_fits(partial_path(path))  # a name too long fails before the work
    return hashes


def check_run_options(*, workers: int, backend: str) -> None:
    """The executor options, checked before anything else.

    Raises:
        FieldError: (``backend``, ``workers``) naming the bad one.
    """
    if backend not in BACKENDS:
        raise FieldError("backend", f"must be one of {', '.join(BACKENDS)}, got {backend!r}")
    limit = MAX_WORKERS if backend == "local" else 1 << 20
    if isinstance(workers, bool) or not isinstance(workers, int) or not 1 <= workers <= limit:
        raise FieldError("workers", f"must be an integer in 1..{limit}"
                         + (" (four per core)" if backend == "local" else "") + f", got {workers!r}")


def make_executor(*, backend: str, workers: int, n_jobs: int,
                  ray_address: str | None) -> Executor:
    """The executor of a run: Ray, this process (one worker, or one job), or a pool."""
    if backend == "ray":
        from record.runner.ray_backend import RayExecutor

        return RayExecutor(workers, ray_address)
    return local_executor(max(1, min(workers, n_jobs)), fast_sim=fast_sim_installed())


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
        progress: show a progress bar (episodes/s and ETA), advanced per episode.
        backend: ``local`` (processes on this machine) or ``ray``
            (:mod:`record.runner.ray_backend`); the logs are the same either way.
        ray_address: the Ray cluster to use (default: start a local instance).
        sim: ``auto`` (:mod:`record.sim.batchsim` where it reproduces the environment,
            highway-env otherwise), ``batch`` or ``highway-env``; the logs are byte-identical
            either way, with either backend.

    Returns:
        One summary per task, in order (``skipped`` for tasks already done).

    Raises:
        ScpsError: bad input (before any output exists), a failing or lost worker (every
            episode written so far stays in its log's ``.partial``).
    """
    check_run_options(workers=workers, backend=backend)
    if backend == "ray":
        from record.runner.ray_backend import import_ray

        import_ray()
    hashes = validate_tasks(tasks)
    for task in tasks:
        uses_batch(task.config.env, sim)  # a bad --sim fails before anything is simulated
    summaries = [TaskSummary(t, skipped=task_status(t, hashes[t.config.agent_name()]) == "done")
                 for t in tasks]
    pending = [s for s in summaries if not s.skipped]
    for summary in pending:  # fail at once if another process records one of our outputs
        check_unclaimed(partial_path(summary.task.path))
    jobs = [(s.task, e) for s in pending for e in range(s.task.config.episodes)]
    if not jobs:
        return summaries
    executor = make_executor(backend=backend, workers=workers, n_jobs=len(jobs),
                             ray_address=ray_address)
    units = plan_units(jobs, sim, slots=executor.slots, single_size=executor.single_size(len(jobs)))
    sink = LogSink(pending, hashes, progress=progress)
    results = executor.results(units)
    try:
        for position, record in results:
            sink.take(position, record)
        sink.finish()
    except BaseException as err:
        sink.abort(err)
        raise
    finally:
        close = getattr(results, "close", None)
        if close:
            close()
    return summaries


@dataclass
class _OpenLog:
    """A log being written: its summary, writer, next episode and the episodes that wait for
    an earlier one."""

    summary: TaskSummary
    model_sha256: str
    writer: LogWriter | None = None
    next_episode: int = 0
    waiting: dict[int, EpisodeRecord] = field(default_factory=dict)


class LogSink:
    """Writes each pending task's log in episode order, each episode as soon as it and every
    earlier episode of that log have arrived (from any executor, in any order).

    A log's file is opened when its first episode arrives and completed when its last is
    written; an episode that arrives twice (a retried unit) is taken once.

    Args:
        pending: the summaries of the tasks to record, in job order.
        hashes: the agent's sha256 per agent name (:func:`validate_tasks`).
        progress: show a progress bar, advanced per arriving episode.
    """

    def __init__(self, pending: Sequence[TaskSummary], hashes: dict[str, str], *,
                 progress: bool) -> None:
        from tqdm import tqdm

        self.logs = [_OpenLog(s, hashes[s.task.config.agent_name()]) for s in pending]
        self.jobs = [(log, e) for log in self.logs for e in range(log.summary.task.config.episodes)]
        self.done = 0
        self.bar = tqdm(total=len(self.jobs), unit="episode", desc="record",
                        disable=not progress, dynamic_ncols=True)

    def take(self, position: int, record: EpisodeRecord) -> None:
        """Job ``position``'s record: write it and every episode of its log it unblocks."""
        log, episode = self.jobs[position]
        if episode < log.next_episode or episode in log.waiting:
            return
        log.waiting[episode] = record
        self.bar.update(1)
        while log.next_episode in log.waiting:
            self._write(log, log.waiting.pop(log.next_episode))

    def _write(self, log: _OpenLog, record: EpisodeRecord) -> None:
        task = log.summary.task
        if log.writer is None:
            log.summary.dt_s = metadata.policy_period_s(resolve_env(task.config.env)[1])
            log.writer = LogWriter(task.path, run_metadata(task, log.model_sha256),
                                   dt_s=log.summary.dt_s)
            log.writer.__enter__()
        log.writer.write_episode(record)
        log.summary.add(record)
        log.next_episode += 1
        if log.next_episode == task.config.episodes:
            writer, log.writer = log.writer, None
            writer.mark_complete()
            writer.__exit__(None, None, None)
            self.done += 1
            self.bar.set_postfix_str(f"{self.done}/{len(self.logs)} logs")

    def finish(self) -> None:
        """Close the bar; every log must be complete.

        Raises:
            ScpsError: an executor ended without every episode (a bug).
        """
        self.bar.close()
        missing = [log.summary.task.path for log in self.logs
                   if log.next_episode < log.summary.task.config.episodes]
        if missing:
            raise ScpsError(f"the run ended without every episode of {missing[0]}")

    def abort(self, err: BaseException) -> None:
        """Close every open log as a readable ``.partial`` (the run failed with ``err``)."""
        self.bar.close()
        for log in self.logs:
            if log.writer is not None:
                writer, log.writer = log.writer, None
                writer.__exit__(type(err), err, err.__traceback__)


def record_task(task: Task) -> TaskSummary:
    """Record one task sequentially in this process (the executor-independent unit of work)."""
    return run_tasks([task], workers=1, progress=False)[0]


def _input_files(config: RunConfig) -> list[Path]:
    """The files a configuration reads: the model, and profile / environment files."""
    named = [Path(config.profile), Path(config.env)]
    return [config.model, *(p for p in named if p.is_file())]


