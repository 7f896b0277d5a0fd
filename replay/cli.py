"""``scps replay``: re-shape a log's decisions offline, summarise what would change, show it in Rerun.

Examples::

    scps replay runs/record/.../exp0.mcap                       # reproduces the log: 0 changed
    scps replay LOG --delta 1 --episodes 0,3,5-9 --json out.json
    scps replay LOG --profile efficient --save replay.rrd       # recomputed costs, Rerun file
    scps replay LOG --sweep 0.01,0.1,1,10                       # the offline Fig. 3
    scps replay LOG --connect 127.0.0.1:9876                    # stream to a running viewer
    scps replay LOG --serve-web --web-port 9090                 # a web viewer on this machine
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from scps.errors import ScpsError

HELP = "re-shape a log's decisions offline (other delta, method, profile), summarise, view in Rerun"
#: library fields set by a flag of another name (scps.cli reports their errors under the flag)
FIELD_FLAGS = {"deltas": "--sweep"}

_EPILOG = """\
Every setting defaults to the log's own, so a bare replay reproduces the logged distributions.
With another --profile every constraint and norm is recomputed from the logged scenes (norms
with memory along the logged history: each step's counterfactual keeps what the logged episode
did before it); with another --temperature the base distribution is the softmax of the logged
Q-values.

--episodes SEL: episode numbers and inclusive ranges, comma-separated, e.g. 0,3,5-9 (default
all); every selected episode must be in the log.

The summary compares, per episode and overall, the re-shaped arg-max with the logged action
(changed), the expected norm cost per step sum_a p(a) cost(a) under the logged final and the
re-shaped distribution (both with the replay profile's costs), the NaN-aware mean KL and beta,
and how often each branch of Algorithm 1 was taken.

Rerun (--save/--spawn/--connect/--serve-web): timeline 'step' is the global index of a step
among the selected steps; 'sim_time' lays the selected episodes end to end. See
replay/viewer.py for the entities and the layout.

--serve-web starts Rerun's web viewer (HTTP, --web-port) and its gRPC proxy (--grpc-port), both
bound to 127.0.0.1 unless --web-bind says otherwise, sends the recording and serves until
Ctrl-C. From another machine: ssh -L 9090:127.0.0.1:9090 -L 9876:127.0.0.1:9876 HOST, then open
the printed address. --spawn needs a display; --connect fails at once when no viewer answers.
"""


def configure(parser: argparse.ArgumentParser) -> None:
    """Declare the options of ``scps replay``."""
    parser.epilog = _EPILOG
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    add = parser.add_argument
    add("log", type=Path, metavar="LOG", help="an SCPS MCAP log (scps record), or a folder "
        "holding exactly one")
    add("--method", help="shaping method: unsupervised | filter | naive | adaptive | fixed | "
        "projection (the log's)")
    add("--delta", metavar="D", help="KL budget of adaptive, > 0 (the log's)")
    add("--beta", metavar="B", help="temperature of fixed, > 0 (the log's)")
    add("--profile", metavar="P", help="profile name or TOML path (the log's); another profile "
        "recomputes every cost from the logged scenes")
    add("--filter", action=argparse.BooleanOptionalAction, default=None,
        help="permissible-action filter on/off (the log's)")
    add("--temperature", metavar="T", help="softmax temperature of the base policy, > 0 "
        "(the log's; another value re-derives probs_base from the logged q_values)")
    add("--episodes", metavar="SEL", help="episodes to replay, e.g. 0,3,5-9 (all)")
    out = parser.add_mutually_exclusive_group()
    out.add_argument("--spawn", action="store_true", help="open a Rerun viewer")
    out.add_argument("--connect", metavar="ADDR", help="stream to a running Rerun viewer "
                     "(rerun+http://HOST:PORT/proxy or HOST:PORT)")
    out.add_argument("--save", type=Path, metavar="OUT.rrd", help="write a Rerun recording")
    out.add_argument("--serve-web", action="store_true", help="serve Rerun's web viewer with "
                     "the recording until Ctrl-C (127.0.0.1 unless --web-bind)")
    add("--web-port", type=int, metavar="N", help="--serve-web: HTTP port of the web viewer "
        "(9090)")
    add("--grpc-port", type=int, metavar="N", help="--serve-web: port of the gRPC proxy the "
        "browser reads the recording from (9876)")
    add("--web-bind", metavar="ADDR", help="--serve-web: address both servers listen on "
        "(127.0.0.1; 0.0.0.0 exposes them to the network)")
    add("--json", type=Path, metavar="FILE", help="also write the summary as JSON")
    add("--sweep", metavar="D1,D2,...", help="KL budgets to compare (adaptive), e.g. "
        "0.01,0.1,1,10: one overall row per budget, no recording")


def _float(option: str, text: str) -> float:
    """``text`` as a float, or ScpsError naming ``--option`` (range checks are the library's)."""
    try:
        return float(text)
    except ValueError:
        raise ScpsError(f"--{option} must be a number, got {text!r}") from None


def _number(option: str, text: str | None) -> float | None:
    """The float value of ``--option``, None if it was not given."""
    return None if text is None else _float(option, text)


def _budgets(text: str) -> list[float]:
    """The KL budgets of ``--sweep`` (comma-separated numbers)."""
    return [_float("sweep", item) for item in text.split(",") if item.strip()]


def _or(value: int | None, default: int) -> int:
    return default if value is None else value


def _sink(args: argparse.Namespace) -> Any:
    """The Rerun sink asked for, or None."""
    from replay import sinks

    web = {"--web-port": args.web_port, "--grpc-port": args.grpc_port, "--web-bind": args.web_bind}
    given = [option for option, value in web.items() if value is not None]
    if given and not args.serve_web:
        raise ScpsError(f"{', '.join(given)} only apply to --serve-web")
    if args.save is not None:
        return sinks.Sink("save", str(args.save))
    if args.spawn:
        return sinks.Sink("spawn")
    if args.connect is not None:
        return sinks.Sink("connect", sinks.grpc_url(args.connect))
    if args.serve_web:
        return sinks.Sink(
            "serve-web",
            web_port=sinks.check_port("web_port", _or(args.web_port, sinks.WEB_PORT)),
            grpc_port=sinks.check_port("grpc_port", _or(args.grpc_port, sinks.VIEWER_PORT)),
            bind=args.web_bind or sinks.LOOPBACK)
    return None


def _check_outputs(args: argparse.Namespace, sink: Any) -> None:
    """Fail before any work on an output that cannot be written or that is an input."""
    from scps.outputs import check_output, refuse_inputs

    if args.sweep is not None and sink is not None:
        raise ScpsError("--sweep prints a table of budgets; it does not make a recording "
                        "(drop --save/--spawn/--connect/--serve-web)")
    if args.sweep is not None and args.delta is not None:
        raise ScpsError("--sweep replaces --delta; give one of them")
    refuse_inputs([args.json, args.save], [])
    for path in (args.json, args.save):
        if path is not None:
            check_output(path, _inputs(args))


def _inputs(args: argparse.Namespace) -> list[Path]:
    """The files replay reads: the log, and the profile when it is a file."""
    profile = Path(args.profile) if args.profile else None
    return [args.log, *([profile] if profile is not None and profile.is_file() else [])]


@dataclass(frozen=True)
class _Inputs:
    """A validated replay request: the log, its settings, the replay settings, the steps."""

    log: Path
    metadata: dict[str, str]
    logged: Any
    settings: Any
    columns: dict[str, Any]


def _load(args: argparse.Namespace) -> _Inputs:
    """Read the log, resolve the settings and select the episodes."""
    from record.logs.logread import read_columns
    from replay import reshape, selection

    episodes = selection.parse_episodes(args.episodes)
    contents, columns = read_columns(args.log)
    logged = reshape.logged_settings(contents.metadata, args.log)
    settings = reshape.override_settings(
        logged, method=args.method, delta=_number("delta", args.delta),
        beta=_number("beta", args.beta), filter=args.filter, profile=args.profile,
        temperature=_number("temperature", args.temperature))
    completeness = contents.completeness_note()
    if completeness is not None:
        print(f"note: {completeness}", file=sys.stderr)
    chosen = selection.select_episodes(columns, episodes)
    return _Inputs(args.log, contents.metadata, logged, settings, chosen)


def _document(inputs: _Inputs, recomputed: bool, rows: dict[str, Any]) -> dict[str, Any]:
    """The JSON document of a replay or a sweep."""
    from replay.selection import format_episodes

    return {"log": str(inputs.log), "settings": inputs.settings.to_dict(),
            "logged_settings": inputs.logged.to_dict(),
            "costs": "recomputed" if recomputed else "logged",
            "note": _cost_note(inputs, recomputed),
            "episodes": format_episodes(inputs.columns["episode"].tolist()), **rows}


def _cost_note(inputs: _Inputs, recomputed: bool) -> str:
    """The footnote saying which costs the expected costs use."""
    source = "recomputed from the logged scenes" if recomputed else "as logged"
    return (f"E[cost]: mean over steps of sum_a p(a) cost(a) under the logged final ('log') and "
            f"the re-shaped ('new') distribution, both with the costs of profile "
            f"{inputs.settings.profile.name!r} ({source}).")


def _run_sweep(inputs: _Inputs, deltas: list[float]) -> dict[str, Any]:
    """Print the sweep table; return its JSON document."""
    from replay import reshape, summary

    base, costs = reshape.prepare(inputs.columns, inputs.logged, inputs.settings)
    results = reshape.sweep(base, costs, inputs.settings, deltas)
    rows = summary.sweep_rows(inputs.columns, costs.cost, deltas, results)
    print(summary.format_table(rows, label_header="delta"))
    print(_cost_note(inputs, costs.recomputed))
    return _document(inputs, costs.recomputed, {
        "sweep": [{"delta": d, **row.to_dict()} for d, row in zip(deltas, rows, strict=True)]})


def _run_replay(inputs: _Inputs, sink: Any) -> dict[str, Any]:
    """Print the summary table, send the recording if asked; return the JSON document."""
    from replay import reshape, summary

    result = reshape.replay(inputs.columns, inputs.logged, inputs.settings)
    report = summary.summarize(inputs.columns, result.costs.cost, result.result)
    print(summary.format_table([*report.episodes, report.overall]))
    print(_cost_note(inputs, result.costs.recomputed))
    if sink is not None:
        _record(sink, result, inputs)
    return _document(inputs, result.costs.recomputed, {
        "overall": report.overall.to_dict(), "per_episode": [r.to_dict() for r in report.episodes]})


def _record(sink: Any, result: Any, inputs: _Inputs) -> None:
    """Send the replay to Rerun."""
    from replay import sinks, viewer

    layout = viewer.layout_parameters(result)
    sinks.send_recording(sink, viewer.replay_blueprint(*layout), lambda rec: viewer.log_replay(
        rec, result, inputs.metadata, inputs.log), viewer.application_id(layout))
    if sink.kind == "save":
        print(f"wrote {sink.target}")


def one_log(path: Path) -> Path:
    """``path``, or the one log inside the folder ``path`` (as ``analyze`` and ``verify`` search
    folders).

    Raises:
        ScpsError: a folder with no log, or with more than one (they are listed).
    """
    from record.logs.logread import find_logs

    if not path.is_dir():
        return path
    logs = find_logs([path])
    if len(logs) > 1:
        shown = ", ".join(str(log) for log in logs[:4]) + (", ..." if len(logs) > 4 else "")
        raise ScpsError(f"{path}: a folder of {len(logs)} logs; replay takes one: {shown}")
    return logs[0]


def run(args: argparse.Namespace) -> int:
    """Run ``scps replay``."""
    from replay.summary import to_json
    from scps.outputs import write_text

    args.log = one_log(args.log)
    sink = _sink(args)
    _check_outputs(args, sink)
    deltas = _budgets(args.sweep) if args.sweep is not None else None
    inputs = _load(args)
    document = _run_replay(inputs, sink) if deltas is None else _run_sweep(inputs, deltas)
    if args.json is not None:
        write_text(args.json, to_json(document), inputs=_inputs(args))
    return 0
