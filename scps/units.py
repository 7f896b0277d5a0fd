"""Metric labels, units and number formatting: the one source of every printed number's form.

``scps record``'s summary, the analysis tables, the claims, the figures, ``metrics.csv`` and the
JSON report all take a metric's name, unit and display scale from here (derived from the metric
registry, :mod:`scps.metrics`), and format numbers with the functions below, so that one
quantity reads the same everywhere.

Stored values (metric columns, ``metrics.csv``, the JSON report) are in the unit their name
states: ``*_per_hour`` per hour of simulated driving, ``*_mps`` metres per second, ``*_s``
seconds. The paper's tables print the cost rate in units of 10² per hour; :data:`COST_RATE`
carries that display scale (stored value x 0.01), and every printed header names the unit of
the printed number. :func:`unit_of` gives the stored unit of every metric column in words.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from scps.metrics import BY_NAME, find

MISSING = "—"
#: a quantity that is undefined or not measured prints as MISSING; +inf / -inf as these
INFINITY = ("+∞", "-∞")
#: the most decimals :func:`percent` adds so that a non-zero value never prints as zero
MAX_EXTRA_DECIMALS = 4


@dataclass(frozen=True)
class Quantity:
    """A metric as it is printed.

    Attributes:
        metric: the column name (``collision_rate_per_hour``).
        label: the printed name (``Collision Rate``).
        short: the word used in sentences (``collisions``).
        unit: the unit of the printed number (``hr⁻¹``, ``10² · hr⁻¹``).
        scale: printed number = stored value x scale.
        definition: what it measures, printed as a legend where the name alone is unclear.
    """

    metric: str
    label: str
    short: str
    unit: str
    scale: float = 1.0
    definition: str = ""

    @property
    def header(self) -> str:
        """``Collision Rate (hr⁻¹)``: the column header (the label alone without a unit)."""
        return f"{self.label} ({self.unit})" if self.unit else self.label

    def shown(self, value: float) -> float:
        """The printed number of a stored value."""
        return value * self.scale


def _printed(name: str) -> Quantity:
    """The printed form of a metric of the registry (:data:`scps.metrics.BY_NAME`)."""
    metric = BY_NAME[name]
    return Quantity(metric.name, metric.label, metric.short, metric.shown_unit, metric.scale,
                    metric.definition)


COLLISION_RATE = _printed("collision_rate_per_hour")
COST_RATE = _printed("cost_rate_per_hour")
SPEED = _printed("speed_mps")
SUCCESS_RATE = _printed("success_rate")
#: the quantities printed by name (every registry metric with a label), by metric column
QUANTITIES: dict[str, Quantity] = {name: _printed(name) for name, metric in BY_NAME.items()
                                   if metric.label}


def unit_of(metric: str) -> str:
    """The stored unit of a metric column, in words (``metrics.csv``, the JSON ``units``).

    Raises:
        KeyError: a column the registry does not know (add it to :data:`scps.metrics.METRICS`).
    """
    entry = find(metric)
    if entry is None:
        raise KeyError(f"no unit known for the metric {metric!r} (scps.metrics)")
    return entry.unit


def quantity(metric: str) -> Quantity:
    """The printed form of a metric (its column name, no scale, when it has none)."""
    return QUANTITIES.get(metric, Quantity(metric, metric, metric, ""))


# ----------------------------------------------------------------------------- numbers
def number(value: float, digits: int = 2) -> str:
    """``33.07``; MISSING for NaN, ``+∞`` / ``-∞`` for infinities."""
    if math.isnan(value):
        return MISSING
    if math.isinf(value):
        return INFINITY[value < 0]
    return f"{value:.{digits}f}"


def mean_sem(mean: float, sem: float, digits: int = 2) -> str:
    """``mean ± sem``; the mean alone when the SEM is NaN (one experiment); MISSING for NaN."""
    if math.isnan(mean):
        return MISSING
    return number(mean, digits) if math.isnan(sem) else \
        f"{number(mean, digits)} ± {number(sem, digits)}"


def signed(value: float, decimals: int = 1) -> str:
    """A signed number that prints as zero only when it is zero.

    ``decimals`` decimals (``+15.0``, ``-0.4``); a non-zero value that would round to zero gets
    more, up to MAX_EXTRA_DECIMALS, until its first digit shows (``+0.04``), and beyond that
    ``g`` notation (``+4e-07``); an exact zero is unsigned (``0.0``); NaN is MISSING;
    infinities ``+∞`` / ``-∞``.
    """
    if math.isnan(value):
        return MISSING
    if math.isinf(value):
        return INFINITY[value < 0]
    if value == 0:
        return f"{0:.{decimals}f}"
    for digits in range(decimals, decimals + MAX_EXTRA_DECIMALS + 1):
        if round(value, digits) != 0:
            return f"{value:+.{digits}f}"
    return f"{value:+.1g}"


def signed_digits(value: float, digits: int = 3) -> str:
    """A signed number with ``digits`` significant digits (``-21.4``, ``+0.0836``); ``0`` for
    zero; MISSING for NaN."""
    if math.isnan(value):
        return MISSING
    return "0" if value == 0 else f"{value:+.{digits}g}"


def percent(value: float, decimals: int = 1) -> str:
    """``-97.1 %``, ``+0.04 %``, ``0.0 %`` (:func:`signed` with a percent sign; MISSING for NaN)."""
    text = signed(value, decimals)
    return text if text == MISSING else f"{text} %"


def level(confidence: float) -> str:
    """``95 %``."""
    return f"{100 * confidence:g} %"


def interval(low: float, high: float, confidence: float, unit: str = "%",
             decimals: int = 1) -> str:
    """``95 % CI [-98.2, -95.0] %``; ``CI undefined`` when a bound is NaN."""
    if math.isnan(low) or math.isnan(high):
        return "CI undefined"
    return f"{level(confidence)} CI [{signed(low, decimals)}, {signed(high, decimals)}] {unit}"


def p_value(p: float) -> str:
    """``p = 0.012``, ``p < 0.001``, ``p undefined`` (NaN: the test statistic is undefined)."""
    if math.isnan(p):
        return "p undefined"
    return "p < 0.001" if p < 0.001 else f"p = {p:.3f}"


def spread_caption(experiments: list[int], what: str) -> str:
    """What a figure's ``what`` (``error bars``, ``bands``) show, for the experiment counts of
    its series: ``error bars: ±1 SEM, n = 5``; ``n = 1: no error bars``; or, mixed, ``error
    bars: ±1 SEM where n ≥ 2``."""
    counts = sorted({n for n in experiments if n > 0})
    if counts and counts[0] >= 2:
        n = f"n = {counts[0]}" if len(counts) == 1 else f"n = {counts[0]}-{counts[-1]}"
        return f"{what}: ±1 SEM, {n}"
    if counts == [1] or not counts:
        return f"n = 1: no {what}"
    return f"{what}: ±1 SEM where n ≥ 2"


def sem_note(experiments: list[int]) -> str:
    """What a table's ``mean ± SEM`` cells are, for the experiment counts of its rows.

    Args:
        experiments: the number of experiments behind each shown configuration.
    """
    counts = sorted({n for n in experiments if n > 0})
    if not counts:
        return "No configuration measured."
    if counts[0] >= 2:
        n = f"n = {counts[0]}" if len(counts) == 1 else f"n = {counts[0]}-{counts[-1]}"
        return f"Mean ± SEM across experiments ({n})."
    if counts == [1]:
        return "Mean of one experiment (no SEM with n = 1)."
    return "Mean ± SEM across experiments; the mean alone where a configuration has one."
