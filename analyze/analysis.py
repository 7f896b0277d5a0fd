"""The analysis of a loaded dataset: configurations, metrics, statistics and comparisons.

:func:`analyse` turns a :class:`analyze.load.Dataset` into an :class:`Analysis`, everything the
tables, figures, JSON report and terminal summary print:

* per-experiment metrics (:mod:`analyze.metrics`) of every recorded configuration and of every
  *stand-in*: a configuration of a profile-independent method (unsupervised, filter-only) that was
  not recorded under some profile, represented by a recorded run of the same method re-costed
  under that profile (the paper's Table 2, efficient rows of unsupervised and filter-only);
* across experiments, per configuration and metric: mean, SEM, bootstrap CI and, for collision
  rates, the exact Poisson CI of the pooled count (:mod:`analyze.stats`);
* paired comparisons on the same experiments: every configuration against unsupervised (same
  environment, profile and variant), and every no-filter ablation against its filtered twin;
* optionally every configuration's cost metrics under one other profile (``--profile``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from analyze import stats
from analyze.load import (
    PROFILE_INDEPENDENT,
    Dataset,
    custom_norm_weights,
    is_ablation,
)
from analyze.metrics import HEADLINE, action_rates, experiment_metrics
from analyze.settings import Settings
from scps.costs import CONSTRAINT_NAMES, NORM_NAMES
from scps.errors import ScpsError

ATTRIBUTES = ("method", "profile", "delta", "beta", "filter", "env", "variant")
PAIRED_METRICS = (*HEADLINE, "success_rate")
#: metrics that depend on the profile, reported under ``--profile``
COST_METRICS = ("cost_rate_per_hour", "violation_rate_any_constraint",
                *(f"violation_rate_{n}" for n in CONSTRAINT_NAMES + NORM_NAMES),
                *(f"violations_per_hour_{n}" for n in NORM_NAMES))
STAT_COLUMNS = ("n", "mean", "sem", "ci_lo", "ci_hi")
#: A KL budget has converged to the projection when adaptive's mean PROJECTION share is at
#: least this (Fig. 3's shading and claim 8).
CONVERGED_SHARE = 0.99


@dataclass
class Analysis:
    """The result of :func:`analyse`.

    Attributes:
        configs: one row per configuration (index ``config``): ATTRIBUTES, ``recosted_from``
            (the recorded profile of a stand-in, else None), ``source_config``, ``experiments``,
            ``episodes``, ``steps``, ``hours``, ``collisions``, ``incomplete_episodes``, and the
            profile's ``weight_<Norm>``.
        per_experiment: metrics per (config, experiment).
        summary: long frame indexed by (config, metric): STAT_COLUMNS; the collision rate also
            has ``poisson_lo`` / ``poisson_hi`` (pooled count / pooled hours) and ``pooled``.
        paired: indexed by (config, metric): the :class:`analyze.stats.Paired` fields and
            ``baseline`` (the unsupervised configuration compared against).
        filter_ablation: as ``paired``, each no-filter configuration against its filtered twin.
        action_rates: per (config, experiment), actions executed with ``ttc_front`` < 3 s.
        recost: per (config, metric) under ``recost_profile``: the stats of COST_METRICS.
        recost_profile: the ``--profile`` name, or None.
        notes: remarks from loading and analysis.
        settings: the statistical settings used.
    """

    configs: pd.DataFrame
    per_experiment: pd.DataFrame
    summary: pd.DataFrame
    paired: pd.DataFrame
    filter_ablation: pd.DataFrame
    action_rates: pd.DataFrame
    recost: pd.DataFrame | None = None
    recost_profile: str | None = None
    notes: list[str] = field(default_factory=list)
    settings: Settings = field(default_factory=Settings)

    def stat(self, config: str | None, metric: str, stat: str = "mean") -> float:
        """One statistic of one configuration's metric (NaN when absent)."""
        key = (config, metric)
        if config is None or key not in self.summary.index:
            return math.nan
        return float(self.summary.at[key, stat])

    def find(self, **attributes: object) -> str | None:
        """The id of the configuration with these attributes (NaN matches NaN), or None."""
        return find_config(self.configs, **attributes)


def find_config(configs: pd.DataFrame, **attributes: object) -> str | None:
    """The first configuration id (sorted) whose columns equal ``attributes``, else None.

    None and NaN match missing values (e.g. ``recosted_from=None``: a recorded configuration).
    """
    mask = np.ones(len(configs), dtype=bool)
    for name, value in attributes.items():
        column = configs[name]
        if value is None or (isinstance(value, float) and math.isnan(value)):
            mask &= column.isna().to_numpy()
        else:
            mask &= (column == value).to_numpy()
    matches = configs.index[mask]
    return str(matches[0]) if len(matches) else None


def kl_sweep(analysis: Analysis, *, env: str = "in-distribution", profile: str = "cautious"
             ) -> dict[float, str]:
    """Fig. 3's budgets: delta -> the filtered, variant-free adaptive configuration of ``env``
    and ``profile``, in ascending delta."""
    configs = analysis.configs
    chosen = configs[(configs["method"] == "adaptive") & (configs["env"] == env)
                     & (configs["profile"] == profile) & configs["filter"].astype(bool)
                     & (configs["variant"] == "")]
    return {float(row["delta"]): str(config) for config, row in sorted(
        chosen.iterrows(), key=lambda item: float(item[1]["delta"]))}


def converged_deltas(shares: Mapping[float, float], threshold: float = CONVERGED_SHARE
                     ) -> list[float]:
    """Budgets whose mean PROJECTION share is at least ``threshold``, ascending."""
    return sorted(d for d, share in shares.items() if not math.isnan(share) and share >= threshold)


def _recorded_configs(dataset: Dataset) -> pd.DataFrame:
    runs = dataset.runs[dataset.runs["recosted_from"].isna()]
    grouped = runs.groupby("config", sort=True)
    weights = [*(f"weight_{n}" for n in NORM_NAMES), *custom_norm_weights(runs)]
    out = grouped[[*ATTRIBUTES, *weights]].first()
    out["incomplete_episodes"] = grouped["incomplete_episodes"].sum()
    out["recosted_from"] = None
    out["source_config"] = None
    return out


def _stand_ins(dataset: Dataset, configs: pd.DataFrame, recosted: pd.DataFrame
               ) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Configurations of profile-independent methods represented by re-costed runs."""
    virtual = dataset.runs[dataset.runs["recosted_from"].notna()
                           & dataset.runs["method"].isin(PROFILE_INDEPENDENT)]
    rows, metrics = {}, []
    available = set(recosted.index.droplevel("experiment")) if not recosted.empty else set()
    for (source, profile), group in virtual.groupby(["config", "profile"], sort=True):
        target = dataset.configs[str(source)].with_profile(str(profile)).label()
        if target in configs.index or target in rows or (source, profile) not in available:
            continue
        row = configs.loc[source].copy()
        row["profile"] = profile
        row["recosted_from"] = configs.at[source, "profile"]
        row["source_config"] = source
        for column in (*(f"weight_{n}" for n in NORM_NAMES), *custom_norm_weights(group)):
            row[column] = group[column].iloc[0]
        rows[target] = row
        part = recosted.xs((source, profile), level=("config", "profile"))
        metrics.append(part.assign(config=target).set_index("config", append=True)
                       .reorder_levels(["config", "experiment"]))
    frame = pd.DataFrame.from_dict(rows, orient="index")
    frame.index.name = "config"
    return frame, (pd.concat(metrics) if metrics else pd.DataFrame())


def summarise(per_experiment: pd.DataFrame, settings: Settings,
              metrics: Sequence[str] | None = None) -> pd.DataFrame:
    """Mean, SEM and bootstrap CI across experiments of every (configuration, metric).

    Args:
        per_experiment: metrics indexed by (config, experiment).
        settings: confidence, resamples, seed.
        metrics: the columns to summarise (default all).

    Returns:
        Long frame indexed by (config, metric) with STAT_COLUMNS; ``collision_rate_per_hour``
        rows also get ``pooled``, ``poisson_lo``, ``poisson_hi`` when ``collisions`` and ``hours``
        are columns.
    """
    names = list(metrics) if metrics is not None else list(per_experiment.columns)
    blocks = []
    for config, group in per_experiment.groupby(level="config", sort=True):
        values = group[names].to_numpy(dtype=np.float64).T  # (metrics, experiments)
        finite = np.isfinite(values)
        with np.errstate(invalid="ignore"):
            mean = np.where(finite.any(axis=1), np.nansum(values, axis=1) /
                            np.maximum(finite.sum(axis=1), 1), np.nan)
        ci = stats.bootstrap_ci(values, confidence=settings.confidence,
                                n_resamples=settings.n_resamples, seed=settings.seed)
        block = pd.DataFrame({"n": finite.sum(axis=1), "mean": mean, "sem": stats.sem(values),
                              "ci_lo": ci[:, 0], "ci_hi": ci[:, 1]},
                             index=pd.MultiIndex.from_product([[config], names],
                                                              names=["config", "metric"]))
        if {"collisions", "hours", "collision_rate_per_hour"} <= set(group.columns):
            count, hours = int(group["collisions"].sum()), float(group["hours"].sum())
            low, high = stats.poisson_rate_ci(count, hours, settings.confidence)
            key = (config, "collision_rate_per_hour")
            block.loc[key, ["pooled", "poisson_lo", "poisson_hi"]] = [
                count / hours if hours > 0 else math.nan, low, high]
        blocks.append(block)
    return pd.concat(blocks) if blocks else pd.DataFrame(columns=list(STAT_COLUMNS))


def compare(per_experiment: pd.DataFrame, pairs: dict[str, str],
            metrics: Sequence[str] = PAIRED_METRICS) -> pd.DataFrame:
    """Paired comparisons of configurations against baselines on shared experiments.

    Args:
        per_experiment: metrics indexed by (config, experiment).
        pairs: treatment config id -> baseline config id.
        metrics: metric columns to compare.

    Returns:
        Frame indexed by (config, metric) with ``baseline`` and the Paired fields.
    """
    rows = {}
    for treatment, baseline in pairs.items():
        a = per_experiment.xs(treatment, level="config")
        b = per_experiment.xs(baseline, level="config")
        shared = a.index.intersection(b.index)
        results = stats.paired_columns(a.loc[shared, list(metrics)].to_numpy(dtype=float),
                                       b.loc[shared, list(metrics)].to_numpy(dtype=float))
        for metric, result in zip(metrics, results, strict=True):
            rows[(treatment, metric)] = {"baseline": baseline, **result.as_dict()}
    frame = pd.DataFrame.from_dict(rows, orient="index")
    if not frame.empty:
        frame.index.names = ["config", "metric"]
    return frame


def unsupervised_pairs(configs: pd.DataFrame) -> dict[str, str]:
    """Each configuration -> the unsupervised one of its environment, profile and variant."""
    pairs = {}
    for config, row in configs.iterrows():
        if row["method"] == "unsupervised":
            continue
        baseline = find_config(configs, method="unsupervised", env=row["env"],
                               profile=row["profile"], variant=row["variant"])
        if baseline is not None:
            pairs[str(config)] = baseline
    return pairs


def filter_pairs(configs: pd.DataFrame) -> dict[str, str]:
    """Each no-filter configuration -> the same configuration with the filter."""
    pairs = {}
    ablations = [is_ablation(m, f) for m, f in zip(configs["method"], configs["filter"],
                                                   strict=True)]
    for config, row in configs[ablations].iterrows():
        twin = find_config(configs, filter=True, **{name: row[name] for name in ATTRIBUTES
                                                    if name != "filter"})
        if twin is not None:
            pairs[str(config)] = twin
    return pairs


def _totals(per_experiment: pd.DataFrame) -> pd.DataFrame:
    grouped = per_experiment.groupby(level="config")
    out = grouped[["episodes", "steps", "hours", "collisions"]].sum()
    out.insert(0, "experiments", grouped.size())
    return out


def _recost_summary(configs: pd.DataFrame, per_experiment: pd.DataFrame,
                    recosted: pd.DataFrame, profile: str, settings: Settings) -> pd.DataFrame:
    """Cost metrics of every configuration under ``profile``."""
    parts = []
    for config, row in configs.iterrows():
        source = row["source_config"] if isinstance(row["source_config"], str) else config
        if row["profile"] == profile:
            part = per_experiment.xs(config, level="config", drop_level=False)
        elif (source, profile) in recosted.index.droplevel("experiment"):
            part = recosted.xs((source, profile), level=("config", "profile"))
            part = part.assign(config=config).set_index("config", append=True) \
                .reorder_levels(["config", "experiment"])
        else:
            continue
        parts.append(part[cost_metrics(part.columns)])
    if not parts:
        return pd.DataFrame(columns=list(STAT_COLUMNS))
    return summarise(pd.concat(parts), settings)


def cost_metrics(columns: Sequence[str] | pd.Index) -> list[str]:
    """COST_METRICS, then the per-term metrics of custom terms found among ``columns``."""
    prefixes = ("violation_rate_", "violations_per_hour_")
    custom = [c for c in columns if c.startswith(prefixes) and c not in COST_METRICS
              and c != "violation_rate_any_constraint"]
    return [*COST_METRICS, *custom]


def analyse(dataset: Dataset, settings: Settings | None = None,
            recost_profile: str | None = None) -> Analysis:
    """Analyse a dataset (see the module docstring).

    Args:
        dataset: loaded logs; ``dataset.recosted`` holds the re-costed runs that stand-ins and
            ``recost_profile`` use (see :class:`analyze.load.RecostPlan`).
        settings: statistical settings.
        recost_profile: name of a profile in ``dataset.profiles`` to report cost metrics under.

    Returns:
        The :class:`Analysis`; configurations without any finished episode are left out (noted).

    Raises:
        ScpsError: no finished episode at all.
    """
    settings = settings or Settings()
    if dataset.steps.empty:
        raise ScpsError("no finished episode in the logs (every file is empty or torn before "
                        "the end of its first episode)")
    notes = list(dataset.notes)
    per_experiment = experiment_metrics(dataset.steps)
    recosted = experiment_metrics(dataset.recosted, by=("config", "profile", "experiment"))
    configs = _recorded_configs(dataset)
    finished = configs.index.isin(per_experiment.index.get_level_values("config"))
    notes += [f"configuration {c} left out: no finished episode" for c in configs.index[~finished]]
    configs = configs[finished]
    stand_ins, stand_in_metrics = _stand_ins(dataset, configs, recosted)
    if not stand_ins.empty:
        configs = pd.concat([configs, stand_ins]).sort_index()
        per_experiment = pd.concat([per_experiment, stand_in_metrics]).sort_index()
    configs = configs.join(_totals(per_experiment))
    analysis = Analysis(
        configs=configs, per_experiment=per_experiment,
        summary=summarise(per_experiment, settings),
        paired=compare(per_experiment, unsupervised_pairs(configs)),
        filter_ablation=compare(per_experiment, filter_pairs(configs)),
        action_rates=action_rates(dataset.steps), recost_profile=recost_profile,
        notes=notes, settings=settings)
    if recost_profile is not None:
        analysis.recost = _recost_summary(configs, per_experiment, recosted, recost_profile,
                                          settings)
    return analysis
