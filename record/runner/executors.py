"""Executors: who runs the units of work of a recording, streaming each episode back as it ends.

An executor turns :class:`record.runner.work.WorkUnit` objects into ``(position, record)``
pairs, one per job, in whatever order the episodes end; the driver (:mod:`record.runner.run`)
writes each log in episode order. Three executors share that interface (:class:`Executor`):

- :class:`InProcess`: units one after another in this process.
- :class:`ProcessPool`: ``workers`` processes of this machine (started with ``python -m
  record.runner.pool_worker``), one unit at a time each, every finished episode sent back over
  the worker's own pipe at once. A worker that dies (SIGKILL by the OOM killer, a policy calling
  ``os._exit``) closes its pipe: the driver stops with one line naming the worker and its unit,
  and every episode already written stays in its log's ``.partial``. A worker whose driver is
  gone (SIGKILL) exits quietly at its next send or receive.
- :class:`record.runner.ray_backend.RayExecutor`: Ray tasks on a cluster.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from multiprocessing.connection import Connection, wait
from typing import Any, Protocol

from record.logs.logfile import EpisodeRecord
from record.runner.work import WorkUnit, init_worker, run_unit
from scps import numerics
from scps.errors import ScpsError

#: seconds a stopping worker gets to exit before it is killed
STOP_TIMEOUT_S = 5.0

Result = tuple[int, EpisodeRecord]


class WorkerLostError(ScpsError):
    """A worker process died while it simulated a unit."""


class Executor(Protocol):
    """Runs units of work; ``slots`` of them at the same time."""

    #: units run at the same time (how the driver sizes batch units)
    slots: int

    def single_size(self, n_jobs: int) -> int:
        """Jobs per highway-env unit, for a run of ``n_jobs`` jobs."""
        ...

    def results(self, units: Sequence[WorkUnit]) -> Iterator[Result]:
        """Every job's ``(position, record)``, each as soon as its episode ends. Closing the
        iterator stops whatever still runs."""
        ...


class InProcess:
    """Units one after another in this process."""

    slots = 1

    def single_size(self, n_jobs: int) -> int:
        """One job per unit."""
        return 1

    def results(self, units: Sequence[WorkUnit]) -> Iterator[Result]:
        """See :meth:`Executor.results`."""
        init_worker()
        for unit in units:
            yield from run_unit(unit)


def _describe_exit(code: int | None) -> str:
    if code is None:
        return "closed its pipe"
    if code < 0:
        try:
            return f"was killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"was killed by signal {-code}"
    return f"exited with code {code}"


class _Worker:
    """One worker process and its two pipes."""

    def __init__(self, number: int, of: int, fast_sim: bool, runner: str) -> None:
        to_worker_r, to_worker_w = os.pipe()
        from_worker_r, from_worker_w = os.pipe()
        self.number, self.of = number, of
        self.unit: WorkUnit | None = None
        with numerics.workers_inherit():  # the worker starts with this process's numerics
            self.process = subprocess.Popen(
                [sys.executable, "-m", "record.runner.pool_worker", str(to_worker_r),
                 str(from_worker_w)], pass_fds=(to_worker_r, from_worker_w),
                stdin=subprocess.DEVNULL)
        os.close(to_worker_r)
        os.close(from_worker_w)
        self.outbox = Connection(to_worker_w, readable=False)
        self.inbox = Connection(from_worker_r, writable=False)
        self.send(("init", list(sys.path), fast_sim, runner))

    def send(self, message: Any) -> None:
        try:
            self.outbox.send(message)
        except OSError:
            raise self.lost() from None

    def lost(self) -> WorkerLostError:
        """The error of this worker's death (waits briefly for its exit code)."""
        try:
            code: int | None = self.process.wait(timeout=STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            code = None
        doing = f" while simulating {self.unit.describe()}" if self.unit else ""
        return WorkerLostError(f"worker process {self.number} of {self.of} (pid {self.process.pid}) "
                          f"{_describe_exit(code)}{doing}; every episode written before it is "
                          "kept in its log's .partial")

    def stop(self, *, now: bool) -> None:
        """End the process: ask it to exit (``now``: terminate it), then kill it if it lingers."""
        if self.process.poll() is None and not now:
            with contextlib.suppress(OSError):
                self.outbox.send(None)
        for connection in (self.outbox, self.inbox):
            connection.close()
        if now and self.process.poll() is None:
            self.process.terminate()
        try:
            self.process.wait(timeout=STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()


class ProcessPool:
    """``workers`` processes of this machine, one unit at a time each.

    Args:
        workers: processes to start (at most one per unit).
        fast_sim: the driver's :mod:`record.sim.fastsim` state, which the workers copy.
        runner: ``module:function`` the workers run units with (default
            :func:`record.runner.work.run_unit`; tests substitute their own).
    """

    def __init__(self, workers: int, *, fast_sim: bool,
                 runner: str = "record.runner.work:run_unit") -> None:
        self.slots = workers
        self.fast_sim = fast_sim
        self.runner = runner

    def single_size(self, n_jobs: int) -> int:
        """One job per unit: a worker is handed the next episode as soon as it is free."""
        return 1

    def results(self, units: Sequence[WorkUnit]) -> Iterator[Result]:
        """See :meth:`Executor.results`."""
        pending = deque(units)
        count = min(self.slots, len(units))
        workers: list[_Worker] = []
        clean = False
        try:
            for number in range(1, count + 1):
                workers.append(_Worker(number, count, self.fast_sim, self.runner))
            for worker in workers:
                self._assign(worker, pending)
            while any(w.unit is not None for w in workers):
                busy = {w.inbox: w for w in workers if w.unit is not None}
                for inbox in wait(list(busy)):
                    worker = busy[inbox]  # type: ignore[index]
                    yield from self._receive(worker, pending)
            clean = True
        finally:
            for worker in workers:
                worker.stop(now=not clean)

    def _assign(self, worker: _Worker, pending: deque[WorkUnit]) -> None:
        worker.unit = pending.popleft() if pending else None
        if worker.unit is not None:
            worker.send(worker.unit)

    def _receive(self, worker: _Worker, pending: deque[WorkUnit]) -> Iterator[Result]:
        try:
            message = worker.inbox.recv()
        except (EOFError, OSError):
            raise worker.lost() from None
        kind = message[0]
        if kind == "episode":
            yield message[1], message[2]
        elif kind == "done":
            self._assign(worker, pending)
        else:  # ("error", exception)
            raise message[1]


def local_executor(workers: int, *, fast_sim: bool) -> InProcess | ProcessPool:
    """This process for one worker, else a :class:`ProcessPool`."""
    return InProcess() if workers <= 1 else ProcessPool(workers, fast_sim=fast_sim)


def resolve_runner(name: str) -> Callable[[WorkUnit], Iterator[Result]]:
    """The function ``module:function`` names."""
    import importlib

    module, _, function = name.partition(":")
    runner: Callable[[WorkUnit], Iterator[Result]] = getattr(importlib.import_module(module),
                                                             function)
    return runner
