"""SCPS: State-wise Constrained Policy Shaping, batched over logged states.

The core is numpy/scipy only: :func:`shape` (Algorithm 1 and every baseline), traffic scenes
(:class:`SceneBatch`), constraints and norms (:func:`evaluate`), and behaviour profiles
(:func:`load_profile`).
"""

from scps.costs import ACTION_NAMES, CONSTRAINT_NAMES, NORM_NAMES, CostBreakdown, evaluate
from scps.errors import ScpsError
from scps.profiles import Profile, ProfileError, load_profile, parse_profile, shipped_profiles
from scps.scene import SceneBatch, make_scene, stack_scenes
from scps.shaping import METHODS, Branch, ShapeResult, shape

__version__ = "0.1.0"

__all__ = [
    "ACTION_NAMES",
    "CONSTRAINT_NAMES",
    "METHODS",
    "NORM_NAMES",
    "Branch",
    "CostBreakdown",
    "Profile",
    "ProfileError",
    "SceneBatch",
    "ScpsError",
    "ShapeResult",
    "evaluate",
    "load_profile",
    "make_scene",
    "parse_profile",
    "shape",
    "shipped_profiles",
    "stack_scenes",
]
