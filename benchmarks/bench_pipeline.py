"""End-to-end ``scps record`` policy steps/s against the batch simulator alone, and each stage's share.

Usage::

    python benchmarks/bench_pipeline.py [--env in-distribution|zero-shot|both] [--batch 64]
                                        [--episodes 128] [--repeats 2]

Arms, interleaved in each repeat so that both see the same machine load (one process, one core):

- ``simulator``: :class:`record.sim.batchsim.BatchHighway` with ``--batch`` rows stepped with
  random actions (a fixed generator), a finished episode reset with the next seed, for as many
  policy steps per row as the recording arm takes (as ``bench_batchsim.py`` times it).
- ``record``: :func:`record.runner.run.run_tasks` on one task of ``--episodes`` episodes
  (supervised with the shipped DQN and the cautious profile, adaptive shaping, every step logged
  to MCAP), with ``--batch`` rows per frame, in this process: what ``scps record --sim batch
  --workers 1`` does.

Reported per environment: both rates, their ratio (goal: at least 75 % at B = 64), and where an
instrumented run of the recording arm spends its time: simulate (stepping and resetting the rows),
observe (the observation and the scene columns of every row), agent (the forward pass), decide
(``Supervisor.decide_batch`` and each row's log fields), encode (episode columns and their
protobuf messages), write (MCAP chunks, zstd, disk) and other (validation, set-up, bookkeeping).

Each arm checks that it runs what it claims: in the simulator arm the supervisor is replaced by a
function that fails; in the recording arm highway-env's episode loop is, and the instrumented run
must see decide_batch calls of ``--batch`` rows and a complete log of ``--episodes`` episodes.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from pathlib import Path
from typing import Any
from unittest import mock

from bench_batchsim import time_batch  # noqa: E402  (benchmarks/bench_batchsim.py)

from record.logs import logfile, view
from record.logs.logread import read_log
from record.runner import rollout, run, work
from record.runner.config import RunConfig, Task
from record.sim.batchsim import BatchHighway
from record.sim.envs import NAMED_ENVS
from scps.supervisor import Supervisor

STAGES = ("simulate", "observe", "agent", "decide", "encode", "write", "other")


def _forbidden(name: str) -> Callable[..., Any]:
    def fail(*_: Any, **__: Any) -> Any:
        raise AssertionError(f"the {name} ran in an arm that claims not to run it")
    return fail


class StageClock:
    """Exclusive wall time per stage of wrapped functions (a nested stage's time is its own)."""

    def __init__(self) -> None:
        self.seconds = dict.fromkeys(STAGES, 0.0)
        self._stack: list[list[Any]] = []  # [stage, start, time of nested stages]
        self.decide_rows: list[int] = []

    def wrap(self, stage: str, func: Callable[..., Any]) -> Callable[..., Any]:
        """``func``, its time counted to ``stage``."""
        def timed(*args: Any, **kwargs: Any) -> Any:
            self._stack.append([stage, time.perf_counter(), 0.0])
            try:
                return func(*args, **kwargs)
            finally:
                name, start, nested = self._stack.pop()
                elapsed = time.perf_counter() - start
                self.seconds[name] += elapsed - nested
                if self._stack:
                    self._stack[-1][2] += elapsed
        return timed

    def wrap_iterator(self, stage: str, func: Callable[..., Iterator[Any]]) -> Callable[..., Any]:
        """A generator function, its items built in full (and timed) before they are used."""
        timed = self.wrap(stage, lambda *a, **k: list(func(*a, **k)))
        return lambda *a, **k: iter(timed(*a, **k))

    def patches(self) -> ExitStack:
        """Every stage's functions wrapped, for the life of the returned stack."""
        stack = ExitStack()

        def patch(owner: Any, name: str, stage: str, iterator: bool = False) -> None:
            original = getattr(owner, name)
            wrapper = (self.wrap_iterator if iterator else self.wrap)(stage, original)
            stack.enter_context(mock.patch.object(owner, name, wrapper))

        patch(BatchHighway, "step", "simulate")
        patch(BatchHighway, "reset", "simulate")
        patch(BatchHighway, "observe", "observe")
        patch(rollout, "batch_scene_columns", "observe")
        patch(rollout, "agent_outputs", "agent")
        original_decide = Supervisor.decide_batch

        def counted(supervisor: Supervisor, scenes: Any, **kwargs: Any) -> Any:
            self.decide_rows.append(len(scenes))
            return original_decide(supervisor, scenes, **kwargs)

        stack.enter_context(mock.patch.object(Supervisor, "decide_batch",
                                              self.wrap("decide", counted)))
        patch(rollout, "decide_row", "decide")
        patch(rollout.EpisodeSteps, "outcome", "encode")
        patch(rollout.EpisodeSteps, "record", "encode")
        patch(logfile, "_step_messages", "encode", iterator=True)
        patch(view, "episode_messages", "encode", iterator=True)
        patch(logfile, "encode_column", "encode")
        patch(logfile.LogWriter, "write_episode", "write")
        return stack


def simulator_arm(env: str, batch: int, steps: int) -> float:
    """Seconds for ``steps`` policy steps in each of ``batch`` rows, random actions."""
    with mock.patch.object(Supervisor, "decide_batch", _forbidden("supervisor")):
        return time_batch(NAMED_ENVS[env], steps, batch)  # bench_batchsim's simulator arm


def record_arm(task: Task, batch: int) -> float:
    """Seconds for ``run_tasks`` to record ``task`` from scratch with ``batch`` rows a frame."""
    task.path.unlink(missing_ok=True)
    with mock.patch.object(work, "BATCH_ROWS", batch), \
            mock.patch.object(rollout, "simulate_episode", _forbidden("highway-env episode loop")):
        start = time.perf_counter()
        run.run_tasks([task], workers=1, progress=False, sim="batch")
        return time.perf_counter() - start


def policy_steps(path: Path) -> int:
    """Policy steps in a complete log."""
    return sum(int(e.length) for e in read_log(path).episodes)


def measure(env: str, batch: int, episodes: int, repeats: int, tmp: Path) -> None:
    """Both arms and the stage shares for one environment; print them."""
    task = Task(RunConfig(env=env, episodes=episodes, sample=False), 0, tmp / f"{env}.mcap")
    record_arm(task, batch)  # warm-up: the agent, profile and env caches, imports
    steps = policy_steps(task.path)
    per_row = -(-steps // batch)
    best = {"simulator": float("inf"), "record": float("inf")}
    for _ in range(repeats):
        best["simulator"] = min(best["simulator"], simulator_arm(env, batch, per_row))
        best["record"] = min(best["record"], record_arm(task, batch))
    sim_rate = per_row * batch / best["simulator"]
    record_rate = steps / best["record"]
    clock = StageClock()
    with clock.patches():
        total = record_arm(task, batch)
    assert clock.decide_rows and max(clock.decide_rows) == min(batch, episodes), \
        "the recording arm did not decide B rows at a time"
    contents = read_log(task.path)
    assert len(contents.episodes) == episodes and not contents.truncated, "incomplete log"
    clock.seconds["other"] = max(0.0, total - sum(clock.seconds.values()))
    print(f"{env}: B = {batch}, {episodes} episodes, {steps} policy steps, best of {repeats}")
    print(f"  simulator alone  {sim_rate:8.0f} policy steps/s")
    print(f"  scps record      {record_rate:8.0f} policy steps/s  "
          f"= {100 * record_rate / sim_rate:.0f} % of the simulator (goal >= 75 %)")
    shares = "  ".join(f"{s} {100 * clock.seconds[s] / total:.0f} %" for s in STAGES)
    print(f"  stages (instrumented run, {total:.2f} s): {shares}")


def main() -> None:
    """Parse the options and run the arms."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--env", choices=("in-distribution", "zero-shot", "both"), default="both")
    parser.add_argument("--batch", type=int, default=64, help="rows per frame (B)")
    parser.add_argument("--episodes", type=int, default=128)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    envs = ("in-distribution", "zero-shot") if args.env == "both" else (args.env,)
    with tempfile.TemporaryDirectory() as folder:
        for env in envs:
            measure(env, args.batch, args.episodes, args.repeats, Path(folder))


if __name__ == "__main__":
    main()
