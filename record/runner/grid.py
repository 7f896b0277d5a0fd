"""Experiment grids: the paper's (Tables 2, 3, 5 and the Fig. 3 sweep) or one read from a file.

A grid is a list of configurations; with E experiments each it becomes E x len(grid) independent
tasks, one output file each (``OUT/<slug>/exp<k>.mcap``).

A grid file is TOML with a ``[defaults]`` table (any RunConfig field) and an array of
``[[run]]`` tables overriding it, e.g.::

    [defaults]
    env = "in-distribution"
    profile = "cautious"

    [[run]]
    method = "adaptive"
    delta = 0.3
"""

from __future__ import annotations

import tomllib
from dataclasses import fields
from pathlib import Path
from typing import Any

from record.runner.config import RunConfig
from scps.errors import ScpsError, read_user_file

PAPER_SWEEP_DELTAS = (0.01, 0.0316, 0.1, 0.3162, 1.0, 3.162, 10.0)
SHAPING_METHODS = ("naive", "adaptive", "fixed", "projection")


def paper_grid(base: RunConfig) -> list[RunConfig]:
    """The paper's configurations, built on ``base`` (model, episodes, seeds, temperature).

    - Table 2, in-distribution: unsupervised and filter (profile-independent behaviour, recorded
      under cautious and re-costed under efficient by the analysis), and naive, adaptive (0.1),
      fixed (0.1), projection under both profiles;
    - Table 3, zero-shot, cautious: all six methods;
    - Table 5: the no-filter ablations of the four shaping methods, cautious, both environments;
    - Fig. 3: adaptive, cautious, in-distribution, delta in PAPER_SWEEP_DELTAS.

    Profiles default to cautious (``base.profile`` is not used). Order: Table 2, the sweep, the
    in-distribution ablation, Table 3, the zero-shot ablation.
    """
    common = base.with_(delta=0.1, beta=0.1, filter=True, profile="cautious")
    indist, zero = common.with_(env="in-distribution"), common.with_(env="zero-shot")
    table2 = [indist.with_(method=m) for m in ("unsupervised", "filter")] + [
        indist.with_(method=m, profile=p) for p in ("cautious", "efficient") for m in SHAPING_METHODS]
    sweep = [indist.with_(method="adaptive", delta=d) for d in PAPER_SWEEP_DELTAS if d != 0.1]
    table3 = [zero.with_(method=m) for m in ("unsupervised", "filter", *SHAPING_METHODS)]
    ablation = [c.with_(method=m, filter=False) for c in (indist, zero) for m in SHAPING_METHODS]
    # cheap in-distribution work first, so a partial grid already fills Table 2 and Fig. 3
    return table2 + sweep + ablation[:4] + table3 + ablation[4:]


_FIELD_TYPES = {f.name: f.type for f in fields(RunConfig)}


def _coerce(source: str, key: str, value: Any) -> Any:
    if key not in _FIELD_TYPES:
        raise ScpsError(f"{source}: unknown key {key!r} (known: {', '.join(_FIELD_TYPES)})")
    default = getattr(RunConfig(), key)
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ScpsError(f"{source}: {key} must be true or false, got {value!r}")
        return value
    if isinstance(default, Path):
        return Path(value)
    if isinstance(default, float | int) and (isinstance(value, bool) or not isinstance(
            value, int | float)):
        raise ScpsError(f"{source}: {key} must be a number, got {value!r}")
    if isinstance(default, str) and not isinstance(value, str):
        raise ScpsError(f"{source}: {key} must be a string, got {value!r}")
    return type(default)(value)


def load_grid(path: Path, base: RunConfig) -> list[RunConfig]:
    """Read a grid file (module docstring) on top of ``base``."""
    data = read_user_file(path, "grid file", tomllib.loads, "TOML")
    unknown = set(data) - {"defaults", "run"}
    if unknown:
        raise ScpsError(f"grid file {str(path)!r}: unknown table(s) {sorted(unknown)}")
    defaults = {k: _coerce(f"{path} [defaults]", k, v) for k, v in data.get("defaults", {}).items()}
    runs = data.get("run", [])
    if not runs:
        raise ScpsError(f"grid file {str(path)!r} has no [[run]] entries")
    return [base.with_(**defaults, **{k: _coerce(f"{path} run {i + 1}", k, v)
                                      for k, v in run.items()})
            for i, run in enumerate(runs)]


def resolve_grid(spec: str, base: RunConfig) -> list[RunConfig]:
    """``paper`` or a grid file path."""
    return paper_grid(base) if spec == "paper" else load_grid(Path(spec), base)
