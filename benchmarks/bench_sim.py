"""Throughput of highway-env policy steps with and without ``record.sim.fastsim``'s patches.

Usage::

    python benchmarks/bench_sim.py [--env zero-shot] [--steps 40] [--repeats 3]

Each arm runs in its own Python process, as ``scps record`` runs highway-env: patched when
``SCPS_FASTSIM=1``, plain highway-env when ``SCPS_FASTSIM=0``. Each process reports whether the
patches were installed (and whether highway-env's own methods were in place) and a digest of the
trajectory it simulated; the parent asserts the state each arm claims and that both arms simulated
the same steps. The arms alternate ``--repeats`` times so both see the same machine load; the
best time of each is reported as policy steps/s, with the ratio patched / plain. The same seeded
episodes (random actions from a fixed generator) are stepped in both; resets are not timed.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from record.sim.envs import NAMED_ENVS, fast_sim_enabled, make_env

ROOT = Path(__file__).resolve().parents[1]


def time_steps(config: dict[str, Any], steps: int) -> tuple[float, str]:
    """Wall-clock time [s] of ``steps`` policy steps (episodes from seed 0 on, resets untimed)
    in this process as it is, and a sha256 of every observation and reward."""
    env = make_env(config)
    rng = np.random.default_rng(0)
    digest = hashlib.sha256()
    seed = elapsed = 0.0
    done, taken = True, 0
    while taken < steps:
        if done:
            env.reset(seed=int(seed))
            seed += 1
        start = time.perf_counter()
        obs, reward, terminated, truncated, _ = env.step(int(rng.integers(env.action_space.n)))
        elapsed += time.perf_counter() - start
        digest.update(np.ascontiguousarray(obs).tobytes() + np.float64(reward).tobytes())
        done = terminated or truncated
        taken += 1
    env.close()
    return elapsed, digest.hexdigest()


def child(env_name: str, steps: int) -> None:
    """One arm: set highway-env up as ``scps record`` does (``SCPS_FASTSIM``), time, report."""
    from highway_env.road.road import Road

    from record.sim import fastsim

    with fastsim.patched(fast_sim_enabled()):
        own = Road.__dict__["act"].__module__.startswith("highway_env.")
        elapsed, digest = time_steps(NAMED_ENVS[env_name], steps)
        report = {"installed": fastsim.installed(), "highway_env_own": own, "elapsed_s": elapsed,
                  "digest": digest}
    print(json.dumps(report))


def run_arm(env_name: str, steps: int, patched: bool) -> dict[str, Any]:
    """Run one arm in a new process and check that it ran what it claims."""
    env = {**os.environ, "SCPS_FASTSIM": "1" if patched else "0",
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    out = subprocess.run([sys.executable, __file__, "--child", "--env", env_name,
                          "--steps", str(steps)], env=env, capture_output=True, text=True,
                         check=True, timeout=1800).stdout
    report: dict[str, Any] = json.loads(out.strip().splitlines()[-1])
    assert report["installed"] is patched, f"the {'patched' if patched else 'plain'} arm: {report}"
    assert report["highway_env_own"] is not patched, report
    return report


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", choices=sorted(NAMED_ENVS), default="zero-shot")
    parser.add_argument("--steps", type=int, default=40, help="policy steps per timing")
    parser.add_argument("--repeats", type=int, default=3, help="alternating repeats (best is kept)")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args.env, args.steps)
        return
    best = {False: float("inf"), True: float("inf")}
    digests = set()
    for _ in range(args.repeats):
        for patched in (False, True):
            report = run_arm(args.env, args.steps, patched)
            best[patched] = min(best[patched], report["elapsed_s"])
            digests.add(report["digest"])
    assert len(digests) == 1, "the two arms simulated different steps"
    plain, fast = args.steps / best[False], args.steps / best[True]
    print(f"{args.env}: {args.steps} policy steps, best of {args.repeats}, one process per run")
    print(f"  plain highway-env (SCPS_FASTSIM=0) {plain:8.2f} steps/s")
    print(f"  record.sim.fastsim    (SCPS_FASTSIM=1) {fast:8.2f} steps/s")
    print(f"  ratio                              {fast / plain:8.2f}x  (identical trajectories)")


if __name__ == "__main__":
    main()
