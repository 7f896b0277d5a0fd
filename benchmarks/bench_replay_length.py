"""Per-step time of ``scps replay`` against the log's length: ``--save``, ``--json``, ``--sweep``
and ``--serve-web``'s recording, on logs of 10, 100 and 1,000 episodes.

Usage::

    python benchmarks/bench_replay_length.py [--work DIR] [--episodes 10,100,1000] [--repeats 2]

The logs are recorded first with ``scps record --sim batch`` (in-distribution, adaptive,
cautious; about a minute of simulation for 1,110 episodes on one core) into ``--work`` (a
temporary folder by default; give one to keep them: a log already there is reused).

Each arm runs ``scps replay`` in this process (after one warm-up run, so imports are not
counted) and is timed end to end, best of ``--repeats``; the per-step time is the wall time over
the log's steps. Goal (issue #23): the 1,000-episode per-step time within 1.5x of the
10-episode one, and 100 episodes in a few seconds. The fixed start-up of a replay (reading the
metadata, making the blueprint, starting the web server) weighs most on the shortest log, so the
marginal per-step time between consecutive lengths is printed too: for a linear replay it stays
flat.

Each arm checks that it did what it claims: the .rrd holds one decision table per step, the
JSON one row per episode, the sweep one row per budget, and the web server received the
recording (the sending process reports success) while it listened on 127.0.0.1.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from record.logs.logread import read_columns
from replay import sinks
from scps.cli import main as scps_main

GOAL_RATIO = 1.5
BUDGETS = "0.01,0.1,1,10"


def record_log(path: Path, episodes: int, workers: int) -> Path:
    """``scps record --sim batch --episodes N`` to ``path`` (reused if it is already there)."""
    if path.is_file():
        return path
    subprocess.run([sys.executable, "-m", "scps.cli", "record", "--sim", "batch", "--episodes",
                    str(episodes), "--workers", str(workers), "--out", str(path),
                    "--no-progress"], check=True, stdout=subprocess.DEVNULL)
    return path


def free_port() -> int:
    """A TCP port free on 127.0.0.1 at the time of asking."""
    with socket.socket() as sock:
        sock.bind((sinks.LOOPBACK, 0))
        return int(sock.getsockname()[1])


def run_cli(args: list[str]) -> float:
    """Wall time of ``scps ARGS`` in this process (its printed tables discarded), seconds."""
    start = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        code = scps_main(args)
    elapsed = time.perf_counter() - start
    assert code == 0, f"scps {' '.join(args)} exited with {code}"
    return elapsed


def check_rrd(path: Path, steps: int) -> None:
    """The .rrd holds one decision table per step."""
    from rerun.chunk import RrdReader

    rows = 0
    for chunk in RrdReader(path).stream():
        if chunk.entity_path == "/decision/table" and not chunk.is_static:
            rows += chunk.to_record_batch().num_rows
    assert rows == steps, f"{path}: {rows} decision tables for {steps} steps"


def arm_save(log: Path, out: Path, steps: int, episodes: int) -> float:
    rrd = out / f"{log.stem}.rrd"
    rrd.unlink(missing_ok=True)
    elapsed = run_cli(["replay", str(log), "--save", str(rrd)])
    check_rrd(rrd, steps)
    return elapsed


def arm_json(log: Path, out: Path, steps: int, episodes: int) -> float:
    document = out / f"{log.stem}.json"
    document.unlink(missing_ok=True)
    elapsed = run_cli(["replay", str(log), "--json", str(document)])
    rows = json.loads(document.read_text())["per_episode"]
    assert len(rows) == episodes and sum(r["steps"] for r in rows) == steps
    return elapsed


def arm_sweep(log: Path, out: Path, steps: int, episodes: int) -> float:
    document = out / f"{log.stem}.sweep.json"
    document.unlink(missing_ok=True)
    elapsed = run_cli(["replay", str(log), "--sweep", BUDGETS, "--json", str(document)])
    rows = json.loads(document.read_text())["sweep"]
    assert [r["delta"] for r in rows] == [float(b) for b in BUDGETS.split(",")]
    assert all(r["steps"] == steps for r in rows)
    return elapsed


def arm_serve_web(log: Path, out: Path, steps: int, episodes: int) -> float:
    """``--serve-web`` until the recording is delivered: the server is stopped as soon as the
    command would start waiting for Ctrl-C (server start-up included in the time)."""
    delivered: list[bool] = []
    original = sinks.wait_for_stop

    def stop_at_once(served: sinks.Started, poll: object = None,
                     ready: Callable[[], None] = lambda: None) -> None:
        assert served.process.poll() is None, "the web server is not running"
        assert sinks.answers(sinks.LOOPBACK, grpc_port, timeout_s=1.0) is None
        delivered.append(True)

    grpc_port, web_port = free_port(), free_port()
    sinks.wait_for_stop = stop_at_once
    try:
        elapsed = run_cli(["replay", str(log), "--serve-web", "--grpc-port", str(grpc_port),
                           "--web-port", str(web_port)])
    finally:
        sinks.wait_for_stop = original
    assert delivered == [True], "the recording was not delivered to the web server"
    return elapsed


#: arm name -> (the options it runs, the arm)
ARMS: dict[str, tuple[str, Callable[[Path, Path, int, int], float]]] = {
    "save": ("--save OUT.rrd", arm_save), "json": ("--json OUT.json", arm_json),
    "sweep": (f"--sweep {BUDGETS} --json OUT.json", arm_sweep),
    "serve-web": ("--serve-web (until the recording is delivered)", arm_serve_web)}


def main() -> None:
    """Record the logs, time every arm on every log, print per-step times and ratios."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, help="folder for the logs (kept; default: temporary)")
    parser.add_argument("--episodes", default="10,100,1000", help="log lengths, episodes")
    parser.add_argument("--repeats", type=int, default=2, help="timed runs per arm and log")
    parser.add_argument("--workers", type=int, default=1, help="scps record --workers")
    parser.add_argument("--arms", default=",".join(ARMS), help=f"arms to run, of {','.join(ARMS)}")
    args = parser.parse_args()
    lengths = [int(e) for e in args.episodes.split(",")]
    chosen = args.arms.split(",")
    unknown = sorted(set(chosen) - set(ARMS))
    if unknown:
        parser.error(f"unknown arm(s) {', '.join(unknown)}; choose from {', '.join(ARMS)}")
    arms = {ARMS[name][0]: ARMS[name][1] for name in ARMS if name in chosen}
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        out = Path(tmp) / "out"
        out.mkdir()
        logs = {n: record_log(work / f"batch_{n}ep.mcap", n, args.workers) for n in lengths}
        steps = {n: len(read_columns(log)[1]["step"]) for n, log in logs.items()}
        print("logs: " + ", ".join(f"{n} episodes = {steps[n]:,} steps" for n in lengths))
        for name, arm in arms.items():
            arm(logs[lengths[0]], out, steps[lengths[0]], lengths[0])  # warm-up: imports
            wall = {n: min(arm(logs[n], out, steps[n], n) for _ in range(args.repeats))
                    for n in lengths}
            report(name, lengths, steps, wall)


def report(name: str, lengths: list[int], steps: dict[int, int], wall: dict[int, float]) -> None:
    """Print one arm's per-step times, the longest log's ratio to the shortest and the marginal
    per-step times."""
    per_step = {n: wall[n] / steps[n] for n in lengths}
    cells = ", ".join(f"{n} ep {wall[n]:.2f} s = {1e3 * per_step[n]:.3f} ms/step"
                      for n in lengths)
    first, last = lengths[0], lengths[-1]
    ratio = per_step[last] / per_step[first]
    marginal = [(wall[b] - wall[a]) / (steps[b] - steps[a]) for a, b in
                zip(lengths[:-1], lengths[1:], strict=True)]
    print(f"{name}: {cells}; per step {last} ep / {first} ep = {ratio:.2f}x (goal <= "
          f"{GOAL_RATIO}: {'met' if ratio <= GOAL_RATIO else 'NOT met'}); marginal ms/step "
          + " -> ".join(f"{1e3 * m:.3f}" for m in marginal))


if __name__ == "__main__":
    main()
