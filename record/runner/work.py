"""What a worker runs: the simulator choice, units of work and their streamed episode records.

A :class:`WorkUnit` is a run of consecutive ``(task, episode)`` jobs of one environment, each
tagged with its position in the run's job list; :func:`run_unit` simulates it in this process
(``B`` rows at a time in :mod:`record.sim.batchsim` where :func:`uses_batch`, else one
highway-env episode after another) and yields every ``(position, record)`` as soon as that
episode ends. Every executor (:mod:`record.runner.executors`, :mod:`record.runner.ray_backend`)
runs units through this one function, so the records are the same whoever runs them.
Environments, agents and supervisors are cached per process.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

from record.logs.logfile import EpisodeRecord
from record.runner.config import SIM_CHOICES, RunConfig, Task
from record.sim.envs import resolve_env
from scps.errors import FieldError

#: environments stepped together by the batch simulator (per process)
BATCH_ROWS = 64
#: the most jobs in one batch-simulator unit (a worker's share is split into units this large)
MAX_BATCH_UNIT = 4 * BATCH_ROWS

Job = tuple[Task, int]


# ------------------------------------------------------------------------------ simulator choice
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


# ------------------------------------------------------------------------------ units
@dataclass(frozen=True)
class WorkUnit:
    """Consecutive jobs of one environment, simulated together by one worker.

    Attributes:
        jobs: ``(position in the run's job list, task, episode)`` per job, in order.
        batched: simulate them in the batch simulator (else highway-env, one after another).
    """

    jobs: tuple[tuple[int, Task, int], ...]
    batched: bool

    def describe(self) -> str:
        """The unit's episodes, for messages: ``episodes 3..9 of runs/x/exp0.mcap`` (and so on)."""
        runs: list[tuple[Path, int, int]] = []  # (log, first episode, last episode)
        for _, task, episode in self.jobs:
            if runs and runs[-1][0] == task.path and runs[-1][2] + 1 == episode:
                runs[-1] = (task.path, runs[-1][1], episode)
            else:
                runs.append((task.path, episode, episode))
        shown = [f"episode {a} of {path}" if a == b else f"episodes {a}..{b} of {path}"
                 for path, a, b in runs]
        return ", ".join(shown[:3]) + (f" and {len(shown) - 3} more" if len(shown) > 3 else "")


def plan_units(jobs: Sequence[Job], sim: str, *, slots: int, single_size: int) -> list[WorkUnit]:
    """Cut the run's jobs into units, in job order.

    Args:
        jobs: ``(task, episode)`` pairs in the order the logs are written.
        sim: the ``--sim`` choice (:func:`uses_batch`).
        slots: workers that run units at the same time: the jobs of one batch environment are
            shared out in about ``slots`` units (at most :data:`MAX_BATCH_UNIT` jobs each).
        single_size: jobs per highway-env unit.

    Returns:
        Units that, expanded in order, give back ``jobs`` (with their positions) exactly.
    """
    groups: list[tuple[bool, list[tuple[int, Task, int]]]] = []
    for position, (task, episode) in enumerate(jobs):
        batched = uses_batch(task.config.env, sim)
        if groups and groups[-1][0] == batched and groups[-1][1][0][1].config.env == task.config.env:
            groups[-1][1].append((position, task, episode))
        else:
            groups.append((batched, [(position, task, episode)]))
    units: list[WorkUnit] = []
    for batched, group in groups:
        size = (max(1, min(MAX_BATCH_UNIT, -(-len(group) // max(1, slots)))) if batched
                else max(1, single_size))
        units.extend(WorkUnit(tuple(group[k:k + size]), batched)
                     for k in range(0, len(group), size))
    return units


# ------------------------------------------------------------------------------ caches
@lru_cache(maxsize=4)
def env_for(env_spec: str) -> Any:
    """The highway-env environment of an environment spec (cached)."""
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
def supervisor_of(config: RunConfig) -> Any:
    """The supervisor of a configuration (cached)."""
    from record.runner.rollout import supervisor_for

    return supervisor_for(config)


def init_worker(fast_sim: bool | None = None) -> None:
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


# ------------------------------------------------------------------------------ running a unit
def simulate(job: Job) -> EpisodeRecord:
    """Simulate episode ``job[1]`` of task ``job[0]`` in highway-env (cached env, agent and
    supervisor)."""
    from record.runner.rollout import simulate_episode

    task, episode = job
    return simulate_episode(env_for(task.config.env), agent_for(task.config),
                            supervisor_of(task.config), task, episode)


def run_unit(unit: WorkUnit) -> Iterator[tuple[int, EpisodeRecord]]:
    """Simulate a unit in this process; yield ``(position, record)`` as each episode ends."""
    if not unit.batched:
        for position, task, episode in unit.jobs:
            yield position, simulate((task, episode))
        return
    from record.runner.rollout import simulate_batch_finished
    from record.sim.batchsim import BatchHighway
    from record.sim.envs import ENV_ID

    first = unit.jobs[0][1]
    sim = BatchHighway(resolve_env(first.config.env)[1], min(BATCH_ROWS, len(unit.jobs)),
                       env_id=ENV_ID)
    jobs = [(task, episode) for _, task, episode in unit.jobs]
    for index, record in simulate_batch_finished(sim, jobs, lambda t: agent_for(t.config),
                                                 lambda t: supervisor_of(t.config)):
        yield unit.jobs[index][0], record
