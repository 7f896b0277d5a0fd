"""The shaping settings as one typed value, validated in one place.

:class:`ShapingSettings` is what turns a base policy's output into a supervised one apart from
the profile: the method, its KL budget or fixed temperature, the permissible-action filter and
the softmax temperature of Q-values. :func:`scps.shaping.shape`, :class:`scps.Supervisor`,
``record``'s run configuration and ``replay``'s re-shaping all check their settings with
:meth:`ShapingSettings.validate`, so a bad value reads the same everywhere: a
:class:`~scps.errors.FieldError` naming the field (the ``scps`` command names its flag).
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass, fields
from typing import Final

import numpy as np

from scps.errors import FieldError

#: every shaping method (:func:`scps.shaping.shape`)
METHODS: Final = ("unsupervised", "filter", "naive", "adaptive", "fixed", "projection")


def positive(name: str, value: object) -> float:
    """``value`` as a float if it is a finite real number > 0 (not a bool).

    Raises:
        FieldError: naming ``name``: "must be a finite number > 0, got ...".
    """
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Real) \
            or not (np.isfinite(float(value)) and float(value) > 0.0):
        raise FieldError(name, f"must be a finite number > 0, got {value!r}")
    return float(value)


def method_name(value: object) -> str:
    """``value`` if it names one of :data:`METHODS`.

    Raises:
        FieldError: ``method: unknown method ...; choose one of ...``.
    """
    if not isinstance(value, str) or value not in METHODS:
        raise FieldError("method", f": unknown method {value!r}; choose one of "
                         f"{', '.join(METHODS)}")
    return value


def flag(name: str, value: object) -> bool:
    """``value`` as a bool if it is one (Python's or numpy's).

    Raises:
        FieldError: naming ``name``: "must be True or False, got ...".
    """
    if not isinstance(value, bool | np.bool_):
        raise FieldError(name, f"must be True or False, got {value!r}")
    return bool(value)


@dataclass(frozen=True)
class ShapingSettings:
    """How base distributions are shaped (everything but the profile).

    Attributes:
        method: one of :data:`METHODS`.
        delta: KL budget in nats (> 0) of ``adaptive``.
        beta: temperature (> 0) applied to the normalised cost by ``fixed``.
        filter: apply the permissible-action filter (False: the paper's no-filter ablation).
        temperature: softmax temperature (> 0) turning Q-values into the base distribution.
    """

    method: str = "adaptive"
    delta: float = 0.1
    beta: float = 0.1
    filter: bool = True
    temperature: float = 1.0

    def validate(self) -> ShapingSettings:
        """The settings with numbers as floats and the filter as a bool.

        Raises:
            FieldError: naming the first bad field, in field order.
        """
        return ShapingSettings(method=method_name(self.method),
                               delta=positive("delta", self.delta),
                               beta=positive("beta", self.beta),
                               filter=flag("filter", self.filter),
                               temperature=positive("temperature", self.temperature))

    def replace(self, **changes: object) -> ShapingSettings:
        """A validated copy with the given fields changed (None keeps a field)."""
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        values.update({k: v for k, v in changes.items() if v is not None})
        return ShapingSettings(**values).validate()


#: the defaults of every entry point (Supervisor, shape, scps record, scps replay)
DEFAULTS: Final = ShapingSettings()
