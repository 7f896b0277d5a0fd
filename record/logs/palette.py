"""Colours that read in both of the viewer's themes: those of ``scps replay``'s recording and of
the road view in every log (:mod:`record.logs.view`).

Rerun's 2D and plot views are drawn on the theme's background, and the labels in a 2D view sit
on a box of that background's colour. A colour used for a mark or a label must stand out against
both backgrounds, so every replay colour has a contrast ratio of at least :data:`MIN_CONTRAST`
with each of :data:`THEME_BACKGROUNDS` (the WCAG 2 ratio; 3:1 is its floor for graphics and large
text). The backgrounds are the viewer's own, measured from its screenshots (a test re-measures
them where a headless viewer runs). Only mid-luminance colours pass: pure yellow fails on white,
a dark blue on black.
"""

from __future__ import annotations

Rgb = tuple[int, int, int]

#: background of a 2D or time-series view in Rerun 0.41's themes (sRGB)
THEME_BACKGROUNDS: dict[str, Rgb] = {"dark": (13, 13, 13), "light": (255, 255, 255)}
#: the least contrast ratio a replay colour has with each theme background
MIN_CONTRAST = 3.0


def relative_luminance(color: Rgb) -> float:
    """WCAG 2 relative luminance of an sRGB colour (0 black .. 1 white)."""
    def linear(channel: int) -> float:
        c = channel / 255.0
        return c / 12.92 if c <= 0.04045 else ((c + 0.055) / 1.055) ** 2.4

    r, g, b = (linear(c) for c in color)
    return 0.2126 * r + 0.7152 * g + 0.0722 * b


def contrast_ratio(a: Rgb, b: Rgb) -> float:
    """WCAG 2 contrast ratio of two colours, 1 (equal) .. 21 (black on white)."""
    la, lb = sorted((relative_luminance(a), relative_luminance(b)), reverse=True)
    return (la + 0.05) / (lb + 0.05)


def worst_contrast(color: Rgb) -> float:
    """The lower of the colour's contrast ratios with the theme backgrounds."""
    return min(contrast_ratio(color, bg) for bg in THEME_BACKGROUNDS.values())


# ----------------------------------------------------------------------------- the colours
#: the road's edge lines, dividers and metre scale
ROAD_EDGE: Rgb = (120, 120, 120)
ROAD_DIVIDER: Rgb = (140, 140, 140)
SCALE: Rgb = (128, 128, 128)
#: the ego (green, red on a crash), the other vehicles, the front vehicle its TTC refers to
EGO: Rgb = (30, 160, 70)
CRASH: Rgb = (230, 40, 40)
OTHER: Rgb = (70, 120, 230)
PARTNER: Rgb = (200, 60, 200)
#: whatever belongs to the logged decision, and to the replay's
LOGGED: Rgb = (128, 128, 128)
REPLAY: Rgb = (225, 100, 0)
#: bar colour of each distribution, in drawing order within a group
DISTRIBUTIONS: dict[str, Rgb] = {"base": (130, 130, 130), "filtered": (80, 130, 235),
                                 "shaped": EGO, "replay": REPLAY}
#: the chart's probability grid and labels, and the tag of an action the constraints forbid
AXIS: Rgb = SCALE
UNSAFE: Rgb = (230, 50, 50)
#: the profile's TTC thresholds in the TTC plot, and the KL budget
THRESHOLDS: dict[str, Rgb] = {"min_ttc_s": (190, 125, 0), "collision_ttc_s": UNSAFE}
BUDGET: Rgb = (120, 120, 220)
#: the per-norm series, in profile order (cycled)
NORMS: tuple[Rgb, ...] = ((228, 26, 28), (55, 126, 184), (60, 150, 60), (152, 78, 163),
                          (230, 110, 0), (166, 86, 40), (0, 150, 170), (150, 150, 0))


def all_colors() -> dict[str, Rgb]:
    """Every colour above by name (``NORMS[2]``, ``DISTRIBUTIONS[base]``), for checks."""
    found: dict[str, Rgb] = {}
    for name, value in globals().items():
        if not name.isupper() or name in ("THEME_BACKGROUNDS", "MIN_CONTRAST"):
            continue
        if isinstance(value, dict):
            found.update({f"{name}[{key}]": color for key, color in value.items()})
        elif isinstance(value, tuple) and value and isinstance(value[0], tuple):
            found.update({f"{name}[{i}]": color for i, color in enumerate(value)})
        elif isinstance(value, tuple):
            found[name] = value
    return found
