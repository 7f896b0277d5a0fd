"""scps.metrics: one registry of every metric's name, unit, definition and computation, from
which the analysis' columns, their units and their printed form all come."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from analyze.metrics import experiment_metrics
from scps import metrics, units
from scps.metrics import METRICS, Metric, MetricFamily, Totals


def _totals(**sums: float) -> Totals:
    frame = pd.DataFrame({k: [v] for k, v in sums.items()})
    return Totals(sums=frame, counts=pd.DataFrame({k: [4] for k in sums}))


def test_hand_computed_metrics() -> None:
    """3600 steps of 1 s (one hour), 5 episodes of which 2 crash, cost 720, speed sum 90000."""
    totals = _totals(steps=3600, seconds=3600.0, episodes=5, collisions=2, cost=720.0,
                     speed_sum=90000.0, return_sum=10.0, rule_SpeedNorm=3.0, lane_1=900.0,
                     ttc_2=36.0, adaptive_steps=0.0, projection_steps=0.0)
    got = {name: float(metric.compute(totals).iloc[0]) for name, metric in metrics.BY_NAME.items()
           if name in ("hours", "collision_rate_per_hour", "cost_rate_per_hour", "speed_mps",
                       "episode_length_steps", "success_rate", "return_mean")}
    assert got == {"hours": 1.0, "collision_rate_per_hour": 2.0, "cost_rate_per_hour": 720.0,
                   "speed_mps": 25.0, "episode_length_steps": 720.0, "success_rate": 0.6,
                   "return_mean": 2.0}
    families = {f.prefix: f for f in metrics.FAMILIES}
    assert float(families["violation_rate_"].compute(totals, "SpeedNorm").iloc[0]) == 0.75
    assert float(families["violations_per_hour_"].compute(totals, "SpeedNorm").iloc[0]) == 3.0
    assert float(families["lane_occupancy_"].compute(totals, "1").iloc[0]) == 0.25
    assert families["ttc_below_"].column("2") == "ttc_below_2s"
    assert float(families["ttc_below_"].compute(totals, "2").iloc[0]) == 0.01
    assert np.isnan(metrics.BY_NAME["projection_share"].compute(totals).iloc[0])
    assert metrics.BY_NAME["steps"].compute(totals).dtype == np.int64


def test_the_analysis_columns_are_the_registry_in_order() -> None:
    """Every column experiment_metrics makes is a registry entry, in registry order, with a
    unit; no single metric of the registry is missing."""
    rows = 6
    steps = pd.DataFrame({
        "config": ["a"] * rows, "experiment": [0] * rows, "is_last": [False] * 5 + [True],
        "kl": [0.1] * rows, "branch": [0] * rows, "lane": [0, 1, 1, 0, 0, 1],
        "ttc_front": [0.5, 5, 5, 1.5, 9, 9], "dt_s": [1.0] * rows, "crashed": [False] * rows,
        "cost_exec": [0.0] * rows, "speed": [20.0] * rows, "reward": [0.5] * rows,
        "violation_exec": [0.0] * rows, "lanes_count": [2] * rows})
    from analyze.load import RULE_NAMES

    for name in RULE_NAMES:
        steps[f"{name}_exec"] = 0.0
    columns = list(experiment_metrics(steps).columns)
    order = [i for i, (_, entry) in enumerate(METRICS) for column in columns
             if (isinstance(entry, Metric) and entry.name == column)
             or (isinstance(entry, MetricFamily) and metrics.find(column) is entry
                 and column not in metrics.BY_NAME)]
    assert len(order) == len(columns) and order == sorted(order)
    assert set(metrics.BY_NAME) <= set(columns)
    assert all(units.unit_of(c) == metrics.find(c).unit for c in columns)  # type: ignore[union-attr]


def test_printed_quantities_come_from_the_registry() -> None:
    for name, quantity in units.QUANTITIES.items():
        metric = metrics.BY_NAME[name]
        assert (quantity.label, quantity.short, quantity.unit, quantity.scale,
                quantity.definition) == (metric.label, metric.short, metric.shown_unit,
                                         metric.scale, metric.definition)
    assert set(units.QUANTITIES) == {"collision_rate_per_hour", "cost_rate_per_hour",
                                     "speed_mps", "success_rate"}
    with pytest.raises(KeyError, match="no unit known"):
        units.unit_of("ttc_below_2")  # a family's column needs its suffix
