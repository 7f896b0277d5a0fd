"""SCPS: State-wise Constrained Policy Shaping, batched over logged states.

The core is numpy/scipy only: :func:`shape` (Algorithm 1 and every baseline), traffic scenes
(:class:`SceneBatch`), constraints and norms (:func:`evaluate`), behaviour profiles
(:func:`load_profile`), your own cost terms (:class:`CustomTerm`, :mod:`scps.terms`), with memory
(:class:`StatefulTerm`, :class:`EpisodeState`, :mod:`scps.history`); and the
whole supervised decision in one object (:class:`Supervisor`).
"""

# first: scps.numerics notes the numeric environment variables before numpy reads them
from scps import numerics  # noqa: F401
from scps.costs import ACTION_NAMES, CONSTRAINT_NAMES, NORM_NAMES, CostBreakdown, evaluate
from scps.errors import ScpsError
from scps.history import EpisodeState, evaluate_history
from scps.profiles import Profile, ProfileError, load_profile, parse_profile, shipped_profiles
from scps.scene import SceneBatch, make_scene, stack_scenes
from scps.shaping import METHODS, Branch, ShapeResult, shape
from scps.supervisor import Assessment, Decision, Supervisor, softmax
from scps.terms import CostTermError, CustomTerm, StatefulTerm

__version__ = "0.1.0"

__all__ = [
    "ACTION_NAMES",
    "Assessment",
    "CONSTRAINT_NAMES",
    "METHODS",
    "NORM_NAMES",
    "Branch",
    "CostBreakdown",
    "CostTermError",
    "CustomTerm",
    "Decision",
    "EpisodeState",
    "Profile",
    "ProfileError",
    "SceneBatch",
    "ScpsError",
    "ShapeResult",
    "StatefulTerm",
    "Supervisor",
    "evaluate",
    "evaluate_history",
    "load_profile",
    "make_scene",
    "parse_profile",
    "shape",
    "shipped_profiles",
    "softmax",
    "stack_scenes",
]
