"""Analysis speed: loading logs into DataFrames, and the whole paper grid end to end.

1. Loading: one log of 100 episodes (random traffic, 21 vehicles, ~20 steps per episode) loaded
   by ``analyze.load.load`` (step DataFrame, episodes, runs) against decoding the same file
   message by message with the plain mcap library plus ``Step.FromString`` (which builds no
   arrays at all), and against ``record.logs.logread.read_columns``. Also with 51 vehicles
   (zero-shot-sized scenes), and on any recorded log given with ``--log``. Best of several
   repeats.
2. Grid: the paper's grid (``record.runner.grid.paper_grid``: 30 configurations x 5 experiments x 100
   episodes, ~300k steps, 150 files) synthesised by copying random template episodes under new
   metadata (``tests/synthetic_logs.write_raw_log``: LogWriter's record layout, nothing re-encoded),
   loaded as one directory by ``analyze.load`` (steps/s, against the plain mcap decoding), then
   ``python -m scps.cli analyze DIR --tables --figures --json --paper`` timed as a subprocess
   (Python start-up and imports included; wall and CPU time) and in-process by stage.

Wall times depend on what else runs on the machine; the CPU times printed next to them do not.

Usage: python benchmarks/bench_analyze.py [--dir DIR] [--episodes N] [--experiments K]
(DIR keeps the synthetic grid between runs; default a temporary directory.)
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from synthetic_logs import (  # noqa: E402  (tests/synthetic_logs.py)
    RawEpisode,
    random_episode,
    raw_episodes,
    run_metadata,
    write_log,
    write_raw_log,
)

from record.logs import schema  # noqa: E402
from record.runner.config import RunConfig, task_path  # noqa: E402
from record.runner.grid import paper_grid  # noqa: E402
from record.sim.envs import resolve_env  # noqa: E402

REPEATS = 5


def best_of(function: Callable[[], object], repeats: int = REPEATS) -> float:
    """Smallest wall time of ``repeats`` calls [s]."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return min(times)


def plain_mcap(path: Path) -> int:
    """Decode every step message with the plain mcap reader and protobuf; return the count."""
    from mcap.reader import make_reader

    count = 0
    with path.open("rb") as handle:
        for _, channel, message in make_reader(handle).iter_messages():
            if channel.topic == schema.STEP_TOPIC:
                schema.Step.FromString(message.data)
                count += 1
    return count


def template(path: Path, *, env: str, vehicles: int, episodes: int, seed: int,
             config: RunConfig | None = None) -> Path:
    """A synthetic log of random episodes (10-30 steps) of ``config`` (default adaptive)."""
    config = config or RunConfig(env=env)
    lanes = int(resolve_env(env)[1]["lanes_count"])
    rng = np.random.default_rng(seed)
    records = [random_episode(rng, e, length=int(rng.integers(10, 31)), lanes_count=lanes,
                              vehicles=vehicles, profile=config.profile, method=config.method,
                              delta=config.delta, beta=config.beta, filter=config.filter)
               for e in range(episodes)]
    metadata = run_metadata(method=config.method, profile=config.profile, env=env,
                            episodes=episodes, delta=config.delta, beta=config.beta,
                            filter=config.filter)
    return write_log(path, metadata, records)


def paper_grid_logs(directory: Path, episodes: int, experiments: int) -> tuple[int, int]:
    """Synthesise the paper grid under ``directory`` (kept if already there); (files, steps)."""
    pools: dict[str, list[RawEpisode]] = {}
    for env, vehicles in (("in-distribution", 21), ("zero-shot", 51)):
        pool_log = directory / "_templates" / f"{env}.mcap"
        if not pool_log.exists():
            template(pool_log, env=env, vehicles=vehicles, episodes=300, seed=1)
        pools[env] = raw_episodes(pool_log)
    rng = np.random.default_rng(0)
    files = steps = 0
    for config in paper_grid(RunConfig(episodes=episodes)):
        for experiment in range(experiments):
            picks = rng.choice(len(pools[config.env]), size=episodes)
            chosen = [pools[config.env][i] for i in picks]
            steps += sum(len(s) for s, _, _ in chosen)
            files += 1
            path = task_path(directory / "grid", config, experiment)
            if not path.exists():
                metadata = run_metadata(method=config.method, profile=config.profile,
                                        env=config.env, experiment=experiment,
                                        episodes=episodes, delta=config.delta,
                                        beta=config.beta, filter=config.filter)
                write_raw_log(path, metadata, chosen)
    return files, steps


def load_speed(path: Path, label: str) -> None:
    """Steps/s of analyze.load, read_columns and the plain mcap decoding on one log."""
    from analyze.load import load
    from record.logs.logread import read_columns

    steps = len(load([path]).steps)
    ours = best_of(lambda: load([path]))
    plain = best_of(lambda: plain_mcap(path))
    columns = best_of(lambda: read_columns(path))
    print(f"load, {label}, {steps} steps: analyze.load {steps / ours:,.0f} steps/s; plain mcap "
          f"+ FromString {steps / plain:,.0f} steps/s (ratio {plain / ours:.2f}x); "
          f"record.logs.logread.read_columns {steps / columns:,.0f} steps/s")


def loading(directory: Path, logs: list[Path]) -> None:
    """Benchmark 1 (module docstring), plus any recorded logs given with --log."""
    for vehicles in (21, 51):
        path = template(directory / f"load{vehicles}.mcap", env="in-distribution",
                        vehicles=vehicles, episodes=100, seed=2)
        load_speed(path, f"synthetic, {vehicles} vehicles")
    for path in logs:
        load_speed(path, f"recorded {path.name}")


def load_directory(logs: Path, steps: int) -> None:
    """Steps/s of ``analyze.load`` on a whole directory of logs (no re-costing), best of 3,
    against one pass of the plain mcap decoding over the same files."""
    from analyze.load import load

    ours = best_of(lambda: load([logs]), repeats=3)
    plain = best_of(lambda: sum(plain_mcap(path) for path in sorted(logs.rglob("*.mcap"))),
                    repeats=1)
    print(f"load, the grid directory ({steps:,} steps): analyze.load {steps / ours:,.0f} steps/s; "
          f"plain mcap + FromString {steps / plain:,.0f} steps/s (ratio {plain / ours:.2f}x)")


def grid(directory: Path, episodes: int, experiments: int) -> None:
    """Benchmark 2 (module docstring)."""
    start = time.perf_counter()
    files, steps = paper_grid_logs(directory, episodes, experiments)
    print(f"grid: {files} files, {steps:,} steps (synthesised or reused in "
          f"{time.perf_counter() - start:.1f} s)")
    load_directory(directory / "grid", steps)
    out = directory / "out"
    command = [sys.executable, "-m", "scps.cli", "analyze", str(directory / "grid"),
               "--tables", str(out / "tables"), "--figures", str(out / "figures"),
               "--json", str(out / "report.json"), "--paper"]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    result = subprocess.run(command, capture_output=True, text=True, check=False)
    elapsed = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if result.returncode != 0:
        raise SystemExit(f"scps analyze failed:\n{result.stderr}")
    cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    print(f"grid: scps analyze (subprocess, tables + figures + JSON): {elapsed:.2f} s wall, "
          f"{cpu:.2f} s CPU")
    stages(directory / "grid", out / "inprocess")


def stages(logs: Path, out: Path) -> None:
    """The grid analysis in-process, timed by stage."""
    marks = [("start", time.perf_counter(), time.process_time())]
    from analyze import figures, tables
    from analyze.analysis import analyse
    from analyze.load import RecostPlan, load
    from analyze.report import to_json_dict
    from scps.profiles import load_profile

    marks.append(("imports", time.perf_counter(), time.process_time()))
    dataset = load([logs], recost=RecostPlan(stand_ins=(load_profile("cautious"),
                                                        load_profile("efficient"))))
    marks.append(("load", time.perf_counter(), time.process_time()))
    analysis = analyse(dataset)
    marks.append(("analyse", time.perf_counter(), time.process_time()))
    for table in (tables.table2(analysis), tables.table3(analysis), tables.table5(analysis)):
        for fmt in ("markdown", "csv", "latex"):
            tables.render(table, fmt)
    to_json_dict(analysis)
    marks.append(("tables + JSON", time.perf_counter(), time.process_time()))
    fig, _ = figures.plot_action_rates(analysis.action_rates,
                                       figures.action_rate_inputs(analysis))
    figures.save(fig, out, "fig2")
    sweep, projection, converged = figures.kl_sweep_inputs(analysis)
    fig, _ = figures.plot_kl_sweep(analysis.summary, sweep, projection=projection,
                                   converged=converged)
    figures.save(fig, out, "fig3")
    fig, _ = figures.plot_cost_breakdown(analysis, figures.breakdown_inputs(analysis))
    figures.save(fig, out, "breakdown")
    marks.append(("figures", time.perf_counter(), time.process_time()))
    parts = ", ".join(f"{name} {wall - marks[i][1]:.2f} s ({cpu - marks[i][2]:.2f} s CPU)"
                      for i, (name, wall, cpu) in enumerate(marks[1:]))
    print(f"grid in-process: {parts}; {len(dataset.steps):,} steps loaded at "
          f"{len(dataset.steps) / (marks[2][1] - marks[1][1]):,.0f} steps/s")


def main() -> None:
    """Run both benchmarks."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dir", type=Path, default=None, help="keep the synthetic logs here")
    parser.add_argument("--episodes", type=int, default=100, help="episodes per file (100)")
    parser.add_argument("--experiments", type=int, default=5, help="experiments (5)")
    parser.add_argument("--log", type=Path, action="append", default=[],
                        help="also measure loading on this recorded log (repeatable)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as scratch:
        directory = args.dir or Path(scratch)
        directory.mkdir(parents=True, exist_ok=True)
        loading(directory, args.log)
        grid(directory, args.episodes, args.experiments)


if __name__ == "__main__":
    main()
