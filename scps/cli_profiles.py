"""``scps profiles``: list the shipped behaviour profiles, or check a profile file."""

from __future__ import annotations

import argparse
import sys

from scps.profiles import THRESHOLDS, Profile, Threshold

HELP = "list shipped behaviour profiles, or validate one with 'scps profiles check FILE'"


def configure(parser: argparse.ArgumentParser) -> None:
    """Declare ``scps profiles [list | check FILE]``."""
    parser.add_argument("action", nargs="?", choices=["list", "check"], default="list",
                        help="list (default): shipped profiles and their thresholds; "
                        "check: validate FILE")
    parser.add_argument("file", nargs="?", help="profile TOML file (with check)")


#: the listed thresholds: the numbers, then the lane preference (scps.profiles.THRESHOLDS)
COLUMNS = sorted(THRESHOLDS, key=lambda t: t.kind != "number")


def _width(threshold: Threshold) -> int:
    return max(len(threshold.column), 6)


def _cell(threshold: Threshold, value: object) -> str:
    text = f"{value:.1f}" if threshold.kind == "number" else str(value)
    return f"{text:>{_width(threshold)}}"


def _row(p: Profile) -> str:
    cells = " ".join(_cell(t, getattr(p, t.name)) for t in COLUMNS)
    return f"{p.name:<12} {cells}  {p.description}"


HEADER = (f"{'profile':<12} " + " ".join(f"{t.column:>{_width(t)}}" for t in COLUMNS)
          + "  description")


def run(args: argparse.Namespace) -> int:
    """Run ``scps profiles``."""
    from scps.errors import ScpsError
    from scps.profiles import load_profile, shipped_profiles

    if args.action == "list":
        if args.file:
            raise ScpsError("'scps profiles list' takes no file; use 'scps profiles check FILE'")
        print(HEADER)
        for name in shipped_profiles():
            print(_row(load_profile(name)))
        return 0
    if not args.file:
        raise ScpsError("'scps profiles check' needs a FILE")
    return _check(args.file)


def _check(file: str) -> int:
    """``scps profiles check FILE``: validate, import and run every term on the test scenes."""
    from pathlib import Path

    from scps.profiles import load_profile, profile_file
    from scps.termcheck import check_profile_terms

    profile = load_profile(file)
    terms, problems = check_profile_terms(profile)
    if problems:
        for line in problems:
            print(f"scps profiles: error: {line}", file=sys.stderr)
        return 2
    path = profile_file(file)
    shown = file if path == Path(file) else f"{file} (the shipped example {path})"
    print(f"{shown}: valid profile; every term ran cleanly on the built-in test scenes")
    print(HEADER)
    print(_row(profile))
    weights = ", ".join(f"{k}={v:g}" for k, v in profile.norm_weights.items())
    print(f"norm weights: {weights}")
    options = [n for n in ("authors_rear_gap", "envelope_constraints") if getattr(profile, n)]
    print(f"options: {', '.join(options) if options else 'none'}")
    for term in terms:
        if not term.builtin:
            params = ", ".join(f"{k}={v!r}" for k, v in term.params.items()) or "no params"
            memory = " (stateful)" if term.stateful is not None else ""
            print(f"custom {term.kind}{memory}: {term.name} = {term.spec}, weight "
                  f"{term.weight:g}, {params}")
    return 0
