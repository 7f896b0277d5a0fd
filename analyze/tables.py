"""The paper's tables from an :class:`analyze.analysis.Analysis`, as Markdown, CSV, LaTeX or text.

* :func:`table2`: in-distribution, methods x {cautious, efficient} x {collision rate, cost rate
  (10^2/hr), speed};
* :func:`table3`: zero-shot, cautious, methods x {collision rate, cost rate};
* :func:`table5`: percent change of the collision and cost rates when the filter is removed,
  per shaping method, in-distribution and zero-shot (cautious);
* :func:`overview`: every configuration, for the terminal.

Cells read "mean ± SEM" across experiments (2 decimals; the mean alone when there is a single
experiment, and the note under the table says which); "—" marks a configuration that is not in
the logs. Labels, units and number formats come from :mod:`scps.units`. Collision rates within one SEM
of the lowest of their column are bold (the paper's rule). With ``paper`` (see
:func:`analyze.paper.load_paper`), a "paper" column with the published value follows each of ours.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import pandas as pd

from analyze.analysis import Analysis
from analyze.load import filter_acts, is_ablation
from analyze.paper import (
    METHOD_ORDER,
    PAPER_BETA,
    PAPER_DELTA,
    SHAPING_METHODS,
    method_label,
    paper_cell,
)
from record.sim.envs import IN_DISTRIBUTION_NAME, ZERO_SHOT_NAME
from scps import units
from scps.units import (
    COLLISION_RATE,
    COST_RATE,
    MISSING,
    SPEED,
    SUCCESS_RATE,
    Quantity,
    unit_of,
)

#: the paper's environments by the names ``scps record`` gives them
IN_DISTRIBUTION, ZERO_SHOT = IN_DISTRIBUTION_NAME, ZERO_SHOT_NAME
#: the environment of each paper table (the published values do not depend on our env names)
PAPER_ENVS = {2: IN_DISTRIBUTION, 3: ZERO_SHOT}


@dataclass(frozen=True)
class Cell:
    """One table cell: its text and whether it is emphasised."""

    text: str
    bold: bool = False


@dataclass
class Table:
    """A table with optional column groups and section rows.

    Attributes:
        name: file stem (``table2``...).
        title: caption.
        columns: data column labels (the row label column is ``corner``).
        groups: (label, span) over the data columns, or empty for one header row.
        rows: (label, cells) pairs; cells None marks a section heading.
        notes: lines printed under the table.
        corner: header of the row label column.
        align: ``center`` or ``left``: how Markdown aligns the data columns.
        definitions: (term, meaning) pairs printed after the notes (a legend).
        definitions_title: the line that introduces them (none when empty).
        row_notes: row label -> a remark on that row; CSV adds them as a last ``Note`` column
            (it has no room for the notes), the other formats print the notes instead.
    """

    name: str
    title: str
    columns: list[str]
    groups: list[tuple[str, int]] = field(default_factory=list)
    rows: list[tuple[str, list[Cell] | None]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    corner: str = "Method"
    align: str = "center"
    definitions: list[tuple[str, str]] = field(default_factory=list)
    definitions_title: str = ""
    row_notes: dict[str, str] = field(default_factory=dict)

    def flat_columns(self) -> list[str]:
        """Column labels prefixed by their group (``Cautious Profile: Speed (m/s)``)."""
        if not self.groups:
            return list(self.columns)
        labels: list[str] = []
        for group, span in self.groups:
            start = len(labels)
            labels += [f"{group}: {c}" if group else c for c in self.columns[start:start + span]]
        return labels


#: Table 5 prints percent changes with the paper's 2 decimals
TABLE5_DECIMALS = 2


# ----------------------------------------------------------------------------- cells
def _config(analysis: Analysis, method: str, env: str, profile: str, *, filter: bool = True,
            delta: float = PAPER_DELTA, beta: float = PAPER_BETA) -> str | None:
    return analysis.find(method=method, env=env, profile=profile,
                         filter=filter_acts(method, filter),
                         delta=delta if method == "adaptive" else math.nan,
                         beta=beta if method == "fixed" else math.nan, variant="")


def _stat_cells(analysis: Analysis, configs: Sequence[str | None], column: Quantity
                ) -> list[Cell]:
    """Cells of one metric column; collision rates within one SEM of the column minimum bold."""
    means = [column.shown(analysis.stat(c, column.metric, "mean")) for c in configs]
    sems = [column.shown(analysis.stat(c, column.metric, "sem")) for c in configs]
    finite = [m for m in means if not math.isnan(m)]
    lowest = min(finite) if finite else math.nan
    cells = []
    for mean, sem in zip(means, sems, strict=True):
        spread = 0.0 if math.isnan(sem) else sem
        bold = column.metric == COLLISION_RATE.metric and not math.isnan(mean) \
            and mean - lowest <= spread + 1e-12
        cells.append(Cell(units.mean_sem(mean, sem), bold))
    return cells


def _headers(columns: Sequence[Quantity], paper: bool) -> list[str]:
    out = []
    for column in columns:
        out += [column.header, "paper"] if paper else [column.header]
    return out


def _experiments(analysis: Analysis, configs: Sequence[str | None]) -> list[int]:
    """The experiment counts of the configurations that are in the analysis."""
    return [int(analysis.configs.at[c, "experiments"]) for c in configs
            if c is not None and c in analysis.configs.index]


#: the mark of a re-costed stand-in's cells
STAND_IN_MARK = "†"


def _recorded_profile(analysis: Analysis, config: str | None) -> str | None:
    """The recorded profile a stand-in was re-costed from; None for a recorded configuration."""
    if config is None:
        return None
    source = analysis.configs.at[config, "recosted_from"]
    return source if isinstance(source, str) else None


def _stand_in_note(analysis: Analysis, configs: Sequence[str | None]) -> list[str]:
    used = [c for c in configs if _recorded_profile(analysis, c) is not None]
    if not used:
        return []
    sources = sorted({f"{analysis.configs.at[c, 'method']} ({analysis.configs.at[c, 'profile']}"
                      f" ← {analysis.configs.at[c, 'recosted_from']})" for c in used})
    return [f"{STAND_IN_MARK} re-costed stand-in (recorded profile → shown profile; the same "
            "runs, costed under the shown profile): " + ", ".join(sources) + "."]


def _grid_table(analysis: Analysis, paper: pd.DataFrame | None, *, name: str, title: str, table_no: int,
                env: str, profiles: Sequence[str], columns: Sequence[Quantity],
                grouped: bool, delta: float, beta: float) -> Table:
    """Methods x profiles x metrics (Tables 2 and 3)."""
    has_paper = paper is not None
    table = Table(name, title, [h for _ in profiles for h in _headers(columns, has_paper)])
    if grouped:
        table.groups = [(f"{p.title()} Profile", len(columns) * (2 if has_paper else 1))
                        for p in profiles]
    grid = {(m, p): _config(analysis, m, env, p, delta=delta, beta=beta)
            for m in METHOD_ORDER for p in profiles}
    by_column = {(p, c.metric): _stat_cells(analysis, [grid[(m, p)] for m in METHOD_ORDER], c)
                 for p in profiles for c in columns}
    for i, method in enumerate(METHOD_ORDER):
        cells: list[Cell] = []
        row_notes = []
        for profile in profiles:
            source = _recorded_profile(analysis, grid[(method, profile)])
            if source is not None:
                group = f"{profile.title()} Profile: " if grouped else ""
                row_notes.append(f"{STAND_IN_MARK} {group}re-costed stand-in: the {source} "
                                 f"runs, costed under {profile}")
            for column in columns:
                cell = by_column[(profile, column.metric)][i]
                cells.append(cell if source is None else
                             Cell(f"{cell.text} {STAND_IN_MARK}", cell.bold))
                if has_paper:
                    published = paper_cell(paper, table_no, PAPER_ENVS[table_no], profile,
                                           method, column.metric)
                    cells.append(Cell(published or MISSING))
        table.rows.append((method_label(method, delta, beta), cells))
        if row_notes:
            table.row_notes[method_label(method, delta, beta)] = "; ".join(row_notes)
    table.notes = [f"{units.sem_note(_experiments(analysis, list(grid.values())))} "
                   f"{MISSING} = configuration not in the logs; bold = collision rate within one "
                   "SEM of the column's lowest.",
                   *_stand_in_note(analysis, list(grid.values()))]
    return table


def table2(analysis: Analysis, paper: pd.DataFrame | None = None, *, env: str = IN_DISTRIBUTION,
           profiles: Sequence[str] = ("cautious", "efficient"), delta: float = PAPER_DELTA,
           beta: float = PAPER_BETA) -> Table:
    """The paper's Table 2 (in-distribution metrics across methods and profiles).

    Args:
        analysis: the analysis.
        paper: the published values (:func:`analyze.paper.load_paper`) or None.
        env: environment name of the in-distribution runs.
        profiles: profile column groups.
        delta, beta: which adaptive / fixed configurations represent their method.
    """
    return _grid_table(analysis, paper, name="table2", table_no=2, env=env, profiles=profiles,
                       title="Table 2: in-distribution performance across methods and profiles",
                       columns=(COLLISION_RATE, COST_RATE, SPEED), grouped=True, delta=delta,
                       beta=beta)


def table3(analysis: Analysis, paper: pd.DataFrame | None = None, *, env: str = ZERO_SHOT,
           profile: str = "cautious", delta: float = PAPER_DELTA,
           beta: float = PAPER_BETA) -> Table:
    """The paper's Table 3 (zero-shot, one profile): collision and cost rate per method."""
    return _grid_table(analysis, paper, name="table3", table_no=3, env=env, profiles=[profile],
                       title=f"Table 3: zero-shot performance, {profile} profile",
                       columns=(COLLISION_RATE, COST_RATE), grouped=False, delta=delta, beta=beta)


def table5(analysis: Analysis, paper: pd.DataFrame | None = None, *,
           envs: Sequence[tuple[str, str, str]] = (
               ("In-Distribution", IN_DISTRIBUTION, IN_DISTRIBUTION),
               ("Complex Zero-Shot", ZERO_SHOT, ZERO_SHOT)),
           profile: str = "cautious", delta: float = PAPER_DELTA,
           beta: float = PAPER_BETA) -> Table:
    """The paper's Table 5: percent change of the mean rates when removing the filter.

    The change is ``100 (no-filter - filter) / filter`` of the means over the experiments both
    configurations share (:attr:`Analysis.filter_ablation`), printed with
    :func:`scps.units.signed` (2 decimals; "0.00" only for no change; "+∞" when only the
    filtered rate is 0, :func:`analyze.stats.relative_changes`); "—" when a configuration is
    missing.

    Args:
        analysis: the analysis.
        paper: the published values or None.
        envs: sections as (heading, environment name of our runs, the paper's environment).
        profile, delta, beta: which configurations represent each method.
    """
    metrics = ((COLLISION_RATE.metric, f"{COLLISION_RATE.label} (%)", "collision_rate_change_pct"),
               (COST_RATE.metric, f"{COST_RATE.label} (%)", "cost_rate_change_pct"))
    has_paper = paper is not None
    table = Table("table5", f"Table 5: effect of removing the permissible-action filter, "
                  f"{profile} profile (percent change)",
                  [h for _, label, _ in metrics for h in ([label, "paper"] if has_paper
                                                          else [label])])
    ablation = analysis.filter_ablation
    for heading, env, paper_env in envs:
        table.rows.append((heading, None))
        for method in SHAPING_METHODS:
            config = _config(analysis, method, env, profile, filter=False, delta=delta, beta=beta)
            cells = []
            for metric, _, paper_metric in metrics:
                key = (config, metric)
                value = float(ablation.at[key, "relative_change_pct"]) \
                    if config is not None and not ablation.empty and key in ablation.index \
                    else math.nan
                cells.append(Cell(units.signed(value, TABLE5_DECIMALS)))
                if has_paper:
                    published = paper_cell(paper, 5, paper_env, profile, method,
                                           paper_metric)
                    cells.append(Cell(published or MISSING))
            table.rows.append((method_label(method, delta, beta), cells))
    table.notes = ["Percent change of the mean over shared experiments, no-filter vs filter "
                   "(0.00 = no change at all); "
                   f"{MISSING} = configuration missing; {units.INFINITY[0]} = the filtered rate "
                   "is 0 and the no-filter one is not."]
    return table


def overview(analysis: Analysis) -> Table:
    """Every configuration with its size and headline metrics (the terminal summary)."""
    columns = ["Exp.", "Episodes", "Steps",
               *(q.header for q in (COLLISION_RATE, COST_RATE, SPEED, SUCCESS_RATE))]
    if analysis.recost_profile is not None:
        columns.append(f"{COST_RATE.label} under {analysis.recost_profile} ({COST_RATE.unit})")
    table = Table("overview", "Configurations", columns, corner="Configuration")
    configs = analysis.configs
    order = sorted(configs.index, key=lambda c: (
        configs.at[c, "env"], METHOD_ORDER.index(configs.at[c, "method"])
        if configs.at[c, "method"] in METHOD_ORDER else 99, configs.at[c, "profile"],
        is_ablation(configs.at[c, "method"], configs.at[c, "filter"]), str(c)))
    for config in order:
        row = configs.loc[config]
        cells = [Cell(str(int(row[k]))) if not math.isnan(row[k]) else Cell(MISSING)
                 for k in ("experiments", "episodes", "steps")]
        for column in (COLLISION_RATE, COST_RATE, SPEED, SUCCESS_RATE):
            cells.append(Cell(units.mean_sem(
                column.shown(analysis.stat(config, column.metric)),
                column.shown(analysis.stat(config, column.metric, "sem")))))
        if analysis.recost is not None:
            stats = analysis.recost
            key = (config, COST_RATE.metric)
            mean, sem = (float(stats.at[key, "mean"]), float(stats.at[key, "sem"])) \
                if key in stats.index else (math.nan, math.nan)
            cells.append(Cell(units.mean_sem(COST_RATE.shown(mean), COST_RATE.shown(sem))))
        label = str(config) + (f" (re-costed from {row['recosted_from']})"
                               if isinstance(row["recosted_from"], str) else "")
        table.rows.append((label, cells))
    table.notes = [units.sem_note([int(n) for n in configs["experiments"]])]
    table.definitions = [(q.label, q.definition) for q in (COST_RATE, SUCCESS_RATE)]
    return table


# ----------------------------------------------------------------------------- rendering
def _markdown_cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _definition_lines(table: Table) -> list[str]:
    """The definitions as plain lines (text and LaTeX): ``term: meaning``."""
    title = [table.definitions_title] if table.definitions_title and table.definitions else []
    return title + [f"{term}: {meaning}" for term, meaning in table.definitions]


def to_markdown(table: Table) -> str:
    """GitHub Markdown: a bold title, the table (group prefixed headers), notes in italics, the
    definitions as a list."""
    def line(cells: Sequence[str]) -> str:
        return "| " + " | ".join(_markdown_cell(c) for c in cells) + " |"

    rule = "---" if table.align == "left" else ":---:"
    out = [f"**{table.title}**", "", line([table.corner, *table.flat_columns()]),
           line(["---"] + [rule] * len(table.columns))]
    for label, cells in table.rows:
        if cells is None:
            out.append(line([f"*{label}*"] + [""] * len(table.columns)))
        else:
            out.append(line([label] + [f"**{c.text}**" if c.bold else c.text for c in cells]))
    out += [""] + [f"*{note}*" for note in table.notes]
    if table.definitions:
        out += [""] + ([table.definitions_title, ""] if table.definitions_title else [])
        out += [f"* **{term}**: {meaning}" for term, meaning in table.definitions]
    return "\n".join(out) + "\n"


def to_csv(table: Table) -> str:
    """CSV with one header row (group-prefixed labels); section rows have empty cells; with row
    notes a last ``Note`` column holds them (e.g. which cells are re-costed stand-ins)."""
    notes = ["Note"] if table.row_notes else []
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow([table.corner, *table.flat_columns(), *notes])
    for label, cells in table.rows:
        note = [table.row_notes.get(label, "")] if notes else []
        writer.writerow([label] + ([""] * len(table.columns) if cells is None
                                   else [c.text for c in cells]) + note)
    return buffer.getvalue()


_LATEX = (("\\", r"\textbackslash{}"), ("&", r"\&"), ("%", r"\%"), ("_", r"\_"), ("#", r"\#"),
          ("±", r"$\pm$"), ("—", "---"), ("δ", r"$\bar{\delta}$"), ("β", r"$\beta$"),
          ("hr⁻¹", r"hr$^{-1}$"), ("10²", r"$10^{2}$"), ("·", r"$\cdot$"), ("←", r"$\leftarrow$"),
          ("→", r"$\rightarrow$"), ("∞", r"$\infty$"), ("†", r"\dag{}"))


def latex_escape(text: str) -> str:
    """Text with LaTeX specials escaped and the tables' symbols in math mode."""
    for old, new in _LATEX:
        text = text.replace(old, new)
    return text


def to_latex(table: Table) -> str:
    """A booktabs ``table`` environment (needs ``\\usepackage{booktabs}``)."""
    n = len(table.columns)
    out = [r"\begin{table}[t]", r"\centering", rf"\begin{{tabular}}{{l{'c' * n}}}", r"\toprule"]
    if table.groups:
        spans = " & ".join(rf"\multicolumn{{{span}}}{{c}}{{{latex_escape(label)}}}"
                           for label, span in table.groups)
        out.append(rf" & {spans} \\")
        start, rules = 2, []
        for _, span in table.groups:
            rules.append(rf"\cmidrule(lr){{{start}-{start + span - 1}}}")
            start += span
        out.append(" ".join(rules))
    out.append(" & ".join(latex_escape(c) for c in [table.corner, *table.columns]) + r" \\")
    out.append(r"\midrule")
    for label, cells in table.rows:
        if cells is None:
            out.append(rf"\multicolumn{{{n + 1}}}{{l}}{{\textit{{{latex_escape(label)}}}}} \\")
            continue
        texts = [rf"\textbf{{{latex_escape(c.text)}}}" if c.bold else latex_escape(c.text)
                 for c in cells]
        out.append(" & ".join([latex_escape(label), *texts]) + r" \\")
    caption = " ".join([table.title + ".", *table.notes, *_definition_lines(table)])
    out += [r"\bottomrule", r"\end{tabular}",
            rf"\caption{{{latex_escape(caption)}}}",
            rf"\label{{tab:{table.name}}}", r"\end{table}"]
    return "\n".join(out) + "\n"


def to_text(table: Table) -> str:
    """Aligned plain text for the terminal (bold shown as a trailing ``*``)."""
    header = [table.corner, *table.flat_columns()]
    body = [[label] + ([""] * len(table.columns) if cells is None
                       else [c.text + ("*" if c.bold else "") for c in cells])
            for label, cells in table.rows]
    widths = [max(len(r[i]) for r in [header, *body]) for i in range(len(header))]

    def line(cells: Sequence[str]) -> str:
        first = cells[0].ljust(widths[0])
        return "  ".join([first, *(c.rjust(w) for c, w in zip(cells[1:], widths[1:],
                                                              strict=True))]).rstrip()

    rule = "-" * len(line(header))
    out = [table.title, rule, line(header), rule, *map(line, body), rule, *table.notes,
           *_definition_lines(table)]
    return "\n".join(out) + "\n"


def metrics_csv(summary: pd.DataFrame) -> str:
    """``metrics.csv``: the analysis summary (one row per configuration and metric) with a
    ``unit`` column after ``metric`` (:func:`scps.units.unit_of`: every number of the row is in
    it, e.g. the cost rate per hour, not the tables' 10² per hour)."""
    frame = summary.reset_index()
    frame.insert(frame.columns.get_loc("metric") + 1, "unit", frame["metric"].map(unit_of))
    return frame.to_csv(index=False)


def render(table: Table, fmt: str) -> str:
    """``markdown``, ``csv``, ``latex`` or ``text``."""
    renderers = {"markdown": to_markdown, "csv": to_csv, "latex": to_latex, "text": to_text}
    return renderers[fmt](table)
