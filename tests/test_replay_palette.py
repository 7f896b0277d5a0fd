"""Every replay colour reads in the viewer's light and dark themes (record/logs/palette.py), and the
recording uses no colour outside the palette."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pytest
from rerun.chunk import RrdReader

from record.logs import palette
from scps.cli import main

FIXTURE = Path(__file__).parent / "fixtures" / "in-distribution_adaptive_cautious_3ep.mcap"


def test_contrast_ratio_hand_computed() -> None:
    """WCAG 2's own end points and a mid grey worked by hand: 128/255 = 0.50196 -> linear
    ((0.50196 + 0.055) / 1.055) ** 2.4 = 0.21586; against white (1.05) / (0.26586) = 3.949."""
    assert palette.contrast_ratio((0, 0, 0), (255, 255, 255)) == pytest.approx(21.0)
    assert palette.contrast_ratio((90, 10, 200), (90, 10, 200)) == 1.0
    assert palette.relative_luminance((128, 128, 128)) == pytest.approx(0.21586, abs=1e-5)
    assert palette.contrast_ratio((128, 128, 128), (255, 255, 255)) == pytest.approx(3.949, abs=1e-3)
    # symmetric, and a pure yellow fails on white while passing on black
    assert palette.contrast_ratio((255, 255, 0), (13, 13, 13)) > 10
    assert palette.contrast_ratio((255, 255, 0), (255, 255, 255)) < 1.1
    assert palette.worst_contrast((255, 255, 0)) < palette.MIN_CONTRAST


def test_every_palette_colour_reads_on_both_theme_backgrounds() -> None:
    colors = palette.all_colors()
    assert {"EGO", "REPLAY", "LOGGED", "PARTNER", "DISTRIBUTIONS[base]", "NORMS[7]",
            "THRESHOLDS[min_ttc_s]"} <= set(colors)
    weak = {name: round(palette.worst_contrast(c), 2) for name, c in colors.items()
            if palette.worst_contrast(c) < palette.MIN_CONTRAST}
    assert weak == {}


def recorded_colors(path: Path) -> set[tuple[int, int, int]]:
    """Every colour component value in an .rrd, as RGB (alpha must be opaque)."""
    store = RrdReader(path).stream().collect()
    table = store.reader(index="step", contents="/**").to_arrow_table()
    found: set[tuple[int, int, int]] = set()
    for name in table.schema.names:
        if not name.endswith(":colors"):
            continue
        values = pc.list_flatten(table.column(name).combine_chunks()).drop_null()
        for rgba in np.unique(np.asarray(values, dtype=np.uint32)).tolist():
            assert rgba & 0xFF == 0xFF, f"{name}: translucent colour {rgba:#010x}"
            found.add(((rgba >> 24) & 0xFF, (rgba >> 16) & 0xFF, (rgba >> 8) & 0xFF))
    return found


def test_the_recording_uses_only_palette_colours(tmp_path: Path) -> None:
    """A colour typed into a drawing module instead of the palette would escape the contrast
    check above; the saved recording shows every colour actually drawn."""
    out = tmp_path / "look.rrd"
    assert main(["replay", str(FIXTURE), "--delta", "1.0", "--save", str(out)]) == 0
    drawn = recorded_colors(out)
    assert len(drawn) >= 10
    assert drawn <= set(palette.all_colors().values())

