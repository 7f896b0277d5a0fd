"""The ``scps`` console command: a thin dispatcher over one module per subcommand.

Each subcommand module defines ``HELP`` (one line), ``configure(parser)`` and ``run(args) -> int``,
and, where a flag sets a library field of another name, ``FIELD_FLAGS`` (field -> flag): a
:class:`~scps.errors.FieldError` from the library is reported under the flag that set the field
(every other flag sets the field named like its destination).
Modules keep heavy imports (torch, highway-env, mcap, rerun) inside ``run`` so that ``scps --help``
stays fast and the dispatcher itself imports nothing beyond the standard library.
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
import threading
from collections.abc import Sequence

from scps import __version__, numerics, signals
from scps.errors import FieldError, ScpsError

#: exit code of bad input (a :class:`~scps.errors.ScpsError`) or an operating-system error
EXIT_USAGE = 2
#: exit code of any other exception: a bug in scps (EX_SOFTWARE of sysexits.h)
EXIT_BUG = 70

#: subcommand name -> module implementing it
SUBCOMMANDS: dict[str, str] = {
    "profiles": "scps.cli_profiles",
    "train": "record.cli.train",
    "record": "record.cli.record",
    "verify": "record.cli.verify",
    "export": "record.cli.export",
    "replay": "replay.cli",
    "analyze": "analyze.cli",
}


def build_parser() -> argparse.ArgumentParser:
    """Build the full argument parser, one sub-parser per subcommand."""
    parser = argparse.ArgumentParser(
        prog="scps",
        description="State-wise Constrained Policy Shaping: steer a trained DQN at run time, "
        "record every decision to MCAP, analyse and replay the logs.",
    )
    parser.add_argument("--version", action="version", version=f"scps {__version__}")
    parser.add_argument("--no-portable", action="store_true",
                        help="run with this CPU's own numeric kernels instead of the portable "
                        "ones (faster; logs then match only logs of the same CPU kind; also "
                        f"{numerics.PORTABLE_VAR}=0); see docs/log-format.md, Reproducibility")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name in SUBCOMMANDS.items():
        module = importlib.import_module(module_name)
        sub = subparsers.add_parser(name, help=module.HELP, description=module.HELP)
        module.configure(sub)
        sub.set_defaults(_run=module.run, _flags=_field_flags(sub, getattr(module, "FIELD_FLAGS", {})))
    return parser


def _field_flags(parser: argparse.ArgumentParser, renamed: dict[str, str]) -> dict[str, str]:
    """Field name -> the flag that sets it: each option's destination, then ``renamed``."""
    flags = {action.dest: max(action.option_strings, key=len)
             for action in parser._actions if action.option_strings}
    return {**flags, **renamed}


def _portable_off(argv: Sequence[str]) -> bool:
    """Whether ``--no-portable`` comes before the subcommand (where the parser takes it)."""
    for arg in argv:
        if arg in SUBCOMMANDS:
            return False
        if arg == "--no-portable":
            return True
    return False


def bug_message(command: str, err: BaseException) -> str:
    """The one line printed for an exception that is not bad input: a bug of scps."""
    text = " ".join(str(err).split())
    return (f"scps {command}: internal error (a bug in scps, please report it): "
            f"{type(err).__name__}{': ' + text if text else ''}; "
            "run again with SCPS_DEBUG=1 for the traceback")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``scps`` command; returns the process exit code.

    Bad input (a :class:`~scps.errors.ScpsError`, which every library error derives from) and
    operating-system errors (a full disk, a folder that cannot be written) print one line and
    exit 2 (:data:`EXIT_USAGE`). Any other exception is a bug in scps: one line saying so, with
    the hint to rerun with ``SCPS_DEBUG=1`` (which raises every error with its traceback), and
    exit 70 (:data:`EXIT_BUG`).

    SIGINT and SIGTERM stop a command the same way: temporary outputs are removed, a log being
    recorded is closed as a readable ``.partial``, one line is printed and the exit code is 130
    (SIGINT) or 143 (SIGTERM).

    Run as the console command (``argv`` None), it first starts itself again in portable
    numerics (:func:`scps.numerics.restart_portable`) unless ``--no-portable`` or
    ``SCPS_PORTABLE=0``; called with ``argv``, it computes as the calling process does.
    """
    if argv is None and not _portable_off(sys.argv[1:]):
        numerics.restart_portable(sys.argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    in_main = threading.current_thread() is threading.main_thread()
    previous = {n: signal.signal(n, signals.handler) for n in (signal.SIGINT, signal.SIGTERM)} \
        if in_main else {}
    try:
        return int(args._run(args) or 0)
    except signals.Terminated:
        print(f"scps {args.command}: terminated", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print(f"scps {args.command}: interrupted", file=sys.stderr)
        return 130
    except (ScpsError, OSError) as err:
        if os.environ.get("SCPS_DEBUG"):
            raise
        message = err.renamed(args._flags) if isinstance(err, FieldError) else str(err)
        print(f"scps {args.command}: error: {message}", file=sys.stderr)
        return EXIT_USAGE
    except Exception as err:  # noqa: BLE001 - anything else is a defect of scps: say so
        if os.environ.get("SCPS_DEBUG"):
            raise
        print(bug_message(args.command, err), file=sys.stderr)
        return EXIT_BUG
    finally:
        for signum, old in previous.items():
            signal.signal(signum, old)


if __name__ == "__main__":
    sys.exit(main())
