"""The per-configuration summary table ``scps record`` prints at its end."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from record.logs.logfile import EpisodeRecord
from record.runner.config import Task


@dataclass
class TaskSummary:
    """Totals of one finished task, for the summary table."""

    task: Task
    episodes: int = 0
    steps: int = 0
    collisions: int = 0
    cost: float = 0.0
    speed_sum: float = 0.0
    dt_s: float = 1.0
    skipped: bool = False

    def add(self, record: EpisodeRecord) -> None:
        """Count one episode."""
        self.episodes += 1
        self.steps += int(record.summary["length"])
        self.collisions += int(record.summary["crashed"])
        self.cost += float(record.summary["cost"])
        self.speed_sum += float(record.columns["speed"].sum())


def summary_table(summaries: Sequence[TaskSummary]) -> str:
    """A plain-text table per configuration: episodes, steps, collisions per hour, weighted norm
    cost of the executed actions per hour and mean speed, labelled and scaled as the analysis
    tables print them (:mod:`scps.units`: the cost rate in 10² per hour)."""
    from scps.units import COLLISION_RATE, COST_RATE, SPEED, number

    by_config: dict[str, list[TaskSummary]] = {}
    for summary in summaries:
        by_config.setdefault(summary.task.config.slug(), []).append(summary)
    names = [q.header for q in (COLLISION_RATE, COST_RATE, SPEED)]
    widths = [len(name) for name in names]
    header = f"{'configuration':<52} {'episodes':>8} {'steps':>7} " + " ".join(names)
    lines = [header, "-" * len(header)]
    for slug, group in by_config.items():
        done = [s for s in group if not s.skipped]
        if not done:
            lines.append(f"{slug:<52} {'(already recorded: see scps analyze)':>44}")
            continue
        steps = sum(s.steps for s in done)
        hours = steps * done[0].dt_s / 3600.0
        values = (COLLISION_RATE.shown(sum(s.collisions for s in done) / hours),
                  COST_RATE.shown(sum(s.cost for s in done) / hours),
                  SPEED.shown(sum(s.speed_sum for s in done) / steps))
        lines.append(f"{slug:<52} {sum(s.episodes for s in done):>8} {steps:>7} "
                     + " ".join(f"{number(v):>{w}}" for v, w in zip(values, widths, strict=True)))
    return "\n".join(lines)
