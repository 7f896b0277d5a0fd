"""Regenerate the replay screenshots in docs/ (a changed decision and a crash), as the README
shows them.

Usage (from the repository root, in the project's environment; a few minutes)::

    python docs/screenshots.py [--out docs] [--port 9877]

1. ``scps replay tests/fixtures/...mcap --profile efficient --save changed.rrd``: the shipped
   log replayed under the other profile; the screenshot is taken at its first changed decision.
2. ``scps record --method unsupervised --env zero-shot --episodes 4 --seed 239`` then
   ``scps replay --save crash.rrd``: the first crash of the unsupervised agent.

Both recordings are opened in Rerun's headless viewer (:mod:`replay.headless`; Mesa's software
Vulkan serves without a GPU) and the whole window is saved in the viewer's dark theme as
``replay_changed.png`` and ``replay_crash.png``, and in its light theme as
``replay_changed_light.png`` and ``replay_crash_light.png``. The script stops with a message if
a view reports an error.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

from record.logs.logread import read_columns
from replay import headless
from replay.reshape import logged_settings, override_settings, replay
from scps.cli import main as scps

ROOT = Path(__file__).resolve().parent.parent
FIXTURE = ROOT / "tests" / "fixtures" / "in-distribution_adaptive_cautious_3ep.mcap"
CRASH_RUN = ["--method", "unsupervised", "--env", "zero-shot", "--episodes", "4", "--seed",
             "239", "--workers", "1", "--no-progress"]


def first_changed_step(log: Path, profile: str) -> int:
    """The first step (global index) whose replayed arg-max differs from the logged action."""
    contents, columns = read_columns(log)
    logged = logged_settings(contents.metadata)
    result = replay(columns, logged, override_settings(logged, profile=profile))
    changed = np.flatnonzero(np.argmax(result.result.probs, axis=1) != columns["action"])
    if not changed.size:
        raise SystemExit(f"{log}: no decision changes under profile {profile!r}")
    return int(changed[0])


def first_crash_step(log: Path) -> int:
    """The first crashed step (global index) of a log."""
    crashed = np.flatnonzero(read_columns(log)[1]["crashed"])
    if not crashed.size:
        raise SystemExit(f"{log}: no crash to show")
    return int(crashed[0])


def shoot(recording: Path, step: int, out: Path, port: int) -> None:
    """Open ``recording`` in a fresh viewer, refuse any view with an error report, screenshot
    ``step`` in the dark theme to ``out`` and in the light theme to ``<out>_light.png``.

    One fresh viewer per recording: a viewer keeps the layout (and its axis ranges) of the first
    recording of an application it was shown.
    """
    with headless.headless_viewer(port) as viewer:
        views = headless.open_recording(viewer, recording)
        broken = [f"{v.name}: {'; '.join(v.reports)}" for v in views if v.reports]
        if broken:
            raise SystemExit("views with viewer error reports: " + ", ".join(broken))
        for theme, path in (("dark", out), ("light", out.with_name(f"{out.stem}_light.png"))):
            headless.set_theme(viewer, port, theme)
            headless.screenshot(viewer, step, path)
            print(f"wrote {path} (step {step}, {theme} theme)")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "docs")
    parser.add_argument("--port", type=int, default=9877, help="headless viewer port")
    args = parser.parse_args()
    reason = headless.unavailable()
    if reason is not None:
        print(f"cannot start a headless Rerun viewer: {reason}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        changed = work / "changed.rrd"
        if scps(["replay", str(FIXTURE), "--profile", "efficient", "--save", str(changed)]):
            return 1
        crash_log = work / "crash.mcap"
        if scps(["record", *CRASH_RUN, "--out", str(crash_log)]):
            return 1
        crash = work / "crash.rrd"
        if scps(["replay", str(crash_log), "--save", str(crash)]):
            return 1
        shoot(changed, first_changed_step(FIXTURE, "efficient"), args.out / "replay_changed.png",
              args.port)
        shoot(crash, first_crash_step(crash_log), args.out / "replay_crash.png", args.port + 1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
