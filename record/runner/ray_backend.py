"""The Ray backend of ``scps record``: episodes simulated as Ray tasks, logs written by the driver.

The driver keeps everything that touches the output files (claims, ``.partial`` naming, episode
order, finalising), exactly as the local backend does; Ray only replaces the pool of processes
that turns ``(task, episode)`` jobs into :class:`record.logs.logfile.EpisodeRecord` objects. So a log
written through Ray holds the same message payloads as one written locally, and a driver killed
mid-grid resumes like the local backend.

What travels to the workers: one object in Ray's object store (``ray.put``, once per run) holding
the bytes of every model, profile and environment file the tasks name, so workers need no shared
filesystem; each worker writes them to its user's private folder (:func:`cache_folder`,
0700, owner checked) under their sha256, and checks the sha256 of a cached file every time before
using it, so a file planted or changed there is never used. Shipped profile and environment
names travel as names (every worker has the same ``scps`` installed). A profile whose custom
terms import Python modules needs those modules importable on the workers too (installed, or
Ray's ``runtime_env``): they are code, not data.

Jobs are cut into units (:func:`record.runner.work.plan_units`): up to a few hundred episodes of
one environment for the batch simulator, consecutive episodes for highway-env, so the scheduling
cost is amortised. Each unit is one Ray generator task that streams back every episode as it
ends (a log reaches its file as it would locally); at most ``2 x CPUs`` units are in flight. A
worker that dies mid-unit is retried by Ray (``max_retries``); the unit is recomputed from its
seeds, and an episode that arrives twice is taken once, so nothing is lost or duplicated.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import signal
import socket
import stat
import tempfile
import threading
from collections import deque
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from record.logs.logfile import EpisodeRecord
from record.runner.config import RunConfig, Task
from record.runner.work import WorkUnit
from record.sim.envs import NAMED_ENVS
from scps.errors import ScpsError
from scps.profiles import shipped_profiles

#: how often Ray re-runs a chunk whose worker process died
MAX_RETRIES = 3
#: chunks in flight per CPU of the cluster
IN_FLIGHT_PER_CPU = 2
INSTALL_HINT = "the Ray backend needs Ray: pip install 'scps[ray]' (in a checkout: pip install -e \".[ray]\")"

def chunk_size(n_jobs: int, cpus: int) -> int:
    """Episodes per highway-env unit: about four units per CPU, so the cluster stays busy to
    the end."""
    return max(1, -(-n_jobs // (4 * max(1, cpus))))


# ------------------------------------------------------------------------------ files to ship
def bundle_files(tasks: Sequence[Task]) -> dict[str, bytes]:
    """The bytes of every model, profile and environment file the tasks name, by driver path."""
    files: dict[str, bytes] = {}
    for task in tasks:
        config = task.config
        paths = [str(config.model)]
        if config.profile not in shipped_profiles():
            paths.append(config.profile)
        if config.env not in NAMED_ENVS:
            paths.append(config.env)
        for path in paths:
            if path not in files:
                files[path] = Path(path).read_bytes()
    return files


def cache_folder() -> Path:
    """This user's private folder of shipped files on a worker: ``$TMPDIR/scps-ray-<uid>``,
    created 0700; an existing one must be a directory (not a symlink) owned by this user that
    no one else can write or read.

    Raises:
        ScpsError: the folder exists but is not private to this user (on a shared /tmp another
            user could have planted files in it).
    """
    folder = Path(tempfile.gettempdir()) / f"scps-ray-{os.getuid()}"
    with contextlib.suppress(FileExistsError):
        os.mkdir(folder, 0o700)
    info = os.lstat(folder)
    if not stat.S_ISDIR(info.st_mode) or info.st_uid != os.getuid() or info.st_mode & 0o077:
        what = ("a symlink" if stat.S_ISLNK(info.st_mode) else
                "not a directory" if not stat.S_ISDIR(info.st_mode) else
                f"owned by uid {info.st_uid}" if info.st_uid != os.getuid() else
                f"mode {stat.S_IMODE(info.st_mode):04o}")
        raise ScpsError(f"Ray worker cache {folder} is {what}, not a folder private to uid "
                        f"{os.getuid()} (0700); refusing to use it (remove it)")
    return folder


def _holds(path: Path, digest: str) -> bool:
    """Whether ``path`` is a regular file (not a symlink) whose sha256 is ``digest``."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    except OSError:
        return False
    with os.fdopen(fd, "rb") as handle:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            return False
        found = hashlib.sha256()
        for block in iter(lambda: handle.read(1 << 20), b""):
            found.update(block)
    return found.hexdigest() == digest


def _materialise(name: str, data: bytes) -> str:
    """This worker's copy of a shipped file, in :func:`cache_folder` under its sha256 (keeping
    the file name's suffix). A cached file is used only if its content has that sha256 (checked
    every time); otherwise it is written anew (random temporary name, one rename)."""
    digest = hashlib.sha256(data).hexdigest()
    folder = cache_folder()
    target = folder / f"{digest}{Path(name).suffix}"
    if not _holds(target, digest):
        fd, partial = tempfile.mkstemp(dir=folder, prefix=f".{digest}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as handle:
                handle.write(data)
            os.replace(partial, target)
        except BaseException:
            Path(partial).unlink(missing_ok=True)
            raise
    return str(target)


def localise(config: RunConfig, files: dict[str, bytes]) -> RunConfig:
    """The configuration with every shipped file replaced by this worker's copy of it."""
    def local(value: str) -> str:
        return _materialise(value, files[value]) if value in files else value

    return config.with_(model=Path(local(str(config.model))), profile=local(config.profile),
                        env=local(config.env))


def simulate_unit(unit: WorkUnit, files: dict[str, bytes],
                  fast_sim: bool = False) -> Iterator[Any]:
    """Simulate one unit on this worker (highway-env patched by ``record.sim.fastsim`` as the
    driver has it: ``fast_sim``): first yield the worker's package versions, then every
    ``(position, record)`` as its episode ends (a Ray generator task)."""
    from record.runner.provenance import package_versions
    from record.runner.work import init_worker, run_unit

    init_worker(fast_sim)
    yield {**package_versions(), **numeric_identity()}
    local = {}
    for _, task, _ in unit.jobs:
        if task not in local:
            local[task] = Task(localise(task.config, files), task.experiment, task.path)
    yield from run_unit(WorkUnit(tuple((p, local[t], e) for p, t, e in unit.jobs), unit.batched))


def numeric_identity() -> dict[str, str]:
    """This process's numeric identity (:func:`scps.numerics.identity`), as ``numerics.<field>``
    entries checked between the workers and the driver like the package versions."""
    from scps import numerics

    return {f"numerics.{k}": v for k, v in numerics.identity(numerics.fingerprint()).items()}


# ------------------------------------------------------------------------------ driver
def import_ray() -> Any:
    """``import ray``, or one line saying how to install it."""
    try:
        import ray
    except ImportError:
        raise ScpsError(INSTALL_HINT) from None
    return ray


#: what an HTTP/2 (gRPC) client sends first: the connection preface and an empty SETTINGS frame
_HTTP2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes([0, 0, 0, 4, 0, 0, 0, 0, 0])


def check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """Fail in seconds, not minutes, when nothing answers at a ``[ray://]host:port`` address.

    Ray itself retries an unreachable head for a long time, and waits with no end on a TCP
    listener that never speaks; both of Ray's endpoints (the GCS and the Ray client server) are
    gRPC servers, which send their HTTP/2 SETTINGS frame as soon as a connection opens, so an
    address that sends nothing within ``timeout_s`` is refused here. ``auto`` (the address of
    the cluster this machine belongs to) is left to Ray.

    Raises:
        ScpsError: a malformed address, nothing listening, or a listener that does not answer.
    """
    if address == "auto":
        return
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        raise ScpsError(f"Ray address {address!r} is not [ray://]HOST:PORT or auto")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout_s) as connection:
            connection.sendall(_HTTP2_PREFACE)
            answer = connection.recv(9)
    except TimeoutError:
        raise ScpsError(f"the Ray cluster at {address!r} does not answer: a connection opens "
                        f"but nothing comes back within {timeout_s:g} s") from None
    except OSError as err:
        raise ScpsError(f"cannot reach the Ray cluster at {address!r}: {err}") from None
    if not answer:
        raise ScpsError(f"the Ray cluster at {address!r} closed the connection without an answer")


def _start(ray: Any, address: str | None, workers: int) -> bool:
    """Connect to ``address`` or start a local instance with ``workers`` CPUs; True if started."""
    if ray.is_initialized():
        return False
    from scps import numerics

    # the workers start with the driver's numeric variables (portable mode, or not)
    options: dict[str, Any] = {"logging_level": logging.WARNING, "log_to_driver": True,
                               "configure_logging": True,
                               "runtime_env": {"env_vars": numerics.worker_environment()}}
    if address:
        check_reachable(address)
    handlers = _signal_handlers()
    try:
        if address:
            ray.init(address=address, **options)
        else:
            ray.init(num_cpus=workers, include_dashboard=False, _node_ip_address="127.0.0.1",
                     **options)
    except (ConnectionError, RuntimeError, ValueError) as err:
        where = f"the Ray cluster at {address!r}" if address else "a local Ray instance"
        raise ScpsError(f"cannot start or reach {where}: {str(err).splitlines()[0]}") from None
    finally:
        _restore(handlers)
    return True


def _signal_handlers() -> dict[int, Any]:
    """This process's SIGINT and SIGTERM handlers (in the main thread; empty elsewhere)."""
    if threading.current_thread() is not threading.main_thread():
        return {}
    return {signum: signal.getsignal(signum) for signum in (signal.SIGINT, signal.SIGTERM)}


def _restore(handlers: dict[int, Any]) -> None:
    """Put back the handlers ``ray.init`` replaced: its SIGTERM handler exits at once (and its
    C++ one prints a stack dump), where ``scps`` turns SIGTERM into a clean stop, exit 143."""
    for signum, handler in handlers.items():
        if handler is not None:
            signal.signal(signum, handler)


def _check_versions(worker: dict[str, str], driver: dict[str, str]) -> None:
    different = {k: (worker.get(k), v) for k, v in driver.items() if worker.get(k) != v}
    if different:
        listed = ", ".join(f"{k} {w} on a worker but {d} here" for k, (w, d) in different.items())
        raise ScpsError(f"Ray workers run other package versions or numerics than the driver "
                        f"({listed}); "
                        "the logs would not be reproducible")


def _get(ray: Any, ref: Any, unit: WorkUnit) -> Any:
    try:
        return ray.get(ref)
    except ray.exceptions.RayTaskError as err:
        cause = err.cause if isinstance(err.cause, Exception) else err
        if isinstance(cause, ScpsError):
            raise ScpsError(str(cause)) from None
        raise ScpsError(f"a Ray task failed on {unit.describe()}: "
                        f"{type(cause).__name__}: {cause}") from None
    except ray.exceptions.RayError as err:
        raise ScpsError(f"Ray lost the task for {unit.describe()} after {MAX_RETRIES} retries: "
                        f"{str(err).splitlines()[0]}") from None


class RayExecutor:
    """Units as Ray generator tasks (:class:`record.runner.executors.Executor`).

    Ray is started (or reached) on construction, so a run that cannot get a cluster stops
    before any output file exists (and before any progress bar).

    Args:
        workers: CPUs of the local Ray instance started when ``address`` is None.
        address: an existing cluster (``ray://host:10001``, ``host:6379`` or ``auto``).

    Raises:
        ScpsError: Ray missing or unreachable.
    """

    def __init__(self, workers: int, address: str | None = None) -> None:
        self.ray = import_ray()
        self.started = _start(self.ray, address, workers)
        self.slots = max(1, int(self.ray.cluster_resources().get("CPU", workers)))
        self._closed = False

    def single_size(self, n_jobs: int) -> int:
        """Jobs per highway-env unit: about four units per CPU (:func:`chunk_size`)."""
        return chunk_size(n_jobs, self.slots)

    def results(self, units: Sequence[WorkUnit]) -> Iterator[tuple[int, EpisodeRecord]]:
        """See :meth:`record.runner.executors.Executor.results`.

        Raises:
            ScpsError: a task failing, mismatched worker packages.
        """
        from record.runner.provenance import package_versions
        from record.sim.envs import fast_sim_installed

        ray = self.ray
        in_flight: dict[Any, WorkUnit] = {}
        try:
            files_ref = ray.put(bundle_files([task for unit in units for _, task, _ in unit.jobs]))
            remote = ray.remote(num_cpus=1, max_retries=MAX_RETRIES)(simulate_unit)
            pending = deque(units)
            driver = {**package_versions(), **numeric_identity()}
            fast_sim = fast_sim_installed()
            seen: set[int] = set()
            while pending or in_flight:
                while pending and len(in_flight) < IN_FLIGHT_PER_CPU * self.slots:
                    unit = pending.popleft()
                    in_flight[remote.remote(unit, files_ref, fast_sim)] = unit
                # a timeout, so that a signal is handled within a second
                ready, _ = ray.wait(list(in_flight), num_returns=1, timeout=1.0)
                for generator in ready:
                    unit = in_flight[generator]
                    try:
                        ref = next(generator)
                    except StopIteration:
                        del in_flight[generator]
                        continue
                    value = _get(ray, ref, unit)
                    if isinstance(value, dict):
                        _check_versions(value, driver)
                    elif value[0] not in seen:  # a retried unit sends its episodes again
                        seen.add(value[0])
                        yield value
        finally:
            for generator in in_flight:
                with contextlib.suppress(Exception):  # already finished or gone
                    ray.cancel(generator, force=True)
            self.close()

    def close(self) -> None:
        """Shut down the Ray instance this executor started (once)."""
        if self.started and not self._closed:
            self._closed = True
            self.ray.shutdown()
