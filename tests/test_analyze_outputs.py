"""Tables, figures and the JSON report on a small synthetic grid of the paper's configurations."""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest
from matplotlib.collections import PolyCollection
from matplotlib.container import BarContainer, ErrorbarContainer
from synthetic_logs import write_grid

from analyze import figures, tables
from analyze.analysis import Analysis, analyse
from analyze.load import RecostPlan, is_ablation, load
from analyze.paper import METHOD_ORDER, load_paper, method_label
from analyze.report import to_json_dict
from record.runner.config import RunConfig
from scps import units
from scps.profiles import load_profile

IN, ZERO = "in-distribution", "zero-shot"


@pytest.fixture(scope="module")
def grid(tmp_path_factory: pytest.TempPathFactory) -> Analysis:
    """Unsupervised, filter, the four shaping methods (cautious), adaptive (efficient), two
    more KL budgets, the adaptive no-filter ablation; zero-shot: unsupervised, adaptive (with
    and without filter). Two experiments of three random episodes each. Fixed is left out
    under the efficient profile, and naive without filter, to test missing cells."""
    root = tmp_path_factory.mktemp("grid")
    base = RunConfig(episodes=3)
    configs = [base.with_(method=m) for m in METHOD_ORDER]
    configs += [base.with_(method=m, profile="efficient") for m in ("adaptive", "naive",
                                                                    "projection")]
    configs += [base.with_(method="adaptive", delta=d) for d in (0.01, 1.0)]
    configs += [base.with_(method="adaptive", filter=False)]
    configs += [base.with_(env=ZERO, method=m) for m in ("unsupervised", "adaptive")]
    configs += [base.with_(env=ZERO, method="adaptive", filter=False)]
    write_grid(root, configs, experiments=2, episodes=3, seed=1)
    plan = RecostPlan(stand_ins=(load_profile("cautious"), load_profile("efficient")))
    return analyse(load([root], recost=plan))


def _cell(analysis: Analysis, config: str | None, metric: str, scale: float = 1.0) -> str:
    return units.mean_sem(analysis.stat(config, metric) * scale,
                          analysis.stat(config, metric, "sem") * scale)


# ----------------------------------------------------------------------------- tables
def test_table2_layout_and_cells(grid: Analysis) -> None:
    table = tables.table2(grid)
    assert [label for label, _ in table.rows] == [
        "Unsupervised", "Filter-Only", "Naive Augment", "Adaptive (δ = 0.1)", "Fixed (β = 0.1)",
        "Projection"]
    assert table.groups == [("Cautious Profile", 3), ("Efficient Profile", 3)]
    assert table.columns == ["Collision Rate (hr⁻¹)", "Cost Rate (10² · hr⁻¹)", "Speed (m/s)"] * 2
    cells = {label: [c.text for c in row] for label, row in table.rows if row is not None}
    adaptive = grid.find(method="adaptive", env=IN, profile="cautious", delta=0.1, filter=True)
    assert cells["Adaptive (δ = 0.1)"][:3] == [
        _cell(grid, adaptive, "collision_rate_per_hour"),
        _cell(grid, adaptive, "cost_rate_per_hour", 0.01), _cell(grid, adaptive, "speed_mps")]
    assert cells["Fixed (β = 0.1)"][3:] == ["—", "—", "—"]  # not recorded under efficient
    stand_in = "in-distribution__unsupervised__efficient"
    assert grid.configs.at[stand_in, "recosted_from"] == "cautious"
    assert cells["Unsupervised"][4] == _cell(grid, stand_in, "cost_rate_per_hour", 0.01) + " †"
    assert cells["Unsupervised"][3] == cells["Unsupervised"][0] + " †"  # same runs
    assert any("† re-costed stand-in" in note for note in table.notes)
    collision = [row[0] for _, row in table.rows if row is not None]
    assert any(c.bold for c in collision)
    lowest = min(grid.stat(c, "collision_rate_per_hour") for c in [
        tables._config(grid, m, IN, "cautious") for m in METHOD_ORDER])
    for c, method in zip(collision, METHOD_ORDER, strict=True):
        config = tables._config(grid, method, IN, "cautious")
        mean = grid.stat(config, "collision_rate_per_hour")
        sem = grid.stat(config, "collision_rate_per_hour", "sem")
        assert c.bold == (mean - lowest <= (0 if math.isnan(sem) else sem) + 1e-12)


def test_table_formats(grid: Analysis) -> None:
    table = tables.table2(grid, load_paper())
    markdown = tables.to_markdown(table).splitlines()
    assert markdown[0] == f"**{table.title}**"
    header = markdown[2].split(" | ")
    assert len(header) == 13 and header[1] == "Cautious Profile: Collision Rate (hr⁻¹)"
    assert header[2] == "Cautious Profile: paper"
    assert markdown[4].startswith("| Unsupervised |") and "| 33.07 ± 2.62 |" in markdown[4]
    rows = list(csv.reader(io.StringIO(tables.to_csv(table))))
    assert len(rows) == 7 and all(len(r) == 14 for r in rows)  # + the Note column
    assert rows[1][2] == "33.07 ± 2.62" and rows[5][10] == "2.94 ± 0.28"
    latex = tables.to_latex(table)
    assert r"\multicolumn{6}{c}{Cautious Profile}" in latex
    assert r"\cmidrule(lr){2-7} \cmidrule(lr){8-13}" in latex
    assert r"33.07 $\pm$ 2.62" in latex and "---" in latex and r"\textbf{" in latex
    assert r"Adaptive ($\bar{\delta}$ = 0.1)" in latex
    text = tables.to_text(table)
    assert "Unsupervised" in text and "33.07 ± 2.62" in text


def test_table2_csv_flags_stand_in_cells(grid: Analysis) -> None:
    """CSV has no notes: the stand-in cells carry † and a Note column says what they are."""
    rows = list(csv.reader(io.StringIO(tables.to_csv(tables.table2(grid)))))
    header, body = rows[0], {row[0]: row for row in rows[1:]}
    assert header[-1] == "Note"
    efficient = [i for i, name in enumerate(header) if name.startswith("Efficient Profile")]
    assert all(body["Unsupervised"][i].endswith(" †") for i in efficient)
    assert not any(cell.endswith("†") for cell in body["Unsupervised"][1:efficient[0]])
    assert body["Unsupervised"][-1] == ("† Efficient Profile: re-costed stand-in: the cautious "
                                        "runs, costed under efficient")
    assert body["Adaptive (δ = 0.1)"][-1] == ""
    assert "\\dag{}" in tables.to_latex(tables.table2(grid))


def test_table3(grid: Analysis) -> None:
    table = tables.table3(grid)
    assert table.columns == ["Collision Rate (hr⁻¹)", "Cost Rate (10² · hr⁻¹)"]
    cells = {label: [c.text for c in row] for label, row in table.rows if row is not None}
    assert cells["Filter-Only"] == ["—", "—"] and cells["Projection"] == ["—", "—"]
    unsupervised = grid.find(method="unsupervised", env=ZERO, profile="cautious")
    assert cells["Unsupervised"][1] == _cell(grid, unsupervised, "cost_rate_per_hour", 0.01)


def test_table5_percent_changes(grid: Analysis) -> None:
    table = tables.table5(grid, load_paper())
    labels = [label for label, _ in table.rows]
    assert labels[0] == "In-Distribution" and labels[5] == "Complex Zero-Shot"
    assert table.rows[0][1] is None and len(table.rows) == 10
    cells = [[c.text for c in row] for _, row in table.rows if row is not None]
    assert cells[0][0] == "—" and cells[0][1] == "+15.00"  # naive: no ablation recorded
    for index, env in ((1, IN), (5, ZERO)):
        nofilter = grid.find(method="adaptive", env=env, profile="cautious", filter=False)
        withfilter = grid.find(method="adaptive", env=env, profile="cautious", filter=True,
                               delta=0.1)
        per_exp = grid.per_experiment
        for column, metric in ((0, "collision_rate_per_hour"), (2, "cost_rate_per_hour")):
            a = per_exp.xs(nofilter, level="config")[metric].mean()
            b = per_exp.xs(withfilter, level="config")[metric].mean()
            expected = "0.00" if a == b == 0 else (
                "+∞" if b == 0 else f"{100 * (a - b) / b:+.2f}")
            assert cells[index][column] == expected
    assert [r[3] for r in cells[4:]] == ["-1.36", "-0.41", "+2.62", "0.00"]


def test_method_label() -> None:
    assert method_label("adaptive", 0.1) == "Adaptive (δ = 0.1)"


def test_every_metric_has_a_unit(grid: Analysis) -> None:
    """metrics.csv and the JSON state the unit of every metric column the analysis makes."""
    assert all(units.unit_of(m) for m in grid.per_experiment.columns)
    with pytest.raises(KeyError, match="no unit known"):
        units.unit_of("mystery_metric")


def test_paper_results_are_complete() -> None:
    paper = load_paper()
    assert paper.groupby("table").size().to_dict() == {2: 36, 3: 12, 5: 16}
    row = paper[(paper["table"] == 2) & (paper["profile"] == "efficient")
                & (paper["method"] == "projection") & (paper["metric"] == "cost_rate_per_hour")]
    assert (row["mean"].item(), row["sem"].item()) == ("2.97", "0.27")
    assert set(paper["method"]) == set(METHOD_ORDER)


def test_overview_lists_every_configuration(grid: Analysis) -> None:
    table = tables.overview(grid)
    assert len(table.rows) == len(grid.configs)
    assert any("(re-costed from cautious)" in label for label, _ in table.rows)


# ----------------------------------------------------------------------------- figures
def test_fig2_bars_and_error_bars(grid: Analysis) -> None:
    series = figures.action_rate_inputs(grid)
    assert list(series) == ["Unsupervised", "Adaptive (δ = 0.1), cautious",
                            "Adaptive (δ = 0.1), efficient"]
    fig, ax = figures.plot_action_rates(grid.action_rates, series)
    bars = [c for c in ax.containers if isinstance(c, BarContainer)]
    assert len(bars) == 3 and all(len(b) == 5 for b in bars)
    assert sum(isinstance(c, ErrorbarContainer) for c in ax.containers) == 3
    rates = grid.action_rates.xs(series["Unsupervised"], level="config")
    heights = [p.get_height() for p in bars[0]]
    assert heights == pytest.approx(rates[["LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER",
                                           "SLOWER"]].mean().to_numpy())
    assert [t.get_text() for t in ax.get_xticklabels()] == ["Lane Left", "Idle", "Lane Right",
                                                           "Faster", "Slower"]


def test_fig3_bands_and_convergence(grid: Analysis) -> None:
    sweep, projection, converged = figures.kl_sweep_inputs(grid)
    assert sorted(sweep) == [0.01, 0.1, 1.0] and projection is not None
    fig, axes = figures.plot_kl_sweep(grid.summary, sweep, projection=projection,
                                      converged=[1.0])
    assert len(axes) == 2
    assert "±1 SEM, n = 2" in fig.get_suptitle()
    for ax in axes:
        assert ax.get_xscale() == "log"
        bands = [c for c in ax.collections if isinstance(c, PolyCollection)]
        assert len(bands) == 2  # adaptive band, projection band
        legend = ax.get_legend()
        assert [t.get_text() for t in legend.get_texts()] == [
            "Adaptive (mean ± 1 SEM)", "Projection (mean ± 1 SEM)", "Converged to projection"]
        assert len(legend.legend_handles) == 3  # each band drawn in the legend with its line
        assert len(ax.patches) == 1  # the converged region
        assert ax.lines[0].get_xdata().tolist() == [0.01, 0.1, 1.0]
    mean = [grid.stat(sweep[d], "cost_rate_per_hour") / 100 for d in (0.01, 0.1, 1.0)]
    assert axes[1].lines[0].get_ydata() == pytest.approx(mean)
    assert figures.converged_deltas({0.01: 0.5, 1.0: 0.995, 10.0: 1.0, 3.0: math.nan}) == [
        1.0, 10.0]
    _, none = figures.plot_kl_sweep(grid.summary, sweep)
    assert all(len(ax.patches) == 0 for ax in none)


def test_cost_breakdown_stacks_to_the_cost_rate(grid: Analysis, tmp_path: Path) -> None:
    configs = figures.breakdown_inputs(grid)
    assert configs and not any(is_ablation(grid.configs.at[c, "method"],
                                           grid.configs.at[c, "filter"]) for c in configs)
    assert "in-distribution__unsupervised__cautious" in configs
    fig, ax = figures.plot_cost_breakdown(grid, configs)
    bars = [c for c in ax.containers if isinstance(c, BarContainer)]
    assert len(bars) == 6 and all(len(b) == len(configs) for b in bars)
    totals = np.sum([[p.get_width() for p in b] for b in bars], axis=0)
    expected = [grid.stat(c, "cost_rate_per_hour") / 100 for c in configs]
    assert totals == pytest.approx(expected)
    labels = [t.get_text() for t in ax.get_yticklabels()]
    assert all(t.get_rotation() == 0 for t in ax.get_yticklabels())  # horizontal, readable
    stand_ins = [isinstance(grid.configs.at[c, "recosted_from"], str) for c in configs]
    assert any(stand_ins)
    assert [label.endswith(" †") for label in labels] == stand_ins
    assert [bool(p.get_hatch()) for p in bars[0]] == stand_ins
    box = ax.get_legend()
    assert box is not None
    legend = [t.get_text() for t in box.get_texts()]
    assert legend[-1].startswith("† re-costed stand-in (cautious runs")
    paths = figures.save(fig, tmp_path / "figs", "breakdown")
    assert [p.suffix for p in paths] == [".png", ".pdf"]
    assert all(p.stat().st_size > 1000 for p in paths)
    assert paths[0].read_bytes()[:4] == b"\x89PNG" and paths[1].read_bytes()[:4] == b"%PDF"


@pytest.mark.parametrize("count", [1, 2, 3, 12])
def test_cost_breakdown_legend_covers_neither_bars_nor_title(grid: Analysis, tmp_path: Path,
                                                             count: int) -> None:
    """With one, two or many configurations (and a stand-in's two-line legend entry), the drawn
    legend lies outside the axes and clear of the title and the tick labels."""
    every = figures.breakdown_inputs(grid)
    stand_in = next(c for c in every if isinstance(grid.configs.at[c, "recosted_from"], str))
    configs = list(dict.fromkeys([stand_in, *every]))[:count]
    fig, ax = figures.plot_cost_breakdown(grid, configs)
    figures.save(fig, tmp_path, f"breakdown{count}")  # draws the figure
    renderer = fig.canvas.get_renderer()  # type: ignore[attr-defined]
    box = ax.get_legend()
    assert box is not None
    legend = box.get_window_extent(renderer)
    figure_box = fig.bbox
    assert not legend.overlaps(ax.get_window_extent(renderer))
    assert not legend.overlaps(ax.title.get_window_extent(renderer))
    assert all(not legend.overlaps(t.get_window_extent(renderer)) for t in ax.get_yticklabels())
    assert figure_box.x0 <= legend.x0 and legend.x1 <= figure_box.x1
    assert figure_box.y0 <= legend.y0 and legend.y1 <= figure_box.y1  # nothing cut off


# ----------------------------------------------------------------------------- JSON
def test_json_report_contract(grid: Analysis) -> None:
    report = to_json_dict(grid, load_paper())
    text = json.dumps(report, allow_nan=False)
    assert json.loads(text) == report
    assert report["schema"] == "scps-analyze/1"
    entries = {c["config"]: c for c in report["configurations"]}
    assert len(entries) == len(grid.configs)
    for entry in entries.values():
        for key in ("method", "profile", "delta", "beta", "filter", "env", "experiments",
                    "episodes", "steps"):
            assert key in entry
        for metric in ("collision_rate_per_hour", "cost_rate_per_hour", "speed_mps"):
            assert set(entry[metric]) >= {"mean", "sem", "ci95"}
            assert len(entry[metric]["ci95"]) == 2
        assert isinstance(entry["experiments"], int)
        assert entry["speed_mps"]["n"] == entry["experiments"]
    unsupervised = entries["in-distribution__unsupervised__cautious"]
    assert unsupervised["paper"] == {
        "table": 2, "collision_rate_per_hour": {"mean": 33.07, "sem": 2.62},
        "cost_rate_per_hour": {"mean": pytest.approx(6290.0), "sem": pytest.approx(21.0)},
        "speed_mps": {"mean": 29.71, "sem": 0.01}}
    adaptive = entries["in-distribution__adaptive__cautious__delta0.1"]
    assert adaptive["delta"] == 0.1 and adaptive["beta"] is None
    assert adaptive["paired_vs_unsupervised"]["baseline"] == \
        "in-distribution__unsupervised__cautious"
    assert adaptive["collision_rate_per_hour"]["mean"] == \
        pytest.approx(grid.stat("in-distribution__adaptive__cautious__delta0.1",
                                "collision_rate_per_hour"))
    ablation = entries["zero-shot__adaptive-nofilter__cautious__delta0.1"]
    assert ablation["filter"] is False
    assert ablation["filter_ablation"]["with_filter"] == "zero-shot__adaptive__cautious__delta0.1"
    assert ablation["paper"] == {"table": 5, "collision_rate_change_pct": 67.03,
                                 "cost_rate_change_pct": -0.41}
    assert entries["in-distribution__unsupervised__efficient"]["recosted_from"] == "cautious"
    assert set(adaptive["metrics"]) >= {"success_rate", "violation_rate_SpeedNorm",
                                        "lane_occupancy_0", "ttc_below_3s", "episode_length_s"}


def test_figures_of_one_experiment_promise_no_sem(tmp_path: Path) -> None:
    """n = 1: no error bars, no bands, and the titles say so instead of promising them."""
    base = RunConfig(episodes=2)
    configs = [base.with_(method="unsupervised"), base.with_(method="projection"),
               *(base.with_(method="adaptive", delta=d) for d in (0.1, 1.0))]
    write_grid(tmp_path, configs, experiments=1, episodes=2, seed=2)
    single = analyse(load([tmp_path]))
    fig, ax = figures.plot_action_rates(single.action_rates, figures.action_rate_inputs(single))
    assert not any(isinstance(c, ErrorbarContainer) for c in ax.containers)
    assert "n = 1: no error bars" in ax.get_title() and "SEM" not in ax.get_title()
    sweep, projection, _ = figures.kl_sweep_inputs(single)
    fig, axes = figures.plot_kl_sweep(single.summary, sweep, projection=projection)
    assert "n = 1: no bands" in fig.get_suptitle() and "SEM" not in fig.get_suptitle()
    for panel in axes:
        assert not [c for c in panel.collections if isinstance(c, PolyCollection)]
        box = panel.get_legend()
        assert box is not None
        assert [t.get_text() for t in box.get_texts()] == [
            "Adaptive (mean)", "Projection (mean)"]
    assert tables.table2(single).notes[0].startswith("Mean of one experiment (no SEM with n = 1).")
