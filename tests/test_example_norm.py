"""The shipped worked example: KeepRightNorm (keep right except to overtake) and its profile."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import numpy as np
import pytest
from costs_reference import random_scenes, realistic_scenes, reference_neighbours, scene_rows

from scps.cli import main
from scps.costs import NORM_NAMES, action_context, evaluate
from scps.examples.keep_right import keep_right
from scps.profiles import load_profile, profile_file
from scps.scene import SceneBatch, make_scene

PROFILE = Path(str(resources.files("scps.examples") / "keep_right.toml"))
ONE_LANE_CAR = 25.0


def norm_row(scenes: SceneBatch, window_m: float = 60.0) -> list[float]:
    ctx = action_context(scenes, load_profile("cautious"))
    result: list[float] = keep_right(scenes, ctx, overtake_window_m=window_m)[0].tolist()
    return result


# rows are [LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER]; 3 lanes at y = 0, 4, 8; ego speed 25
@pytest.mark.parametrize(("others", "ego_y", "expected"), [
    ((), 0.0, [1, 1, 1, 1, 1]),                   # leftmost lane, road empty: move right
    ((), 8.0, [1, 0, 0, 0, 0]),                   # rightmost: only LANE_LEFT leaves it
    (((30.0, 8.0, 20.0),), 4.0, [1, 0, 0, 0, 1]),  # passing a slower car on the right...
    (((80.0, 8.0, 20.0),), 4.0, [1, 1, 0, 1, 1]),  # ...beyond the window: not passing
    (((30.0, 8.0, 27.0),), 4.0, [1, 1, 0, 0, 1]),  # faster car on the right: only FASTER passes
    (((-10.0, 8.0, 10.0),), 4.0, [1, 1, 0, 1, 1]),  # a car behind on the right is not passed
])
def test_hand_computed(others: tuple[tuple[float, float, float], ...], ego_y: float,
                       expected: list[float]) -> None:
    xs = [0.0] + [o[0] for o in others]
    ys = [ego_y] + [o[1] for o in others]
    vxs = [ONE_LANE_CAR] + [o[2] for o in others]
    assert norm_row(make_scene(xs, ys, vxs, lanes_count=3)) == expected


def reference_keep_right(scenes: SceneBatch, window_m: float) -> np.ndarray:
    """One scene and action at a time, with the reference neighbour search."""
    ctx = action_context(scenes, load_profile("cautious"))
    out = np.zeros((len(scenes), 5))
    for n, row in enumerate(scene_rows(scenes)):
        rightmost = row["lanes_count"] - 1
        for action in range(5):
            lane = int(ctx.next_lane[n, action])
            if lane >= rightmost:
                continue
            front, _ = reference_neighbours(row, lane + 1)
            ego = row["ego"]
            passing = front >= 0 and row["x_m"][front] - row["x_m"][ego] <= window_m and \
                row["vx_mps"][front] < ctx.next_speed_mps[n, action]
            out[n, action] = 0.0 if passing else 1.0
    return out


@pytest.mark.parametrize("window_m", [0.0, 20.0, 60.0])
def test_matches_the_slow_reference(window_m: float) -> None:
    rng = np.random.default_rng(4)
    for scenes in (random_scenes(rng, 300, coarse=True), realistic_scenes(rng, 200)):
        ctx = action_context(scenes, load_profile("cautious"))
        np.testing.assert_array_equal(keep_right(scenes, ctx, overtake_window_m=window_m),
                                      reference_keep_right(scenes, window_m))


def test_shipped_profile_adds_the_norm_to_cautious(capsys: pytest.CaptureFixture[str]) -> None:
    profile = load_profile(PROFILE)
    assert [t.name for t in profile.custom_norms] == ["KeepRightNorm"]
    assert profile.lane_preference == "none"
    scenes = realistic_scenes(np.random.default_rng(0), 500)
    result = evaluate(scenes, profile)
    assert list(result.norms) == [*NORM_NAMES, "KeepRightNorm"]
    assert 0 < result.norms["KeepRightNorm"].mean() < 1
    assert main(["profiles", "check", str(PROFILE)]) == 0
    assert "custom norm: KeepRightNorm = scps.examples.keep_right:keep_right" in \
        capsys.readouterr().out


def test_bad_window_names_the_term(tmp_path: Path) -> None:
    text = PROFILE.read_text().replace("overtake_window_m = 60.0", "overtake_window_m = -1.0")
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=r"norm 'KeepRightNorm' .*overtake_window_m must be >= 0"):
        evaluate(realistic_scenes(np.random.default_rng(0), 3), load_profile(path))


def test_the_documented_check_works_from_any_folder(capsys: pytest.CaptureFixture[str]) -> None:
    """``scps profiles check keep_right.toml`` as docs/write-your-own-norm.md says, in a folder
    without that file (the test runs in an empty one): the shipped example."""
    assert not Path("keep_right.toml").exists()
    assert profile_file("keep_right.toml") == PROFILE
    assert load_profile("keep_right.toml") == load_profile(PROFILE)
    assert main(["profiles", "check", "keep_right.toml"]) == 0
    assert f"keep_right.toml (the shipped example {PROFILE}): valid profile" in \
        capsys.readouterr().out
    doc = (Path(__file__).resolve().parents[1] / "docs" / "write-your-own-norm.md").read_text()
    assert "scps profiles check keep_right.toml" in doc


def test_a_local_file_of_the_same_name_comes_first(tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    text = PROFILE.read_text().replace('name = "cautious-keep-right"', 'name = "mine"')
    assert 'name = "mine"' in text
    (tmp_path / "keep_right.toml").write_text(text)
    assert profile_file("keep_right.toml") == Path("keep_right.toml")
    assert load_profile("keep_right.toml").name == "mine"
    with pytest.raises(ValueError, match="cannot read profile"):
        load_profile("no_such_example.toml")
