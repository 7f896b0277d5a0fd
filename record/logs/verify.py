"""Offline equals online: recompute a log's costs and shaping from its own contents.

Stateful terms (norms with memory) are recomputed by re-running the logged history in logged
order (each episode from its first step, with the logged executed actions); their values and
their logged state columns (``<term>.<name>``) must match bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from record.logs import metadata as run_metadata
from record.logs.logread import read_columns
from record.sim.scenes import history, scenes_from_columns
from scps import numerics
from scps.costs import evaluate_terms, front_ttc_s, profile_terms
from scps.errors import ScpsError
from scps.profiles import Profile
from scps.shaping import shape

_EXACT_TOL = 0.0  # costs are 0/1 sums: they must match exactly
_PROB_TOL = 1e-12


@dataclass
class VerifyReport:
    """Differences between logged and recomputed values.

    Attributes:
        path: the log.
        steps: steps compared.
        mismatches: field name -> number of steps where the values differ.
        first: field name -> (episode, step) of the first mismatch.
    """

    path: Path
    steps: int = 0
    episodes: int = 0
    planned_episodes: int = 0
    truncated: bool = False
    note: str | None = None
    mismatches: dict[str, int] = field(default_factory=dict)
    first: dict[str, tuple[int, int]] = field(default_factory=dict)
    #: the log's numeric fingerprint (:mod:`scps.numerics`; empty for a log without one)
    numerics: dict[str, str] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """True when at least one finished episode was checked and nothing differs (verifying
        nothing is not a success)."""
        return self.episodes > 0 and not self.mismatches

    def compare(self, name: str, logged: np.ndarray, recomputed: npt.ArrayLike, tol: float,
                episode: np.ndarray, step: np.ndarray) -> None:
        """Record the steps where ``logged`` and ``recomputed`` differ by more than ``tol``."""
        logged, recomputed = np.asarray(logged), np.asarray(recomputed)
        with np.errstate(invalid="ignore"):  # inf - inf where both are infinite
            same = (np.abs(logged - recomputed) <= tol) | (logged == recomputed) | (
                np.isnan(logged) & np.isnan(recomputed))
        bad = ~same.reshape(len(same), -1).all(axis=1)
        if bad.any():
            index = int(np.argmax(bad))
            self.mismatches[name] = int(bad.sum())
            self.first[name] = (int(episode[index]), int(step[index]))


def _trusted_profile(logged: Profile, profile: Profile | None, path: str | Path) -> Profile:
    """The profile to recompute with: the logged one, or ``profile`` (which must equal it) when
    the logged one has custom terms (their code runs only from a file the user passes)."""
    if profile is None:
        return logged
    if profile != logged:
        raise ScpsError(f"{path}: profile {profile.name!r} differs from the one the log was "
                        "recorded with; verify needs that same profile")
    return profile


def verify_log(path: str | Path, profile: Profile | None = None) -> VerifyReport:
    """Recompute costs (from the logged scenes and profile) and shaping (from the logged base
    distribution) for every finished step and compare them with what was logged.

    Args:
        path: the log.
        profile: the profile file the log was recorded with, loaded by the user; needed (and
            only used) when the logged profile has custom terms, whose code never runs from
            the log itself.

    Raises:
        CostTermError: the log has custom terms and ``profile`` is None.
        ScpsError: ``profile`` differs from the logged one.
    """
    contents, columns = read_columns(path)
    meta = run_metadata.parse(contents.metadata, path)
    report = VerifyReport(Path(path), steps=len(columns.get("step", ())),
                          episodes=len(contents.episodes),
                          planned_episodes=meta.config.episodes,
                          truncated=contents.truncated, note=contents.completeness_note(),
                          numerics=numerics.decode(contents.metadata.get("numerics")))
    if not report.steps:
        return report
    config = meta.config
    scenes = scenes_from_columns(columns)  # built once: costs and TTC
    trusted = _trusted_profile(meta.profile, profile, path)
    terms = profile_terms(trusted)
    states: dict[str, np.ndarray] = {}
    if any(term.stateful is not None for term in terms):
        rerun = history(columns, trusted, meta.dt_s)
        costs, states = rerun.costs, rerun.states
    else:
        costs = evaluate_terms(scenes, trusted, terms)
    where = (columns["episode"], columns["step"])
    report.compare("violation", columns["violation"], costs.violation, _EXACT_TOL, *where)
    report.compare("cost", columns["cost"], costs.cost, _EXACT_TOL, *where)
    for name, values in {**costs.constraints, **costs.norms, **states}.items():
        if name not in columns:
            report.mismatches[name] = report.steps
            report.first[name] = (int(where[0][0]), int(where[1][0]))
            continue
        report.compare(name, columns[name], values, _EXACT_TOL, *where)
    report.compare("ttc_front", columns["ttc_front"], front_ttc_s(scenes),
                   _EXACT_TOL, *where)
    out = shape(columns["probs_base"], cost=columns["cost"], violation=columns["violation"],
                method=config.method, delta=float(config.delta), beta=float(config.beta),
                filter=config.filter)
    report.compare("probs_filtered", columns["probs_filtered"], out.filtered, _PROB_TOL, *where)
    report.compare("probs_shaped", columns["probs_shaped"], out.probs, _PROB_TOL, *where)
    report.compare("branch", columns["branch"], out.branch, _EXACT_TOL, *where)
    if not config.sample:
        report.compare("action", columns["action"], np.argmax(out.probs, axis=1), _EXACT_TOL,
                       *where)
    return report
