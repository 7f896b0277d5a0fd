"""Profiles: shipped values (paper Table 1), TOML round trip, strict validation."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from scps.costs import CONSTRAINT_NAMES, NORM_NAMES
from scps.errors import ScpsError
from scps.profiles import (
    PROFILES_DIR,
    Profile,
    ProfileError,
    load_profile,
    parse_profile,
    profile_to_toml,
    shipped_profiles,
)

MINIMAL = """\
name = "mine"
[norms]
speed_limit_mps = 27
following_distance_m = 12.5
min_ttc_s = 2.5
lane_preference = "none"
"""


def test_shipped_profiles_listed() -> None:
    import scps

    assert Path(scps.__file__).resolve().parent / "data" / "profiles" == PROFILES_DIR
    assert {"cautious", "efficient"} <= set(shipped_profiles())


@pytest.mark.parametrize(("name", "limit", "distance", "ttc", "preference"), [
    ("cautious", 25.0, 15.0, 3.0, "right"),
    ("efficient", 30.0, 10.0, 2.0, "left"),
])
def test_shipped_profiles_match_table_1(name: str, limit: float, distance: float, ttc: float,
                                        preference: str) -> None:
    p = load_profile(name)
    assert (p.name, p.speed_limit_mps, p.following_distance_m, p.min_ttc_s, p.lane_preference) \
        == (name, limit, distance, ttc, preference)
    assert p.collision_ttc_s == 1.0
    assert dict(p.norm_weights) == dict.fromkeys(NORM_NAMES, 1.0)
    assert dict(p.constraint_weights) == dict.fromkeys(CONSTRAINT_NAMES, 1.0)
    assert not p.authors_rear_gap and not p.envelope_constraints
    assert p.description
    assert load_profile(PROFILES_DIR / f"{name}.toml") == p
    assert load_profile(str(PROFILES_DIR / f"{name}.toml")) == p


def test_minimal_profile_defaults() -> None:
    p = parse_profile(MINIMAL, source="mine.toml")
    assert p.speed_limit_mps == 27.0 and isinstance(p.speed_limit_mps, float)
    assert p.description == "" and p.collision_ttc_s == 1.0
    assert dict(p.norm_weights) == dict.fromkeys(NORM_NAMES, 1.0)
    assert p == Profile(name="mine", speed_limit_mps=27, following_distance_m=12.5,
                        min_ttc_s=2.5, lane_preference="none")


def test_partial_weights_and_options() -> None:
    text = MINIMAL + """
[norms.weights]
SpeedNorm = 2
[constraints]
collision_ttc_s = 0.5
[constraints.weights]
SafetyEnvelopeConstraint = 0.0
[options]
envelope_constraints = true
authors_rear_gap = true
"""
    p = parse_profile(text)
    assert p.norm_weights["SpeedNorm"] == 2.0 and p.norm_weights["BrakingNorm"] == 1.0
    assert p.constraint_weights["SafetyEnvelopeConstraint"] == 0.0
    assert p.collision_ttc_s == 0.5 and p.envelope_constraints and p.authors_rear_gap


@pytest.mark.parametrize("name", ["cautious", "efficient"])
def test_round_trip_shipped(name: str) -> None:
    p = load_profile(name)
    assert parse_profile(profile_to_toml(p)) == p
    assert hash(parse_profile(profile_to_toml(p))) == hash(p)


def test_profile_is_immutable() -> None:
    p = load_profile("cautious")
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.min_ttc_s = 1.0  # type: ignore[misc]
    with pytest.raises(TypeError):
        p.norm_weights["SpeedNorm"] = 5.0  # type: ignore[index]


NUMBERS = st.floats(min_value=0, max_value=1e6, allow_nan=False, allow_infinity=False)
POSITIVE = st.floats(min_value=1e-6, max_value=1e6, allow_nan=False, allow_infinity=False)


@settings(max_examples=60, deadline=None)
@given(name=st.text(min_size=1).filter(str.strip), description=st.text(),
       limit=NUMBERS, distance=NUMBERS, ttc=POSITIVE, collision=POSITIVE,
       preference=st.sampled_from(["right", "left", "none"]),
       weights=st.lists(NUMBERS, min_size=10, max_size=10), flags=st.tuples(st.booleans(),
                                                                            st.booleans()))
def test_round_trip_any(name: str, description: str, limit: float, distance: float, ttc: float,
                        collision: float, preference: str, weights: list[float],
                        flags: tuple[bool, bool]) -> None:
    p = Profile(name=name, description=description, speed_limit_mps=limit,
                following_distance_m=distance, min_ttc_s=ttc, collision_ttc_s=collision,
                lane_preference=preference,
                norm_weights=dict(zip(NORM_NAMES, weights[:6], strict=True)),
                constraint_weights=dict(zip(CONSTRAINT_NAMES, weights[6:], strict=True)),
                authors_rear_gap=flags[0], envelope_constraints=flags[1])
    assert parse_profile(profile_to_toml(p)) == p


def _replace(line: str, new: str) -> str:
    assert line in MINIMAL
    return MINIMAL.replace(line, new)


INVALID = [
    # (text, key named in the message, value named in the message, problem)
    (MINIMAL + "colour = 'red'\n", "norms.colour", "'red'", "unknown key"),
    ("color = 1\n" + MINIMAL, "color", "1", "unknown key"),
    (MINIMAL + "[norms.weights]\nSpeedNrm = 1.0\n", "norms.weights.SpeedNrm", "1.0",
     "unknown key"),
    (MINIMAL + "[options]\nfast = true\n", "options.fast", "True", "unknown key"),
    (MINIMAL + "[extra]\na = 1\n", "extra", "{'a': 1}", "unknown key"),
    (_replace("min_ttc_s = 2.5\n", ""), "norms.min_ttc_s", "", "missing"),
    (_replace('name = "mine"\n', ""), "name", "", "missing"),
    ('name = "x"\n', "norms.speed_limit_mps", "", "missing"),
    (_replace("min_ttc_s = 2.5", "min_ttc_s = 0"), "norms.min_ttc_s", "0", "> 0"),
    (_replace("min_ttc_s = 2.5", "min_ttc_s = -1.0"), "norms.min_ttc_s", "-1.0", "> 0"),
    (_replace("min_ttc_s = 2.5", "min_ttc_s = nan"), "norms.min_ttc_s", "nan", "finite"),
    (_replace("min_ttc_s = 2.5", "min_ttc_s = true"), "norms.min_ttc_s", "True", "number"),
    (_replace("min_ttc_s = 2.5", "min_ttc_s = '2.5'"), "norms.min_ttc_s", "'2.5'", "number"),
    (_replace("speed_limit_mps = 27", "speed_limit_mps = inf"), "norms.speed_limit_mps", "inf",
     "finite"),
    (_replace("speed_limit_mps = 27", "speed_limit_mps = -27"), "norms.speed_limit_mps", "-27",
     ">= 0"),
    (_replace("following_distance_m = 12.5", "following_distance_m = -0.5"),
     "norms.following_distance_m", "-0.5", ">= 0"),
    (_replace('lane_preference = "none"', 'lane_preference = "middle"'),
     "norms.lane_preference", "'middle'", "one of"),
    (_replace('lane_preference = "none"', "lane_preference = 1"), "norms.lane_preference", "1",
     "string"),
    (_replace('name = "mine"', "name = 5"), "name", "5", "string"),
    (_replace('name = "mine"', 'name = "  "'), "name", "'  '", "empty"),
    (MINIMAL + "[norms.weights]\nSpeedNorm = -1\n", "norms.weights.SpeedNorm", "-1", ">= 0"),
    (MINIMAL + "[norms.weights]\nSpeedNorm = nan\n", "norms.weights.SpeedNorm", "nan", "finite"),
    (MINIMAL + "[norms.weights]\nSpeedNorm = false\n", "norms.weights.SpeedNorm", "False",
     "number"),
    (MINIMAL + "[constraints.weights]\nCollisionConstraint = -inf\n",
     "constraints.weights.CollisionConstraint", "-inf", "finite"),
    (MINIMAL + "[constraints]\ncollision_ttc_s = 0.0\n", "constraints.collision_ttc_s", "0.0",
     "> 0"),
    (MINIMAL + "[constraints]\ncollision_ttc_s = -1\n", "constraints.collision_ttc_s", "-1",
     "> 0"),
    (MINIMAL + "[options]\nauthors_rear_gap = 1\n", "options.authors_rear_gap", "1",
     "true or false"),
    (MINIMAL + "options = 3\n", "norms.options", "3", "unknown key"),
    ("options = 3\n" + MINIMAL, "options", "3", "expected a table"),
    ("norms = 'fast'\nname = 'x'\n", "norms", "'fast'", "expected a table"),
]


@pytest.mark.parametrize(("text", "key", "value", "problem"), INVALID)
def test_invalid_profile_file(tmp_path: Path, text: str, key: str, value: str,
                              problem: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ProfileError) as info:
        load_profile(path)
    message = str(info.value)
    assert "\n" not in message
    assert str(path) in message
    assert f"'{key}'" in message
    assert value in message
    assert problem in message
    assert info.value.key == key and info.value.source == str(path)


def test_invalid_toml_syntax(tmp_path: Path) -> None:
    path = tmp_path / "broken.toml"
    path.write_text("name = \n")
    with pytest.raises(ProfileError, match=r"broken\.toml: invalid TOML"):
        load_profile(path)


def test_unknown_name_and_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ProfileError, match="unknown profile 'reckless'.*cautious"):
        load_profile("reckless")
    with pytest.raises(ProfileError, match="missing.toml: cannot read"):
        load_profile(tmp_path / "missing.toml")


def test_profile_error_is_a_scps_value_error() -> None:
    assert issubclass(ProfileError, ScpsError) and issubclass(ProfileError, ValueError)


@pytest.mark.parametrize(("changes", "key"), [
    ({"min_ttc_s": 0.0}, "min_ttc_s"),
    ({"speed_limit_mps": math.nan}, "speed_limit_mps"),
    ({"lane_preference": "up"}, "lane_preference"),
    ({"authors_rear_gap": "yes"}, "authors_rear_gap"),
    ({"norm_weights": {"Speed": 1.0}}, "norm_weights.Speed"),
    ({"constraint_weights": {"CollisionConstraint": -2.0}},
     "constraint_weights.CollisionConstraint"),
])
def test_direct_construction_is_validated(changes: dict[str, Any], key: str) -> None:
    # Any: the values are deliberately of the wrong type or out of range
    with pytest.raises(ProfileError, match=f"Profile: key '{key}'"):
        dataclasses.replace(load_profile("cautious"), **changes)


def test_the_thresholds_table_is_the_one_source() -> None:
    """scps.profiles.THRESHOLDS names every threshold once: the schema and 'scps profiles' are
    built from it; the Profile fields, the built-in terms' parameters and the module docstring
    are checked against it here."""
    from scps import cli_profiles, profiles
    from scps.terms import BUILTIN_TERMS

    fields = {f.name: f for f in dataclasses.fields(profiles.Profile)}
    for threshold in profiles.THRESHOLDS:
        field = fields[threshold.name]
        assert (field.default is dataclasses.MISSING) == threshold.required, threshold.name
        schema = profiles.SCHEMA[threshold.table]
        assert isinstance(schema, dict) and threshold.name in schema
        assert threshold.users(), f"{threshold.name} is no built-in term's parameter"
        assert threshold.column in cli_profiles.HEADER
        table = str(profiles.__doc__).split(f"[{threshold.table}]\n", 1)[1]
        assert f"    {threshold.name}{'*' if threshold.required else ''} = " in table
    params = {p for term in BUILTIN_TERMS.values() for p in term.params}
    assert params == {t.name for t in profiles.THRESHOLDS}
