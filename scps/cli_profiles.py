"""``scps profiles``: list the shipped behaviour profiles, or check a profile file."""

from __future__ import annotations

import argparse

HELP = "list shipped behaviour profiles, or validate one with 'scps profiles check FILE'"


def configure(parser: argparse.ArgumentParser) -> None:
    """Declare ``scps profiles [check FILE]``."""
    parser.add_argument("action", nargs="?", choices=["list", "check"], default="list",
                        help="list (default) or check")
    parser.add_argument("file", nargs="?", help="profile TOML file (with check)")


def run(args: argparse.Namespace) -> int:
    """Run ``scps profiles``."""
    raise NotImplementedError
