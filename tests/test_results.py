"""The committed ``results/`` must be exactly what the analysis makes of the committed dataset.

``results/README.md`` gives the command that wrote them; this test runs its dataset form
(``scps analyze results/dataset --paper --tables T --figures F --json J``) into a temporary
directory and compares every generated file byte for byte with the committed one. A changed
metric, table layout, claim rule or figure without re-generating ``results/`` fails here.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from scps.cli import main

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "results"
DATASET = RESULTS / "dataset"


@pytest.fixture(scope="module")
def regenerated(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The outputs of README's command, run from the repository root (the JSON report names
    the dataset path as given: ``results/dataset``)."""
    out = tmp_path_factory.mktemp("results")
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(ROOT)
        code = main(["analyze", "results/dataset", "--paper", "--tables", str(out),
                     "--figures", str(out), "--json", str(out / "report.json")])
    assert code == 0
    return out


def test_dataset_is_committed() -> None:
    manifest = json.loads((DATASET / "manifest.json").read_text())
    assert manifest["logs"], "the results dataset lists no logs"


def test_every_committed_output_regenerates(regenerated: Path) -> None:
    generated = sorted(p.name for p in regenerated.iterdir() if p.is_file())
    assert {"table2.md", "table3.md", "table5.md", "claims.md", "fig2_action_rates.png", "fig3_kl_sweep.pdf",
            "report.json", "metrics.csv"} <= set(generated)
    for name in generated:
        committed = RESULTS / name
        assert committed.is_file(), f"results/{name} is generated but not committed"
        if name.endswith((".png", ".pdf")) and not _same_matplotlib():
            continue  # rendered by another matplotlib: the bytes may differ, the data do not
        assert committed.read_bytes() == (regenerated / name).read_bytes(), (
            f"results/{name} differs from what the analysis makes of results/dataset")


def _same_matplotlib() -> bool:
    """Whether the committed figures were written by the installed matplotlib (the PNG's
    Software chunk names its version)."""
    import matplotlib

    stamp = f"Matplotlib version{matplotlib.__version__}".encode()
    return stamp in (RESULTS / "fig2_action_rates.png").read_bytes()


def test_nothing_stale_is_committed(regenerated: Path) -> None:
    handwritten = {"README.md"}
    committed = {p.name for p in RESULTS.iterdir() if p.is_file()} - handwritten
    stale = committed - {p.name for p in regenerated.iterdir()}
    assert not stale, f"committed but no longer generated: {sorted(stale)}"
