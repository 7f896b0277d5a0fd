"""``scps analyze``: metrics, the paper's tables and figures, and a JSON report from SCPS logs.

``PATHS`` are logs, or one results dataset directory (:mod:`analyze.dataset`, written by
``--export-dataset``), which gives the same outputs without the logs.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path
from typing import Any

HELP = "analyse SCPS logs: per-configuration metrics, the paper's tables and figures, JSON"
TABLE_FORMATS = {"markdown": "md", "csv": "csv", "latex": "tex"}


DEFAULT_LOGS = Path("runs/record")
#: the most bootstrap resamples (memory grows with them: about 0.7 KB each per configuration)
MAX_RESAMPLES = 100_000


def configure(parser: argparse.ArgumentParser) -> None:
    """Declare the options of ``scps analyze``."""
    from analyze import settings
    from record.sim.envs import IN_DISTRIBUTION_NAME, ZERO_SHOT_NAME

    add = parser.add_argument
    add("paths", nargs="*", type=Path, metavar="PATH",
        help="log files (*.mcap, *.mcap.partial) or directories searched recursively; or one "
             "results dataset directory (holding manifest.json, see --export-dataset); default "
             "runs/record, where 'scps record' writes")
    add("--json", type=Path, metavar="FILE", help="write the JSON report here")
    add("--tables", type=Path, metavar="DIR",
        help="write Tables 2, 3, 5 (Markdown, CSV, LaTeX) and metrics.csv here; with --paper "
             "also claims.md / claims.csv (the paper's claims checked against ours)")
    add("--figures", type=Path, metavar="DIR",
        help="write Fig. 2, Fig. 3 and the per-norm cost breakdown (PNG, PDF) here")
    add("--profile", metavar="P",
        help="also report every run's cost metrics re-costed under this profile "
             "(name or TOML path)")
    add("--paper", action="store_true",
        help="put the paper's published values next to ours (tables and JSON) and check "
             "the paper's claims (claims.md / claims.csv with --tables, 'claims' in the JSON)")
    add("--skip-bad", action="store_true",
        help="skip unreadable files with a warning instead of failing")
    add("--env-in", default=IN_DISTRIBUTION_NAME, metavar="NAME",
        help=f"environment name of the in-distribution runs (Tables 2, 5; Figs) "
             f"({IN_DISTRIBUTION_NAME})")
    add("--env-zero", default=ZERO_SHOT_NAME, metavar="NAME",
        help=f"environment name of the zero-shot runs (Tables 3, 5) ({ZERO_SHOT_NAME})")
    add("--resamples", type=int, default=settings.N_RESAMPLES, metavar="N",
        help=f"bootstrap resamples, >= {settings.MIN_RESAMPLES} ({settings.N_RESAMPLES})")
    add("--seed", type=int, default=settings.SEED, help=f"bootstrap seed ({settings.SEED})")
    add("--export-dataset", type=Path, metavar="DIR",
        help="also write the compact results dataset of the logs here (steps, episodes, runs "
             "as Parquet, manifest.json); 'scps analyze DIR' regenerates every output from it. "
             "Given a dataset instead of logs, write it again as this version of scps exports "
             "those logs")


def _warn(message: str) -> None:
    print(f"scps analyze: warning: {message}", file=sys.stderr)


def _write_tables(analysis: Any, paper: Any, args: argparse.Namespace,
                  inputs: list[Path]) -> list[Path]:
    from analyze import tables
    from scps.outputs import write_text

    built = [tables.table2(analysis, paper, env=args.env_in),
             tables.table3(analysis, paper, env=args.env_zero),
             tables.table5(analysis, paper, envs=(
                 ("In-Distribution", args.env_in, tables.IN_DISTRIBUTION),
                 ("Complex Zero-Shot", args.env_zero, tables.ZERO_SHOT)))]
    directory: Path = args.tables
    directory.mkdir(parents=True, exist_ok=True)
    written = []
    for table in built:
        for fmt, suffix in TABLE_FORMATS.items():
            path = directory / f"{table.name}.{suffix}"
            write_text(path, tables.render(table, fmt), inputs=inputs)
            written.append(path)
    metrics = directory / "metrics.csv"
    write_text(metrics, tables.metrics_csv(analysis.summary), inputs=inputs)
    written.append(metrics)
    if paper is not None:
        written += _write_claims(analysis, paper, args, inputs)
    return written


def _write_claims(analysis: Any, paper: Any, args: argparse.Namespace,
                  inputs: list[Path]) -> list[Path]:
    """``claims.md`` and ``claims.csv`` (:mod:`analyze.claims`) next to the tables."""
    from analyze import claims
    from scps.outputs import write_text

    rows = claims.check_claims(analysis, paper, env_in=args.env_in, env_zero=args.env_zero)
    paths = [args.tables / "claims.md", args.tables / "claims.csv"]
    write_text(paths[0], claims.to_markdown(rows, analysis.settings), inputs=inputs)
    write_text(paths[1], claims.to_csv(rows, analysis.settings), inputs=inputs)
    return paths


def _write_figures(analysis: Any, args: argparse.Namespace,
                   inputs: list[Path]) -> tuple[list[Path], list[str]]:
    from analyze import figures

    written: list[Path] = []
    skipped: list[str] = []
    series = figures.action_rate_inputs(analysis, env=args.env_in)
    if series:
        fig, _ = figures.plot_action_rates(analysis.action_rates, series)
        written += figures.save(fig, args.figures, "fig2_action_rates", inputs=inputs)
    else:
        skipped.append("fig2_action_rates (no unsupervised or adaptive delta=0.1 runs)")
    sweep, projection, converged = figures.kl_sweep_inputs(analysis, env=args.env_in)
    if sweep:
        fig, _ = figures.plot_kl_sweep(analysis.summary, sweep, projection=projection,
                                       converged=converged)
        written += figures.save(fig, args.figures, "fig3_kl_sweep", inputs=inputs)
    else:
        skipped.append("fig3_kl_sweep (no adaptive cautious runs)")
    configs = figures.breakdown_inputs(analysis)
    if configs:
        fig, _ = figures.plot_cost_breakdown(analysis, configs)
        written += figures.save(fig, args.figures, "cost_breakdown", inputs=inputs)
    return written, skipped


def _inputs(args: argparse.Namespace, logs: list[Path], source: Path | None) -> list[Path]:
    """Every file analyze reads: the logs (or the dataset's files) and a profile file."""
    files = list(logs) if source is None else [p for p in source.iterdir() if p.is_file()]
    profile = Path(args.profile) if args.profile else None
    return files + ([profile] if profile is not None and profile.is_file() else [])


def _check_outputs(args: argparse.Namespace, inputs: list[Path]) -> None:
    """Fail before any work on an output file that is an input or cannot be written, or an
    output directory that is an existing file."""
    from scps.errors import ScpsError
    from scps.outputs import is_mcap, refuse_inputs, same_file

    if args.json is not None and args.json.is_dir():
        raise ScpsError(f"--json {args.json}: is a directory, expected a file name")
    refuse_inputs([args.json], inputs)
    if args.json is not None and is_mcap(args.json):
        raise ScpsError(f"{args.json} is an existing MCAP log; refusing to overwrite it")
    for option in ("tables", "figures", "export_dataset"):
        directory = getattr(args, option)
        if directory is not None and directory.exists() and not directory.is_dir():
            raise ScpsError(f"--{option.replace('_', '-')} {directory}: is a file, expected a "
                            "directory")
    export = args.export_dataset
    if export is not None:  # the dataset directory is replaced as a whole: nothing else in it
        for option, path in (("json", args.json and args.json.parent), ("tables", args.tables),
                             ("figures", args.figures)):
            if path is not None and same_file(Path(path), export):
                raise ScpsError(f"--{option} would write into --export-dataset {export}, which "
                                "is replaced as a whole; give it another directory")


def command_line(args: argparse.Namespace) -> str:
    """The ``scps analyze`` command line of ``args``: as typed when run from the shell, else
    rebuilt from the options (a caller of ``scps.cli.main(argv)`` in-process)."""
    if sys.argv[1:2] == ["analyze"]:
        return shlex.join(["scps", *sys.argv[1:]])
    words = ["scps", "analyze", *map(str, args.paths)]
    for name in ("json", "tables", "figures", "profile", "env_in", "env_zero", "resamples",
                 "seed", "export_dataset"):
        value = getattr(args, name)
        if value is not None:
            words += [f"--{name.replace('_', '-')}", str(value)]
    words += [f"--{name.replace('_', '-')}" for name in ("paper", "skip_bad")
              if getattr(args, name)]
    return shlex.join(words)


def _read_logs(args: argparse.Namespace, logs: list[Path], override: Any,
               shipped: dict[str, Any]) -> Any:
    """The dataset of the logs; with ``--export-dataset``, the results dataset written too."""
    from analyze.dataset import common_root, write_dataset
    from analyze.load import RecostPlan, assemble, read_runs

    export = tuple(shipped.values()) if args.export_dataset else ()
    plan = RecostPlan(every_run=override, stand_ins=tuple(shipped.values()), export=export)
    runs, notes = read_runs(logs, skip_bad=args.skip_bad, recost=plan, warn=_warn)
    if args.export_dataset:
        write_dataset(args.export_dataset, runs, notes, recost_profiles=export,
                      root=common_root(args.paths), command=command_line(args))
    return assemble(runs, plan, notes)


def run(args: argparse.Namespace) -> int:
    """Run ``scps analyze``."""
    import json

    from analyze.dataset_layout import find_dataset
    from analyze.settings import MIN_RESAMPLES
    from record.logs.logread import find_logs
    from scps.errors import ScpsError
    from scps.outputs import write_text
    from scps.profiles import load_profile, shipped_profiles

    if not MIN_RESAMPLES <= args.resamples <= MAX_RESAMPLES:
        raise ScpsError(f"--resamples must be in {MIN_RESAMPLES}..{MAX_RESAMPLES}, got {args.resamples}")
    if not args.paths:
        if not DEFAULT_LOGS.is_dir():
            raise ScpsError(f"no log paths given, and {DEFAULT_LOGS} (where 'scps record' writes) "
                            "does not exist")
        args.paths = [DEFAULT_LOGS]
    source = find_dataset(args.paths)
    logs = find_logs(args.paths) if source is None else []  # fail before the heavy imports
    inputs = _inputs(args, logs, source)
    _check_outputs(args, inputs)
    override = load_profile(args.profile) if args.profile else None
    shipped = {name: load_profile(name) for name in shipped_profiles()}
    if override is not None and shipped.get(override.name, override) != override:
        raise ScpsError(f"--profile {args.profile}: its name {override.name!r} is a shipped "
                        "profile's with other values; give it another name")

    from analyze import tables
    from analyze.analysis import Settings, analyse
    from analyze.dataset import load_dataset, read_manifest, reexport
    from analyze.paper import load_paper
    from analyze.report import to_json_dict

    if source is None:
        dataset = _read_logs(args, logs, override, shipped)
    else:
        if args.export_dataset:
            reexport(source, args.export_dataset, command=command_line(args))
        dataset = load_dataset(source, profile=override)
    analysis = analyse(dataset, Settings(n_resamples=args.resamples, seed=args.seed),
                       recost_profile=override.name if override else None)
    paper = load_paper() if args.paper else None
    print(tables.to_text(tables.overview(analysis)), end="")
    for note in analysis.notes:
        print(f"note: {note}")
    if source is not None:
        print(f"note: read from the results dataset {source}, not from logs")
    if args.export_dataset:
        print(f"results dataset written to {args.export_dataset}")
    if args.tables:
        paths = _write_tables(analysis, paper, args, inputs)
        print(f"{len(paths)} table file(s) written under {args.tables}")
    if args.figures:
        paths, skipped = _write_figures(analysis, args, inputs)
        print(f"{len(paths)} figure file(s) written under {args.figures}")
        for name in skipped:
            print(f"note: figure {name} not drawn")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        report = to_json_dict(analysis, paper, paper_envs={
            args.env_in: tables.IN_DISTRIBUTION, args.env_zero: tables.ZERO_SHOT})
        if source is not None:
            manifest = read_manifest(source)
            report["inputs"]["dataset"] = {"path": str(source), "logs": len(manifest["logs"]),
                                           "schema_version": manifest["schema_version"],
                                           "command": manifest["command"]}
        write_text(args.json, json.dumps(report, indent=1, allow_nan=False) + "\n",
                   inputs=inputs)
        print(f"JSON report written to {args.json}")
    return 0
