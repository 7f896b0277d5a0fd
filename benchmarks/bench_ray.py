"""The Ray backend against the local backend on one machine, and what one task sends.

1. Throughput: the same tasks (same seeds, the shipped model) recorded with the local backend
   (``--workers`` processes) and with the Ray backend on a local Ray instance of as many CPUs,
   both with the simulator ``--sim`` (default ``batch``: the batch simulator, as ``scps record``
   runs by default), interleaved, best of ``--repeats``; Ray's start-up is timed apart (a
   cluster is already up). Each arm is checked to run what it claims: in the Ray arm the local
   executors are replaced by a function that fails, in the local arm the Ray executor is, and
   with ``--sim batch`` highway-env's episode loop fails in both; both arms' logs must hold the
   same payloads.
2. Wire size: one episode record as a worker streams it back to the driver (pickled), and the
   object shipped once per run (model, profile, environment files).
3. Scaling estimate: how many episodes per second the driver can take in (unpickle + write one
   episode to its log), against the per-core simulation rate measured in (1): the number of
   cluster cores at which the driver, not the cluster, becomes the limit.

Usage: python benchmarks/bench_ray.py [--episodes 64] [--experiments 2] [--workers 2]
                                      [--sim batch|highway-env]
"""

from __future__ import annotations

import argparse
import pickle
import tempfile
import time
from collections.abc import Callable
from contextlib import ExitStack
from pathlib import Path
from typing import Any
from unittest import mock

from mcap.reader import NonSeekingReader

from record.logs.logfile import LogWriter
from record.runner import ray_backend, run
from record.runner.config import RunConfig, Task, task_path
from record.runner.work import WorkUnit


def payloads(path: Path) -> list[bytes]:
    """Every message payload of a log, in file order."""
    with path.open("rb") as handle:
        return [m.data for _, _, m in NonSeekingReader(handle).iter_messages(log_time_order=False)]


def _forbidden(name: str) -> Callable[..., Any]:
    def fail(*_: Any, **__: Any) -> Any:
        raise AssertionError(f"the {name} was used in the other arm")
    return fail


def timed_arm(backend: str, tasks: list[Task], workers: int, sim: str) -> float:
    """Seconds to record ``tasks`` with ``backend``; the other backend is made to fail."""
    from record.runner import rollout

    with ExitStack() as guards:
        if backend == "ray":
            guards.enter_context(mock.patch.object(run, "local_executor",
                                                   _forbidden("local executor")))
        else:
            guards.enter_context(mock.patch.object(ray_backend, "RayExecutor",
                                                   _forbidden("Ray backend")))
        if sim == "batch":  # Ray workers are other processes: their logs are checked instead
            guards.enter_context(mock.patch.object(rollout, "simulate_episode",
                                                   _forbidden("highway-env episode loop")))
        for task in tasks:
            task.path.unlink(missing_ok=True)
        start = time.perf_counter()
        run.run_tasks(tasks, workers=workers, progress=False, backend=backend, sim=sim)
        return time.perf_counter() - start


def driver_rate(blobs: list[bytes], tmp: Path, task: Task) -> float:
    """Episodes/s the driver takes in: unpickle a streamed record and write it to a log."""
    start = time.perf_counter()
    with LogWriter(tmp / "driver.mcap", run.run_metadata(task, "0" * 64)) as log:
        for blob in blobs:
            log.write_episode(pickle.loads(blob)[1])
    return len(blobs) / (time.perf_counter() - start)


def main() -> None:
    """Run the three measurements and print them."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--episodes", type=int, default=64, help="episodes per experiment")
    parser.add_argument("--experiments", type=int, default=2)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--sim", choices=("batch", "highway-env"), default="batch")
    args = parser.parse_args()
    ray = ray_backend.import_ray()
    config = RunConfig(episodes=args.episodes)
    with tempfile.TemporaryDirectory() as folder:
        tmp = Path(folder)
        arms = {b: [Task(config, k, task_path(tmp / b, config, k)) for k in range(args.experiments)]
                for b in ("local", "ray")}
        start = time.perf_counter()
        ray.init(num_cpus=args.workers, include_dashboard=False, _node_ip_address="127.0.0.1",
                 logging_level="WARNING")
        init_s = time.perf_counter() - start
        best = {b: float("inf") for b in ("local", "ray")}
        for _ in range(args.repeats):  # interleaved: both arms see the same load
            for b in best:
                best[b] = min(best[b], timed_arm(b, arms[b], args.workers, args.sim))
        ray.shutdown()
        for local, remote in zip(arms["local"], arms["ray"], strict=True):
            assert payloads(local.path) == payloads(remote.path), "the arms wrote different logs"
        episodes = args.episodes * args.experiments
        rates = {b: episodes / s for b, s in best.items()}
        print(f"{episodes} episodes, {args.workers} workers, --sim {args.sim}, "
              f"best of {args.repeats}:")
        for backend, rate in rates.items():
            print(f"  {backend:<6} {rate:6.2f} episodes/s")
        print(f"  ray / local = {rates['ray'] / rates['local']:.2f}x "
              f"(Ray start-up, not timed above: {init_s:.1f} s)")

        task = arms["local"][0]
        files = ray_backend.bundle_files([task])
        unit = WorkUnit(tuple((e, task, e) for e in range(args.episodes)), args.sim == "batch")
        streamed = list(ray_backend.simulate_unit(unit, files))[1:]  # after the versions
        blobs = [pickle.dumps(item, protocol=5) for item in streamed]
        per_episode = sum(map(len, blobs)) / len(blobs)
        steps = sum(int(r.summary["length"]) for _, r in streamed) / len(streamed)
        print(f"wire: {per_episode / 1024:.0f} KiB per episode ({steps:.0f} steps) back to the "
              f"driver; {sum(map(len, files.values())) / 1024:.0f} KiB shipped once per run")

        ingest = driver_rate(blobs * 2, tmp, task)
        per_core = rates["local"] / args.workers
        print(f"driver: takes in {ingest:.0f} episodes/s; simulation: {per_core:.2f} episodes/s "
              f"per core -> the driver becomes the limit at about {ingest / per_core:.0f} "
              f"cluster cores ({ingest * per_episode / 2**20:.1f} MiB/s into the driver then)")


if __name__ == "__main__":
    main()
