"""The statistical settings of an analysis and their defaults (no heavy imports: ``scps analyze
--help`` prints the defaults from here).

:mod:`analyze.stats` takes its defaults from here, :func:`analyze.analysis.analyse` one
:class:`Settings`, and every statement of a level ("95 % CI", "p < 0.05") is derived from its
``confidence``.
"""

from __future__ import annotations

from dataclasses import dataclass

CONFIDENCE = 0.95
N_RESAMPLES = 2000
#: the fewest bootstrap resamples ``scps analyze`` accepts
MIN_RESAMPLES = 100
SEED = 0


@dataclass(frozen=True)
class Settings:
    """Statistical settings (see :mod:`analyze.stats`).

    Attributes:
        confidence: the level of every confidence interval; a paired test is significant when
            its p-value is below :attr:`alpha`, so that a change is significant exactly when its
            paired t interval excludes 0.
        n_resamples: bootstrap resamples.
        seed: bootstrap seed.
    """

    confidence: float = CONFIDENCE
    n_resamples: int = N_RESAMPLES
    seed: int = SEED

    @property
    def alpha(self) -> float:
        """The significance level, 1 - confidence (0.05 for 95 %)."""
        return round(1.0 - self.confidence, 12)
