"""``scps verify``: check that a log's costs and shaping recompute exactly from its contents."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "recompute every logged cost and distribution offline and report any difference"


def configure(parser: argparse.ArgumentParser) -> None:
    """Declare ``scps verify PATH...``."""
    parser.add_argument("paths", nargs="+", type=Path, metavar="PATH",
                        help="SCPS MCAP logs, or directories searched recursively (as analyze)")
    parser.add_argument("--profile", default=None,
                        help="the profile file the logs were recorded with; needed for logs "
                        "with custom terms (their code runs only from a file you pass)")


def run(args: argparse.Namespace) -> int:
    """Run ``scps verify``; exit 1 if any log differs or has no finished episode."""
    from record.logs.logread import find_logs
    from record.logs.verify import verify_log
    from scps import numerics
    from scps.profiles import load_profile

    profile = load_profile(args.profile) if args.profile else None
    here = numerics.fingerprint()
    print(f"numerics here: {numerics.describe(here)}")
    failed = 0
    for path in find_logs(args.paths):
        report = verify_log(path, profile)
        print(f"{path}: recorded under {numerics.describe(report.numerics)}")
        other = numerics.differences(report.numerics, here)
        if other:
            print(f"note: recomputed under other numerics ({'; '.join(other)}, recorded vs "
                  "here): floating-point fields may differ in their last bits")
        if report.note is not None:
            print(f"note: {report.note}; only the finished episodes are checked")
        if report.ok:
            print(f"{path}: OK ({report.episodes} episodes, {report.steps} steps: costs, "
                  "constraints, norms, TTC, filtered and shaped distributions recomputed "
                  "identically)")
            continue
        failed += 1
        if not report.episodes:
            print(f"{path}: FAILED: no finished episode to verify")
            continue
        print(f"{path}: {len(report.mismatches)} field(s) differ over {report.steps} steps")
        for name, count in report.mismatches.items():
            episode, step = report.first[name]
            print(f"  {name}: {count} step(s), first at episode {episode} step {step}")
    return 1 if failed else 0
