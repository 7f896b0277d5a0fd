"""Every metric of an analysis in one registry: its name, unit, definition and computation.

A metric is computed per group of logged steps (one configuration's experiment) from
:class:`Totals`, the group sums of per-step terms that ``analyze.metrics`` builds from the
log's columns. :data:`METRICS` lists the metrics in the order of the metric columns; a
:class:`MetricFamily` stands for one column per key (a rule, a lane, a TTC threshold, a shaping
branch), named ``prefix + key + suffix``. :mod:`scps.units` takes the printed names, units and
scales from here, ``analyze.metrics`` the computations, ``metrics.csv`` and the JSON report the
stored units, the tables and claims the printed form.

Stored values are in the unit their name states: ``*_per_hour`` per hour of simulated driving,
``*_mps`` metres per second, ``*_s`` seconds; ``unit`` says it in words.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Final

import numpy as np

#: a column of group values: a pandas Series (arithmetic, ``astype``, ``where``)
Column = Any


@dataclass(frozen=True)
class Totals:
    """The per-group totals a metric is computed from.

    Attributes:
        sums: term name -> group sum of the per-step term (NaN where no step has a value).
        counts: term name -> number of steps with a (non-NaN) value.
    """

    sums: Mapping[str, Column]
    counts: Mapping[str, Column]

    @property
    def steps(self) -> Column:
        """Finished steps."""
        return self.sums["steps"]

    @property
    def episodes(self) -> Column:
        """Finished episodes."""
        return self.sums["episodes"]

    @property
    def hours(self) -> Column:
        """Simulated hours: the sum of the steps' policy periods / 3600."""
        return self.sums["seconds"] / 3600.0

    def mean(self, term: str) -> Column:
        """The mean of a term over the steps that have a value."""
        return self.sums[term] / self.counts[term]


@dataclass(frozen=True)
class Metric:
    """One metric column.

    Attributes:
        name: the column name (``collision_rate_per_hour``).
        unit: the stored unit in words (``metrics.csv``, the JSON ``units``).
        definition: what it measures.
        compute: :class:`Totals` -> the group values.
        label: the printed name (``Collision Rate``); "" for a metric printed by its name.
        short: the word used in sentences (``collisions``).
        shown_unit: the unit of the printed number (``hr⁻¹``, ``10² · hr⁻¹``).
        scale: printed number = stored value x scale.
    """

    name: str
    unit: str
    definition: str
    compute: Callable[[Totals], Column]
    label: str = ""
    short: str = ""
    shown_unit: str = ""
    scale: float = 1.0


@dataclass(frozen=True)
class MetricFamily:
    """One metric column per key: ``prefix + key + suffix``.

    Attributes:
        prefix, suffix: around the key in the column name.
        unit: the stored unit of every column, in words.
        definition: what each column measures (``{key}`` is the key).
        compute: (:class:`Totals`, key) -> the group values.
    """

    prefix: str
    unit: str
    definition: str
    compute: Callable[[Totals, str], Column]
    suffix: str = ""

    def column(self, key: str) -> str:
        """The column name of ``key``."""
        return f"{self.prefix}{key}{self.suffix}"


def _integer(term: str) -> Callable[[Totals], Column]:
    return lambda t: t.sums[term].astype(np.int64)


def _per_step(term: str) -> Callable[[Totals, str], Column]:
    return lambda t, key: t.sums[term.format(key=key)] / t.steps


def _projection_share(t: Totals) -> Column:
    adaptive = t.sums["adaptive_steps"]
    return (t.sums["projection_steps"] / adaptive).where(adaptive > 0)


#: the families by their key: ``rules`` (constraints and norms, custom ones included), ``norms``,
#: ``lanes`` (0 = leftmost), ``ttc`` (thresholds [s] as ``1``, ``2``...), ``branches``
METRICS: Final[tuple[tuple[str, Metric | MetricFamily], ...]] = (
    ("", Metric("steps", "steps", "finished policy steps", _integer("steps"))),
    ("", Metric("episodes", "episodes", "finished episodes", _integer("episodes"))),
    ("", Metric("hours", "h", "simulated hours (sum of the policy periods)", lambda t: t.hours)),
    ("", Metric("collisions", "episodes", "episodes ending in a crash", _integer("collisions"))),
    ("", Metric("collision_rate_per_hour", "1/h (collisions per hour)",
                "episodes ending in a collision per hour of driving",
                lambda t: t.sums["collisions"] / t.hours,
                label="Collision Rate", short="collisions", shown_unit="hr⁻¹")),
    ("", Metric("cost", "weighted norm violations",
                "sum of the executed actions' weighted norm cost", lambda t: t.sums["cost"])),
    ("", Metric("cost_rate_per_hour",
                "1/h (weighted norm violations per hour; tables print it x 0.01)",
                "weighted norm violations of the executed actions per hour, printed in units of "
                "100 per hour (stored per hour)", lambda t: t.sums["cost"] / t.hours,
                label="Cost Rate", short="cost", shown_unit="10² · hr⁻¹", scale=0.01)),
    ("", Metric("speed_mps", "m/s", "mean ego speed over steps",
                lambda t: t.sums["speed_sum"] / t.steps, label="Speed", short="speed",
                shown_unit="m/s")),
    ("", Metric("episode_length_steps", "steps", "mean episode length in steps",
                lambda t: t.steps / t.episodes)),
    ("", Metric("episode_length_s", "s", "mean episode length in simulated seconds",
                lambda t: t.sums["seconds"] / t.episodes)),
    ("", Metric("success_rate", "fraction of episodes",
                "share of episodes that did not end in a collision (an episode cut off by the "
                "time limit counts as a success)",
                lambda t: 1.0 - t.sums["collisions"] / t.episodes, label="Success Rate",
                short="success")),
    ("", Metric("return_mean", "reward per episode", "mean episode return",
                lambda t: t.sums["return_sum"] / t.episodes)),
    ("rules", MetricFamily("violation_rate_", "fraction of steps",
                           "fraction of steps whose executed action violates {key} (NaN when "
                           "it was not evaluated)", lambda t, key: t.mean(f"rule_{key}"))),
    ("", Metric("violation_rate_any_constraint", "fraction of steps",
                "fraction of steps with a weighted constraint violation > 0",
                lambda t: t.mean("any_constraint"))),
    ("norms", MetricFamily("violations_per_hour_", "1/h (violations per hour)",
                           "violations of {key} by the executed action per hour",
                           lambda t, key: t.sums[f"rule_{key}"] / t.hours)),
    ("lanes", MetricFamily("lane_occupancy_", "fraction of steps",
                           "fraction of steps with the ego in lane {key} (0 = leftmost)",
                           _per_step("lane_{key}"))),
    ("ttc", MetricFamily("ttc_below_", "fraction of steps",
                         "fraction of steps with a front TTC below {key} s",
                         _per_step("ttc_{key}"), suffix="s")),
    ("branches", MetricFamily("branch_share_", "fraction of steps",
                              "fraction of steps in the shaping branch {key}",
                              _per_step("branch_{key}"))),
    ("", Metric("projection_share", "fraction of PROJECTION + SOLVED steps",
                "PROJECTION / (PROJECTION + SOLVED) steps: how often the adaptive method's KL "
                "budget covered the projection (NaN when no step reached either branch)",
                _projection_share)),
    ("", Metric("kl_mean", "nats", "mean KL(final || filtered) over finite values",
                lambda t: t.mean("kl"))),
)

#: the single metrics by name
BY_NAME: Final[dict[str, Metric]] = {m.name: m for _, m in METRICS if isinstance(m, Metric)}
#: the families, in column order
FAMILIES: Final[tuple[MetricFamily, ...]] = tuple(m for _, m in METRICS
                                                  if isinstance(m, MetricFamily))


def compute(totals: Totals, keys: Mapping[str, Sequence[str]]) -> dict[str, Column]:
    """Every metric column, in :data:`METRICS` order.

    Args:
        totals: the group totals.
        keys: family key kind (``rules``, ``norms``, ...) -> the keys to compute.
    """
    out: dict[str, Column] = {}
    for kind, entry in METRICS:
        if isinstance(entry, Metric):
            out[entry.name] = entry.compute(totals)
        else:
            for key in keys[kind]:
                out[entry.column(key)] = entry.compute(totals, key)
    return out


def find(column: str) -> Metric | MetricFamily | None:
    """The metric or family of a column name; None for an unknown column."""
    if column in BY_NAME:
        return BY_NAME[column]
    for family in FAMILIES:
        if column.startswith(family.prefix) and column.endswith(family.suffix):
            return family
    return None
