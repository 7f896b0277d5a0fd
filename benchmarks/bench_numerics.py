"""The cost of portable numerics (scps/numerics.py): record, replay and shaping, each timed in a
fresh process with this CPU's own kernels and in one started in portable mode, in the same run.

Usage: ``python benchmarks/bench_numerics.py [--episodes 32] [--states 200000] [--rounds 2]``
(from the repository root).

Each arm is a child process (portable mode is a property of a process's start-up environment):
the native arm starts without the numeric variables and ``SCPS_PORTABLE=0``, the portable arm
under :func:`scps.numerics.portable_environment`. Each child asserts that it runs what it claims
(``scps.numerics.in_effect()``, numpy's enabled SIMD targets) before timing anything. The arms
alternate ``--rounds`` times and each workload keeps its best time; the ratio portable/native
of each workload is printed (above 1: portable is slower).

- record: ``run_tasks`` of N adaptive episodes (shipped model, in-distribution, batch
  simulator, one process), episodes/s;
- replay: ``replay.reshape.reshape`` of the shipped fixture's steps tiled to M states, and
  ``record.sim.scenes.recost`` of M/4 of them (benchmarks/bench_replay.py's workloads);
- shaping: ``scps.shaping.shape`` (adaptive) of M random realistic states
  (benchmarks/bench_shape.py's inputs).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from timing import best_time_s  # noqa: E402  (benchmarks/timing.py)

ROOT = Path(__file__).resolve().parents[1]
FIXTURE = ROOT / "tests" / "fixtures" / "in-distribution_adaptive_cautious_3ep.mcap"


def child(portable: bool, episodes: int, states: int) -> dict[str, float]:
    """Time the three workloads in this process; refuse to if it is not the claimed arm."""
    from scps import numerics

    assert numerics.in_effect() is portable, numerics.describe(numerics.fingerprint())
    assert (numerics.enabled_targets() == []) is portable or not numerics.found_targets()
    from bench_replay import tiled
    from bench_shape import realistic_inputs

    from record.logs.logread import read_columns
    from record.runner.config import RunConfig, Task
    from record.runner.run import run_tasks
    from record.sim.scenes import recost
    from replay.reshape import logged_costs, logged_settings, reshape
    from scps.profiles import load_profile
    from scps.shaping import shape

    times: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        config = RunConfig(episodes=episodes)

        def record() -> None:
            out = Path(tmp) / f"r{time.perf_counter_ns()}.mcap"
            run_tasks([Task(config, 0, out)], workers=1, progress=False, sim="batch")

        record()  # warm-up: model, simulator and supervisor caches
        times["record"] = best_time_s(record, 2) / episodes
    contents, columns = read_columns(FIXTURE)
    settings = logged_settings(contents.metadata)
    many = tiled(columns, states)
    costs = logged_costs(many)
    times["replay reshape"] = best_time_s(lambda: reshape(many["probs_base"], costs, settings), 3) / states
    few = tiled(columns, states // 4)
    profile = load_profile("efficient")
    times["replay recost"] = best_time_s(lambda: recost(few, profile), 3) / (states // 4)
    probs, cost, violation = realistic_inputs(states, 0)
    times["shaping"] = best_time_s(lambda: shape(probs, cost=cost, violation=violation,
                                             method="adaptive", delta=0.1), 3) / states
    return times


def _arm_environment(portable: bool) -> dict[str, str]:
    from scps import numerics

    clean = {k: v for k, v in os.environ.items()
             if k not in (*numerics.VARIABLES, numerics.REEXEC_VAR, numerics.PORTABLE_VAR)}
    env = numerics.portable_environment(clean) if portable else {**clean, numerics.PORTABLE_VAR: "0"}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "benchmarks"), str(ROOT),
                                         os.environ.get("PYTHONPATH", "")])
    return env


def _run_arm(portable: bool, episodes: int, states: int) -> dict[str, float]:
    out = subprocess.run([sys.executable, __file__, "--child", "portable" if portable else "native",
                          "--episodes", str(episodes), "--states", str(states)],
                         env=_arm_environment(portable), capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise SystemExit(f"the {'portable' if portable else 'native'} arm failed:\n{out.stderr}")
    result: dict[str, float] = json.loads(out.stdout.strip().splitlines()[-1])
    return result


UNITS = {"record": ("ms/episode", 1e3), "replay reshape": ("us/state", 1e6),
         "replay recost": ("us/step", 1e6), "shaping": ("us/state", 1e6)}


def main() -> None:
    """Alternate the arms and print each workload's best time and the ratio."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=32, help="recorded episodes per repeat")
    parser.add_argument("--states", type=int, default=200_000, help="states re-shaped / shaped")
    parser.add_argument("--rounds", type=int, default=2, help="times each arm runs, alternating")
    parser.add_argument("--child", choices=("native", "portable"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(child(args.child == "portable", args.episodes, args.states)))
        return
    from scps import numerics

    print(f"host: {numerics.describe({**numerics.fingerprint(), 'portable': 'false'})}")
    best: dict[bool, dict[str, float]] = {False: {}, True: {}}
    for _ in range(args.rounds):
        for portable in (False, True):
            for name, seconds in _run_arm(portable, args.episodes, args.states).items():
                best[portable][name] = min(seconds, best[portable].get(name, float("inf")))
    print(f"{'workload':16s} {'native':>12s} {'portable':>12s} {'ratio':>7s}")
    for name, (unit, scale) in UNITS.items():
        native_s, portable_s = best[False][name], best[True][name]
        print(f"{name:16s} {native_s * scale:12.2f} {portable_s * scale:12.2f} "
              f"{portable_s / native_s:7.3f}"
              f"  ({unit}; portable/native)")


if __name__ == "__main__":
    main()
