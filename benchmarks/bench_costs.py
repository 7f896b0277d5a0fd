"""Benchmark: vectorised ``scps.costs.evaluate`` against the per-step Python reference loop.

Random highway-like scenes (20 vehicles, 4 lanes, a fifth of the cars mid-lane-change) are
evaluated with the cautious profile; ``evaluate`` on 100k scenes (best of 3), the reference
(``tests/costs_reference.py``, one scene and one vehicle at a time) on 1k scenes. Prints scenes/s
for both and their ratio; asserts nothing.

Run from the repository root::

    python benchmarks/bench_costs.py [--scenes 100000] [--loop-scenes 1000] [--repeat 3]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from costs_reference import realistic_scenes, reference_evaluate  # noqa: E402
from timing import best_time_s  # noqa: E402  (benchmarks/timing.py)

from scps.costs import evaluate  # noqa: E402
from scps.profiles import load_profile  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=100_000, help="scenes for evaluate")
    parser.add_argument("--loop-scenes", type=int, default=1_000, help="scenes for the loop")
    parser.add_argument("--repeat", type=int, default=3, help="best of this many runs")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    rng = np.random.default_rng(args.seed)
    profile = load_profile("cautious")
    scenes = realistic_scenes(rng, args.scenes, vehicles=20, lanes=4)
    loop_scenes = scenes[: args.loop_scenes]

    vector_s = best_time_s(lambda: evaluate(scenes, profile), args.repeat)
    loop_s = best_time_s(lambda: reference_evaluate(loop_scenes, profile), 1)
    vector_rate = len(scenes) / vector_s
    loop_rate = len(loop_scenes) / loop_s
    print(f"evaluate (vectorised): {len(scenes):>7d} scenes in {vector_s:7.3f} s "
          f"= {vector_rate:12,.0f} scenes/s (best of {args.repeat})")
    print(f"reference Python loop: {len(loop_scenes):>7d} scenes in {loop_s:7.3f} s "
          f"= {loop_rate:12,.0f} scenes/s")
    print(f"RATIO vectorised / loop: {vector_rate / loop_rate:,.0f}x")


if __name__ == "__main__":
    main()
