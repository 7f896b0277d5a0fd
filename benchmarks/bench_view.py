"""Cost of the road view topics (record.logs.view) in a log: file size and time, against the same log
without them, measured in the same run.

1. Writer: the shipped fixture log's episodes written again with and without the view
   (``LogWriter(view=...)``), in turn, best of ``--rounds``: file size ratio and write time.
2. Recording: the same episodes (same seeds) simulated and logged with and without the view,
   in turn, best of ``--rounds``: recording time ratio. The extra write time per step of (1)
   over the recording time per step of (2) is printed too (less noisy than the ratio of (2)).

Each arm is checked to do what it claims: the file with the view has its two channels and the
other none, and both read back to identical step columns.

Usage: python benchmarks/bench_view.py [--rounds 5] [--episodes 3]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from record.agents.policy import load_policy
from record.logs import view
from record.logs.logfile import EpisodeRecord, LogWriter
from record.logs.logread import episode_records, read_columns, read_log
from record.runner.config import DEFAULT_MODEL, RunConfig, Task
from record.runner.rollout import simulate_episode, supervisor_for
from record.runner.run import run_metadata
from record.sim.envs import IN_DISTRIBUTION, make_env

FIXTURE = Path(__file__).resolve().parent.parent / "tests" / "fixtures" / \
    "in-distribution_adaptive_cautious_3ep.mcap"


def write(path: Path, metadata: dict[str, str], records: list[EpisodeRecord],
          with_view: bool) -> float:
    """Seconds to write ``records`` to ``path`` (replacing an earlier round's file: the writer
    refuses to overwrite a log)."""
    path.unlink(missing_ok=True)
    start = time.perf_counter()
    with LogWriter(path, metadata, view=with_view) as log:
        for record in records:
            log.write_episode(record)
        log.mark_complete()
    return time.perf_counter() - start


def topics(path: Path) -> set[str]:
    with path.open("rb") as handle:
        summary = make_reader(handle).get_summary()
    assert summary is not None
    return {channel.topic for channel in summary.channels.values()}


def check_arms(plain: Path, viewed: Path) -> None:
    """The view arm has the view channels, the plain arm none; both hold the same steps."""
    assert set(view.TOPICS) <= topics(viewed), "the view arm must write the view topics"
    assert not set(view.TOPICS) & topics(plain), "the plain arm must not write them"
    a, b = read_columns(plain)[1], read_columns(viewed)[1]
    assert a.keys() == b.keys()
    for name in a:
        assert np.array_equal(a[name], b[name], equal_nan=a[name].dtype.kind == "f"), name


def bench_writer(tmp: Path, rounds: int) -> tuple[float, int]:
    """Part 1; returns the extra write seconds per step and the number of steps."""
    records = episode_records(FIXTURE)
    metadata = {k: v for k, v in read_log(FIXTURE).metadata.items() if k != "schema_version"}
    best = {False: float("inf"), True: float("inf")}
    for _ in range(rounds):
        for with_view in (False, True):
            seconds = write(tmp / f"w{with_view}.mcap", metadata, records, with_view)
            best[with_view] = min(best[with_view], seconds)
    plain, viewed = tmp / "wFalse.mcap", tmp / "wTrue.mcap"
    check_arms(plain, viewed)
    steps = sum(len(r.columns["step"]) for r in records)
    size_ratio = viewed.stat().st_size / plain.stat().st_size
    print(f"writer, {len(records)} episodes / {steps} steps of the fixture log, "
          f"best of {rounds}:")
    print(f"  size: {plain.stat().st_size} -> {viewed.stat().st_size} bytes "
          f"({100 * (size_ratio - 1):+.1f} %)")
    print(f"  write time: {1e3 * best[False]:.1f} -> {1e3 * best[True]:.1f} ms "
          f"({1e6 * (best[True] - best[False]) / steps:+.0f} us/step)")
    return (best[True] - best[False]) / steps, steps


def bench_recording(tmp: Path, rounds: int, episodes: int, extra_s_per_step: float) -> None:
    """Part 2."""
    import torch

    torch.set_num_threads(1)
    env, policy = make_env(IN_DISTRIBUTION), load_policy(DEFAULT_MODEL)
    config = RunConfig(model=DEFAULT_MODEL, episodes=episodes)
    supervisor = supervisor_for(config)
    best = {False: float("inf"), True: float("inf")}
    steps = {False: 0, True: 0}
    for _ in range(rounds):
        for with_view in (False, True):
            out = tmp / f"r{with_view}.mcap"
            out.unlink(missing_ok=True)  # the writer refuses to overwrite a log
            task = Task(config, 0, out)
            start = time.perf_counter()
            with LogWriter(out, run_metadata(task, policy.sha256), view=with_view) as log:
                count = 0
                for episode in range(episodes):
                    record = simulate_episode(env, policy, supervisor, task, episode)
                    log.write_episode(record)
                    count += int(record.summary["length"])
                log.mark_complete()
            best[with_view] = min(best[with_view], time.perf_counter() - start)
            steps[with_view] = count
    check_arms(tmp / "rFalse.mcap", tmp / "rTrue.mcap")
    assert steps[False] == steps[True], "both arms must record the same episodes"
    per_step = best[False] / steps[False]
    print(f"recording, {episodes} adaptive episodes / {steps[False]} steps, best of {rounds}:")
    print(f"  time: {best[False]:.2f} -> {best[True]:.2f} s "
          f"({100 * (best[True] / best[False] - 1):+.1f} %, noisy)")
    print(f"  writer's extra time per step / recording time per step: "
          f"{1e6 * extra_s_per_step:.0f} us / {1e3 * per_step:.1f} ms = "
          f"{100 * extra_s_per_step / per_step:+.2f} %")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--episodes", type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        extra, _ = bench_writer(Path(tmp), args.rounds)
        bench_recording(Path(tmp), max(1, args.rounds // 2), args.episodes, extra)


if __name__ == "__main__":
    main()
