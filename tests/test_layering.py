"""Layering: the core imports numpy/scipy only; the log reader needs no simulator or torch."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

HEAVY = ("torch", "highway_env", "gymnasium", "stable_baselines3", "mcap", "rerun", "pandas",
         "matplotlib")


def _imported_after(statement: str) -> set[str]:
    code = (f"import sys; {statement}; "
            f"print(','.join(m for m in {HEAVY!r} if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=120).stdout.strip()
    return set(out.split(",")) - {""}


@pytest.mark.parametrize("module", ["scps", "scps.shaping", "scps.costs", "scps.profiles",
                                    "scps.scene"])
def test_core_imports_numpy_and_scipy_only(module: str) -> None:
    assert _imported_after(f"import {module}") == set()


def test_log_reader_imports_no_simulator_or_torch() -> None:
    loaded = _imported_after("import record.logs.logfile, record.logs.logread, record.sim.scenes, "
                             "record.logs.verify")
    assert loaded <= {"mcap"}, loaded


def test_cli_help_imports_nothing_heavy() -> None:
    loaded = _imported_after("from scps.cli import build_parser; build_parser()")
    assert not loaded & {"torch", "highway_env", "stable_baselines3", "rerun"}, loaded


def test_runner_modules_import_each_other_without_a_cycle() -> None:
    """record.runner's modules, every import counted (also inside functions): no cycle, and no
    module imports another's private names (ray_backend once took run's ``_init_worker``)."""
    import ast

    folder = Path(__file__).resolve().parents[1] / "record" / "runner"
    graph: dict[str, set[str]] = {}
    for path in folder.glob("*.py"):
        imported: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("record.runner."):
                name = (node.module or "").removeprefix("record.runner.")
                imported.add(name)
                private = [a.name for a in node.names if a.name.startswith("_")]
                assert not private, f"{path.stem} imports {name}'s private {private}"
        graph[path.stem] = imported - {path.stem}

    def visit(module: str, trail: tuple[str, ...]) -> None:
        assert module not in trail, f"import cycle: {' -> '.join((*trail, module))}"
        for other in graph.get(module, ()):
            visit(other, (*trail, module))

    for module in graph:
        visit(module, ())
