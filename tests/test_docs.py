"""The documents the code and README cite exist in the repository, and every Python block of
README.md and docs/ runs as written."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = [*ROOT.glob("*.md"), *(p for d in ("scps", "record", "analyze", "replay", "tests",
                                             "benchmarks", "docs") for p in (ROOT / d).rglob("*")
                                  if p.suffix in {".py", ".md"})]


def test_every_cited_doc_exists() -> None:
    cited = {(source, name) for source in SOURCES
             for name in re.findall(r"docs/[\w.-]+\.md", source.read_text(encoding="utf-8"))}
    assert any(name == "docs/semantics.md" for _, name in cited)
    missing = sorted(f"{s.relative_to(ROOT)} cites {name}" for s, name in cited
                     if not (ROOT / name).is_file())
    assert not missing, missing


def test_no_code_cites_the_reference_notes_outside_the_repository() -> None:
    notes = "cost-" + "semantics.md"  # the method notes kept beside the repository, not in it
    cites = [s.relative_to(ROOT) for s in SOURCES if s.suffix == ".py"
             and notes in s.read_text(encoding="utf-8")]
    assert not cites, cites


# ----------------------------------------------------------------------------- Python blocks
#: a comment right before a ```python block that says how the test runs it:
#:   <!-- docs-test: files PATH ... -->  run it with a recorded log (the fixture) at each PATH
#:   <!-- docs-test: same-as MODULE:FUNCTION -->  run it in that module's namespace; the function
#:       it defines must give what the shipped one gives
#:   <!-- docs-test: fragment REASON -->  not a program (e.g. a signature): not run, and listed
#:       in FRAGMENTS below, so that a block left out is never left out silently
#:   <!-- docs-test: replace OLD => NEW -->  a long run: run with OLD replaced by NEW (a tiny size)
#:   <!-- docs-test: run-by tests/FILE.py::TEST -->  run by that test, which needs a prepared
#:       input (the test must exist and read the block's document)
#: every other block runs as written, in an empty folder, in a fresh interpreter.
MARKER = re.compile(r"<!--\s*docs-test:\s*(files|same-as|fragment|replace|run-by)\s+(.*?)\s*-->"
                    r"\s*\n```python\n")
BLOCK = re.compile(r"```python\n(.*?)```", re.S)
FIXTURE_LOG = ROOT / "tests" / "fixtures" / "in-distribution_adaptive_cautious_3ep.mcap"
#: (document, first line) of every block marked as a fragment
FRAGMENTS = {("docs/write-your-own-norm.md",
              "def my_norm(scene: SceneBatch, context: ActionContext, /, **params) -> np.ndarray:"
              "  # (N, 5)"),
             ("docs/write-your-own-norm.md", "from scps.terms import StatefulTerm"),
             ("docs/write-your-own-norm.md", 'supervisor = Supervisor("stateful.toml")')}


def python_blocks() -> list[tuple[str, int, str, tuple[str, str] | None]]:
    """(document, line, code, (marker kind, argument) or None) of every ```python block of
    README.md and docs/*.md."""
    found = []
    for doc in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        text = doc.read_text(encoding="utf-8")
        markers = {m.end(): (m.group(1), m.group(2)) for m in MARKER.finditer(text)}
        for match in BLOCK.finditer(text):
            line = text.count("\n", 0, match.start()) + 1
            found.append((str(doc.relative_to(ROOT)), line, match.group(1),
                          markers.get(match.start() + len("```python\n"))))
    return found


BLOCKS = python_blocks()


def test_the_docs_have_python_blocks_and_every_marker_is_used() -> None:
    docs = {doc for doc, _, _, _ in BLOCKS}
    assert {"README.md", "docs/log-format.md", "docs/write-your-own-norm.md"} <= docs
    marked = sum(marker is not None for _, _, _, marker in BLOCKS)
    in_text = sum(len(MARKER.findall(p.read_text(encoding="utf-8")))
                  for p in [ROOT / "README.md", *(ROOT / "docs").glob("*.md")])
    assert marked == in_text  # no marker stands anywhere but right before a block
    fragments = {(doc, code.splitlines()[0]) for doc, _, code, marker in BLOCKS
                 if marker is not None and marker[0] == "fragment"}
    assert fragments == FRAGMENTS


def _run_block(code: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])}
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=600)


@pytest.mark.parametrize("doc,line,code,marker", [b for b in BLOCKS if b[3] is None or
                                                   b[3][0] != "fragment"],
                         ids=[f"{b[0]}:{b[1]}" for b in BLOCKS if b[3] is None or
                              b[3][0] != "fragment"])
def test_python_block_runs_as_written(doc: str, line: int, code: str,
                                      marker: tuple[str, str] | None, tmp_path: Path) -> None:
    """Every Python block of README.md and docs/ runs as written (see MARKER)."""
    if marker is not None and marker[0] == "same-as":
        module_name, function = marker[1].split(":")
        check_same_function(code, module_name, function)
        return
    if marker is not None and marker[0] == "run-by":
        test_file, test_name = marker[1].split("::")
        source = (ROOT / test_file).read_text(encoding="utf-8")
        assert f"def {test_name}(" in source and Path(doc).name in source, marker
        return
    if marker is not None and marker[0] == "replace":
        old, new = (part.strip() for part in marker[1].split("=>"))
        assert old in code, f"{doc}:{line}: {old!r} is not in the block"
        code = code.replace(old, new)
    if marker is not None and marker[0] == "files":
        for name in marker[1].split():
            target = tmp_path / name
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(FIXTURE_LOG, target)
    result = _run_block(code, tmp_path)
    assert result.returncode == 0, f"{doc}:{line}:\n{result.stderr[-3000:]}"


def check_same_function(code: str, module_name: str, function: str) -> None:
    """The block, run in ``module_name``'s namespace, defines ``function`` that gives what the
    shipped one gives on random realistic scenes."""
    import importlib

    import numpy as np
    from costs_reference import realistic_scenes

    from scps.costs import action_context
    from scps.profiles import load_profile

    module = importlib.import_module(module_name)
    namespace = dict(vars(module))
    exec(compile(code, f"<{module_name} block>", "exec"), namespace)  # the doc's own code
    rng = np.random.default_rng(0)
    scenes = realistic_scenes(rng, 400)
    context = action_context(scenes, load_profile("cautious"))
    shown, shipped = namespace[function], getattr(module, function)
    assert shown is not shipped
    if not hasattr(shipped, "update"):  # a stateless term
        np.testing.assert_array_equal(shown(scenes, context), shipped(scenes, context))
        return
    # a stateful term: the same costs and states along a few steps of random actions
    states = [term.initial(400) for term in (shown, shipped)]
    for _ in range(4):
        costs = [term.cost(state, scenes, context, 1.0) for term, state in
                 zip((shown, shipped), states, strict=True)]
        np.testing.assert_array_equal(*costs)
        action = rng.integers(0, 5, 400)
        states = [term.update(state, scenes, context, action, 1.0) for term, state in
                  zip((shown, shipped), states, strict=True)]
        assert states[0].keys() == states[1].keys()
        for name in states[0]:
            np.testing.assert_array_equal(states[0][name], states[1][name])
