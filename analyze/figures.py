"""The paper's figures with matplotlib (object API, Agg canvas: no display, no global state).

* :func:`plot_action_rates` (Fig. 2): action-selection rates in steps with ``ttc_front`` < 3 s,
  one bar per (series, action) with SEM error bars across experiments (none for a series of one
  experiment; the title says which);
* :func:`plot_kl_sweep` (Fig. 3): collision and cost rate against the KL budget (log x axis),
  mean with a ±SEM band, the projection's level with its band for reference (both bands in the
  legend; no band with one experiment, and the title says so), and a shaded region where the
  adaptive method has *converged to the projection*. Rule
  (:func:`analyze.analysis.converged_deltas`): a budget counts as converged when, averaged
  over experiments, at least 99 % of the steps that reached the KL test ended in the PROJECTION
  branch (``projection_share`` >= 0.99; steps whose cost was
  uniform, where every method returns the filtered policy, do not count);
* :func:`plot_cost_breakdown`: the cost rate of each configuration stacked by norm (weight x
  violations per hour, so the stack sums to the cost rate), one horizontal bar per
  configuration; re-costed stand-ins (:mod:`analyze.analysis`) are hatched and marked ``†``.

Axis labels and units come from :mod:`scps.units`, as in the tables.

Each ``plot_*`` function returns ``(fig, axes)``; :func:`save` writes PNG and PDF. The
``*_inputs`` helpers pick the paper's configurations from an :class:`Analysis`.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.container import BarContainer
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from analyze.analysis import Analysis, converged_deltas, kl_sweep
from analyze.load import custom_norm_weights, is_ablation
from analyze.paper import METHOD_ORDER, PAPER_DELTA, method_label
from analyze.stats import sem
from scps import units
from scps.costs import ACTION_NAMES, NORM_NAMES
from scps.outputs import atomic_output
from scps.units import COLLISION_RATE, COST_RATE

_ACTION_LABELS = ("Lane Left", "Idle", "Lane Right", "Faster", "Slower")


def _figure(ncols: int = 1, width: float = 6.4, height: float = 4.0) -> tuple[Figure, Any]:
    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.subplots(1, ncols, squeeze=True)


# ----------------------------------------------------------------------------- Fig. 2
def plot_action_rates(rates: pd.DataFrame, series: Mapping[str, str], *,
                      ttc_below_s: float = 3.0) -> tuple[Figure, Axes]:
    """Grouped bars of action-selection rates with SEM error bars.

    Args:
        rates: per (config, experiment) rates, one column per ACTION_NAMES
            (:func:`analyze.metrics.action_rates`).
        series: legend label -> configuration id, in drawing order.
        ttc_below_s: the conditioning threshold, for the title.

    Returns:
        (fig, ax): 5 x len(series) bars, one error-bar container per series of two or more
        experiments.
    """
    fig, ax = _figure()
    x = np.arange(len(ACTION_NAMES))
    width = 0.8 / max(len(series), 1)
    counts = []
    for i, (label, config) in enumerate(series.items()):
        values = rates.xs(config, level="config")[list(ACTION_NAMES)]
        counts.append(len(values))
        spread = sem(values.to_numpy(dtype=float).T) if len(values) >= 2 else None
        ax.bar(x + (i - (len(series) - 1) / 2) * width, values.mean().to_numpy(dtype=float),
               width, yerr=spread, capsize=3, label=label)
    ax.set_xticks(x, _ACTION_LABELS)
    ax.set_ylabel(f"Share of steps with TTC < {ttc_below_s:g} s")
    ax.set_ylim(0, 1)
    ax.set_title(f"Action selection for TTC < {ttc_below_s:g} s "
                 f"({units.spread_caption(counts, 'error bars')})")
    ax.legend(loc="upper left")
    return fig, ax


def action_rate_inputs(analysis: Analysis, *, env: str = "in-distribution",
                       profiles: Sequence[str] = ("cautious", "efficient"),
                       delta: float = PAPER_DELTA) -> dict[str, str]:
    """Fig. 2's series: unsupervised, then adaptive (``delta``) under each profile present."""
    series: dict[str, str] = {}
    unsupervised = analysis.find(method="unsupervised", env=env, variant="",
                                 recosted_from=None)
    if unsupervised is not None:
        series["Unsupervised"] = unsupervised
    for profile in profiles:
        config = analysis.find(method="adaptive", env=env, profile=profile, filter=True,
                               delta=delta, variant="")
        if config is not None:
            series[f"{method_label('adaptive', delta)}, {profile}"] = config
    return series


# ----------------------------------------------------------------------------- Fig. 3
def plot_kl_sweep(summary: pd.DataFrame, sweep: Mapping[float, str], *,
                  projection: str | None = None, converged: Sequence[float] = ()
                  ) -> tuple[Figure, np.ndarray]:
    """Collision and cost rate against the KL budget.

    Args:
        summary: the analysis summary (indexed by (config, metric)).
        sweep: KL budget delta -> adaptive configuration id.
        projection: the projection configuration, drawn as a dashed level with its SEM band.
        converged: budgets where adaptive has converged to the projection (shaded from
            halfway, on the log axis, between the smallest one and the budget below it, to the
            end of the axis).

    Returns:
        (fig, axes): two axes (collision rate, cost rate in 10^2/hr), each with one
        fill_between band per curve whose every point has two or more experiments, every
        band in the legend with its curve.
    """
    fig, axes = _figure(ncols=2, width=10.0)
    deltas = np.array(sorted(sweep))
    counts: list[int] = []
    for ax, shown in zip(axes, (COLLISION_RATE, COST_RATE), strict=True):
        legend: list[tuple[Any, str]] = []
        mean, spread, n = _curve(summary, [sweep[d] for d in deltas], shown)
        line, = ax.plot(deltas, mean, marker="o")
        legend.append(_with_band(ax, line, deltas, mean, spread, n, "Adaptive", alpha=0.25))
        counts += n
        if projection is not None and len(deltas):
            level, band, m = _curve(summary, [projection], shown)
            flat = ax.axhline(level[0], color="k", linestyle="--", linewidth=1)
            legend.append(_with_band(ax, flat, deltas, np.full(len(deltas), level[0]),
                                     np.full(len(deltas), band[0]), m, "Projection",
                                     color="k", alpha=0.08))
            counts += m
        left, right = deltas.min() / 1.5, deltas.max() * 1.5
        if len(converged):
            legend.append((ax.axvspan(_span_start(deltas, min(converged)), right,
                                      color="tab:green", alpha=0.15), "Converged to projection"))
        ax.set_xscale("log")
        ax.set_xlim(left, right)
        ax.set_xticks(deltas, [f"{d:g}" for d in deltas])  # plain labels: no mathtext
        ax.minorticks_off()
        ax.set_xlabel("KL budget δ")
        ax.set_ylabel(shown.header)
        ax.legend([h for h, _ in legend], [label for _, label in legend], loc="upper right",
                  fontsize=8)
    fig.suptitle(f"Effect of the KL budget on adaptive-β SCPS "
                 f"({units.spread_caption(counts, 'bands')})")
    return fig, axes


def _with_band(ax: Axes, line: Any, x: np.ndarray, mean: np.ndarray, spread: np.ndarray,
               n: Sequence[int], name: str, **style: Any) -> tuple[Any, str]:
    """Shade mean ± spread under ``line`` when every point has two or more experiments (a
    SEM); returns the legend entry: (line and band together, label)."""
    if min(n, default=0) < 2:
        return line, f"{name} (mean)"
    color = style.pop("color", line.get_color())
    band = ax.fill_between(x, mean - spread, mean + spread, color=color, **style)
    return (band, line), f"{name} (mean ± 1 SEM)"


def _span_start(deltas: np.ndarray, first: float) -> float:
    """Where the shading starts: midway (log scale) between ``first`` and the budget below."""
    below = deltas[deltas < first]
    return float(np.sqrt(below.max() * first)) if below.size else first / 1.5


def _curve(summary: pd.DataFrame, configs: Sequence[str], shown: units.Quantity
           ) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Printed means, SEMs (0 where undefined) and experiment counts of one metric."""
    stats = summary.reindex([(c, shown.metric) for c in configs])
    return (stats["mean"].to_numpy(dtype=float) * shown.scale,
            np.nan_to_num(stats["sem"].to_numpy(dtype=float) * shown.scale),
            [int(n) for n in np.nan_to_num(stats["n"].to_numpy(dtype=float))])


def kl_sweep_inputs(analysis: Analysis, *, env: str = "in-distribution",
                    profile: str = "cautious") -> tuple[dict[float, str], str | None, list[float]]:
    """Fig. 3's inputs: (delta -> adaptive config, projection config, converged deltas)."""
    sweep = kl_sweep(analysis, env=env, profile=profile)
    shares = {d: analysis.stat(c, "projection_share") for d, c in sweep.items()}
    projection = analysis.find(method="projection", env=env, profile=profile, filter=True,
                               variant="")
    return sweep, projection, converged_deltas(shares)


# ----------------------------------------------------------------------------- cost breakdown
#: hatch of a re-costed stand-in's bar, and its mark after the label
STAND_IN_HATCH, STAND_IN_MARK = "///", " †"
#: height of one line of the breakdown's legend at its font size, inches
LEGEND_LINE_IN = 0.19


def plot_cost_breakdown(analysis: Analysis, configs: Sequence[str]) -> tuple[Figure, Axes]:
    """Horizontal stacked bars: each configuration's cost rate split by norm (weight x
    violations per hour), the first configuration at the top; the built-ins, then
    the custom norms of the configurations' profiles, by name.

    A re-costed stand-in (``recosted_from``: a recorded profile's runs costed under another
    profile) is hatched, its label ends in ``†``, and the legend says what that means.

    Args:
        analysis: the analysis (summary means and the profiles' norm weights).
        configs: configuration ids, one bar each, in order.

    Returns:
        (fig, ax): one bar container per norm, len(configs) bars each.
    """
    stand_in = np.array([isinstance(analysis.configs.at[c, "recosted_from"], str)
                         for c in configs])
    custom = [c[len("weight_"):] for c in custom_norm_weights(analysis.configs)]
    norms = (*NORM_NAMES, *custom)
    legend_lines = len(norms) + (2 if stand_in.any() else 0)
    # the legend stands right of the bars, never on them: the figure is tall enough for it
    fig, ax = _figure(width=10.0, height=max(1.4 + 0.28 * len(configs),
                                              0.9 + LEGEND_LINE_IN * legend_lines))
    y = np.arange(len(configs))
    left = np.zeros(len(configs))
    for norm in norms:
        weights = analysis.configs.loc[list(configs), f"weight_{norm}"].to_numpy(dtype=float)
        rates = np.array([analysis.stat(c, f"violations_per_hour_{norm}") for c in configs])
        width = np.nan_to_num(weights * rates) * COST_RATE.scale
        bars = ax.barh(y, width, 0.7, left=left, label=norm)
        for patch, hatched in zip(bars, stand_in, strict=True):
            if hatched:
                patch.set_hatch(STAND_IN_HATCH)
                patch.set_edgecolor("white")
        left += width
    labels = [short_label(analysis, c) + (STAND_IN_MARK if hatched else "")
              for c, hatched in zip(configs, stand_in, strict=True)]
    ax.set_yticks(y, labels, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel(COST_RATE.header)
    ax.set_title("Norm violation cost by norm")
    # one plain patch per norm: the bars' own patches are hatched where a stand-in comes first
    bars = [c for c in ax.containers if isinstance(c, BarContainer)]
    handles: list[Any] = [Patch(facecolor=b.patches[0].get_facecolor()) for b in bars]
    names = [str(b.get_label()) for b in bars]
    if stand_in.any():
        sources = sorted({str(analysis.configs.at[c, "recosted_from"])
                          for c, hatched in zip(configs, stand_in, strict=True) if hatched})
        handles.append(Patch(facecolor="lightgrey", edgecolor="white", hatch=STAND_IN_HATCH))
        names.append(f"† re-costed stand-in ({', '.join(sources)} runs,\ncosts of the profile "
                     "shown)")
    ax.legend(handles, names, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0,
              fontsize=8)
    return fig, ax


def short_label(analysis: Analysis, config: str) -> str:
    """``Adaptive (δ = 0.1) · cautious · in-distribution`` (``no filter`` when ablated)."""
    row = analysis.configs.loc[config]
    parts = [method_label(row["method"], row["delta"], row["beta"]), str(row["profile"]),
             str(row["env"])]
    if is_ablation(row["method"], row["filter"]):
        parts.insert(1, "no filter")
    return " · ".join(parts)


def breakdown_inputs(analysis: Analysis) -> list[str]:
    """The tables' configurations (no ablations, paper parameters, no variants), in table
    order."""
    configs = analysis.configs
    ablations = np.array([is_ablation(m, f) for m, f in zip(configs["method"], configs["filter"],
                                                            strict=True)], dtype=bool)
    keep = configs[~ablations & (configs["variant"] == "")
                   & (configs["delta"].isna() | (configs["delta"] == PAPER_DELTA))]
    return sorted(map(str, keep.index), key=lambda c: (
        str(configs.at[c, "env"]), str(configs.at[c, "profile"]),
        METHOD_ORDER.index(configs.at[c, "method"]) if configs.at[c, "method"] in METHOD_ORDER
        else len(METHOD_ORDER)))


# ----------------------------------------------------------------------------- saving
#: savefig metadata of the PNG and the PDF: no dates (the PDF's CreationDate is otherwise now)
PNG_PDF_METADATA: tuple[dict[str, None], dict[str, None]] = ({}, {"CreationDate": None})


def save(fig: Figure, directory: Path, name: str, *, inputs: Iterable[Path] = ()) -> list[Path]:
    """Write ``<directory>/<name>.png`` (150 dpi) and ``.pdf`` atomically (never over one of
    ``inputs``: :func:`scps.outputs.atomic_output`); returns the paths.

    The files carry no creation date, so the same figure gives the same bytes (with the same
    matplotlib): committed figures can be checked against regenerated ones.
    """
    directory.mkdir(parents=True, exist_ok=True)
    paths = [directory / f"{name}.png", directory / f"{name}.pdf"]
    for path, metadata in zip(paths, PNG_PDF_METADATA, strict=True):
        with atomic_output(path, inputs=inputs) as temporary:
            fig.savefig(temporary, dpi=150, metadata=metadata, format=path.suffix[1:])
    return paths
