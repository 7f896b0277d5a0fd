"""Layering: the core imports numpy/scipy only; the log reader needs no simulator or torch."""

from __future__ import annotations

import ast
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


# ----------------------------------------------------------------------------- import cycles
PACKAGES = ("scps", "record", "analyze", "replay")
ROOT = Path(__file__).resolve().parent.parent


def _modules() -> dict[str, Path]:
    """Module name -> file of every module of the packages."""
    out = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def import_graph(modules: dict[str, Path]) -> dict[str, set[str]]:
    """Module -> the project modules it imports anywhere in its text: at the top, inside
    functions and under ``if TYPE_CHECKING`` (a type-only import is a dependency too)."""

    def known(name: str) -> str:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name

    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        deps: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                deps.update(known(alias.name) for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
                deps.add(known(node.module))
                deps.update(f"{node.module}.{alias.name}" for alias in node.names
                            if f"{node.module}.{alias.name}" in modules)
        graph[name] = deps - {"", name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        for other in sorted(graph[node]):
            if other not in index:
                visit(other)
                low[node] = min(low[node], low[other])
            elif other in stack:
                low[node] = min(low[node], index[other])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return found


def test_cycle_finder_finds_a_cycle_and_only_cycles() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
    assert cycles(graph) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_the_import_graph_sees_type_only_and_function_imports(tmp_path: Path) -> None:
    (tmp_path / "a.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                                   "    from b import X\n")
    (tmp_path / "b.py").write_text("def f():\n    import a\n")
    modules = {"a": tmp_path / "a.py", "b": tmp_path / "b.py"}
    assert cycles(import_graph(modules)) == [["a", "b"]]


def test_the_core_has_no_import_cycle() -> None:
    """scps.terms <- scps.costs <- scps.profiles, each above the modules it imports."""
    graph = import_graph(_modules())
    assert [c for c in cycles(graph) if c[0].startswith("scps")] == []


#: cycles still to break (#22 item 6 broke record.runner.ray_backend <-> run). Left: the log
#: writer counts an old ``.partial``'s finished episodes with the reader (a function-level import
#: in ``logfile.finished_episodes``), and the reader parses metadata, which names LogError
KNOWN_CYCLES = [["record.logs.logfile", "record.logs.logread", "record.logs.metadata"]]


def test_no_package_has_an_import_cycle_beyond_the_known_ones() -> None:
    graph = import_graph(_modules())
    assert [c for c in cycles(graph) if c not in KNOWN_CYCLES] == []
