"""scps.Supervisor: the one decision path, equal to the logged fixture, batched = per state, bad input."""

from __future__ import annotations

import dataclasses
from copy import deepcopy
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from costs_reference import random_scenes
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from record.logs.logread import episode_records, read_log
from record.runner.rollout import decision_fields
from record.sim.scenes import scenes_from_columns
from replay.reshape import logged_settings
from scps import Branch, Decision, Supervisor, load_profile, make_scene, softmax
from scps.costs import evaluate
from scps.errors import FieldError, ScpsError
from scps.profiles import shipped_profiles
from scps.shaping import METHODS, shape

FIXTURES = sorted((Path(__file__).resolve().parent / "fixtures").glob("*.mcap"))
assert FIXTURES, "no fixture logs in tests/fixtures"


def _supervisor_of(path: Path) -> Supervisor:
    settings = logged_settings(read_log(path).metadata)
    return Supervisor(settings.profile, method=settings.method, delta=settings.delta,
                      beta=settings.beta, filter=settings.filter, temperature=settings.temperature)


def _scene(ego_speed: float = 25.0, front_gap_m: float = 10.0) -> Any:
    """Ego in lane 1 of 3, a slower car ahead in the same lane."""
    return make_scene(x_m=[0.0, 5.0 + front_gap_m], y_m=[4.0, 4.0], vx_mps=[ego_speed, 15.0],
                      lanes_count=3, ego=0)


def _assert_redecided_exactly(path: Path) -> None:
    """Every step of the log, re-decided one state at a time from its logged Q-values and
    scene, gives exactly the logged decision fields (the recorder's own decision path)."""
    supervisor = _supervisor_of(path)
    steps = 0
    for record in episode_records(path):
        columns = record.columns
        scenes = scenes_from_columns(columns)
        for t in range(len(columns["step"])):
            fields = decision_fields(supervisor.decide(scenes[t], q_values=columns["q_values"][t]))
            for name, value in fields.items():
                np.testing.assert_array_equal(value, columns[name][t], err_msg=f"{name} step {t}")
            steps += 1
    assert steps >= 3 * 4


@pytest.mark.usefixtures("portable_numerics")
@pytest.mark.parametrize("path", FIXTURES, ids=lambda p: p.name)
def test_redeciding_the_fixture_gives_the_logged_fields(path: Path) -> None:
    _assert_redecided_exactly(path)


def test_redeciding_a_fresh_recording_gives_the_logged_fields(recorded_log: Path) -> None:
    _assert_redecided_exactly(recorded_log)


@pytest.mark.parametrize("path", FIXTURES, ids=lambda p: p.name)
def test_decide_batch_rows_equal_decide(path: Path) -> None:
    supervisor = _supervisor_of(path)
    record = episode_records(path)[0]
    scenes = scenes_from_columns(record.columns)
    q = record.columns["q_values"]
    batch = supervisor.decide_batch(scenes, q_values=q)
    assert len(batch) == len(scenes)
    for t in range(len(scenes)):
        one = supervisor.decide(scenes[t], q_values=q[t])
        row = batch[t]
        for name in ("q_values", "base", "filtered", "probs", "violation", "cost", "permissible"):
            np.testing.assert_array_equal(getattr(row, name), getattr(one, name), name)
        assert (row.action, row.branch, row.ttc_front_s) == (one.action, one.branch,
                                                             one.ttc_front_s)
        np.testing.assert_array_equal([row.beta, row.kl], [one.beta, one.kl])
        assert row.norms.keys() == one.norms.keys()


def test_decision_by_hand() -> None:
    """Adaptive SCPS against the pieces it is made of, computed here independently."""
    supervisor = Supervisor("cautious", method="adaptive", delta=0.05, temperature=2.0)
    scene = _scene()
    q = np.array([0.1, 0.5, -0.2, 1.5, 0.0])
    decision = supervisor.decide(scene, q_values=q)
    profile = load_profile("cautious")
    costs = evaluate(scene, profile)
    base = np.exp(q / 2.0) / np.exp(q / 2.0).sum()
    np.testing.assert_allclose(decision.base, base, rtol=1e-15)
    out = shape(decision.base, cost=costs.cost[0], violation=costs.violation[0],
                method="adaptive", delta=0.05)
    np.testing.assert_array_equal(decision.probs, out.probs)
    np.testing.assert_array_equal(decision.violation, costs.violation[0])
    assert decision.action == int(np.argmax(out.probs))
    assert set(decision.norms) == set(costs.norms) and set(decision.constraints) == set(
        costs.constraints)
    assert decision.kl <= 0.05 + 1e-9
    # 10 m gap closing at 10 m/s: TTC 1 s
    assert decision.ttc_front_s == pytest.approx(1.0)
    # FASTER into a car 1 s ahead violates the collision constraint and is filtered out
    assert decision.violation[3] > 0 and decision.probs[3] == 0.0 and not decision.permissible[3]


def test_probs_are_taken_as_the_base_distribution() -> None:
    supervisor = Supervisor(method="filter", temperature=7.0)
    probs = np.array([0.1, 0.2, 0.3, 0.35, 0.05])
    decision = supervisor.decide(_scene(), probs=probs)
    np.testing.assert_array_equal(decision.base, probs)
    assert decision.q_values.shape == (0,)
    assert decision.branch == Branch.FILTERED
    assert "q_values" not in decision_fields(decision)


def test_sampling_uses_the_generator_in_state_order() -> None:
    supervisor = Supervisor(method="unsupervised")
    scenes = scenes_from_columns(episode_records(FIXTURES[0])[0].columns)
    q = np.zeros((len(scenes), 5))
    batch = supervisor.decide_batch(scenes, q_values=q, rng=np.random.default_rng(3))
    rng = np.random.default_rng(3)
    expected = [rng.choice(5, p=np.full(5, 0.2)) for _ in range(len(scenes))]
    assert batch.action.tolist() == expected
    again = [supervisor.decide(scenes[t], q_values=q[t], rng=rng2).action
             for rng2 in [np.random.default_rng(3)] for t in range(len(scenes))]
    assert again == expected


def test_softmax_is_the_core_one() -> None:
    q = np.array([[1.0, 2.0, 3.0, 4.0, 5.0]])
    np.testing.assert_allclose(softmax(q, 1.0).sum(), 1.0)
    assert Decision.__module__ == "scps.supervisor"


@pytest.mark.parametrize(("kwargs", "word"), [
    ({"method": "greedy"}, "method"), ({"delta": 0.0}, "delta"), ({"delta": float("nan")}, "delta"),
    ({"beta": -1.0}, "beta"), ({"temperature": float("inf")}, "temperature"),
    ({"filter": "yes"}, "filter"), ({"profile": 3}, "profile"), ({"profile": "no-such"}, "no-such"),
    ({"delta": "0.1"}, "delta"),
])
def test_bad_constructor_arguments_name_the_argument(kwargs: dict[str, Any], word: str) -> None:
    with pytest.raises(ScpsError, match=word) as caught:
        Supervisor(**kwargs)
    if isinstance(caught.value, FieldError):
        assert caught.value.field == next(iter(kwargs))
    else:  # a profile that does not exist
        assert kwargs == {"profile": "no-such"}


@pytest.mark.parametrize(("kwargs", "word"), [
    ({}, "exactly one"), ({"q_values": np.zeros(5), "probs": np.full(5, 0.2)}, "exactly one"),
    ({"q_values": np.zeros(4)}, "q_values"), ({"q_values": np.zeros((1, 5))}, "q_values"),
    ({"q_values": [0, 0, np.nan, 0, 0]}, "q_values"), ({"probs": [0.5, 0.5, 0.5, 0, 0]}, "sum"),
    ({"probs": np.full(5, 0.2), "rng": 3}, "rng"), ({"q_values": ["a"] * 5}, "q_values"),
])
def test_bad_decide_arguments_name_the_argument(kwargs: dict[str, Any], word: str) -> None:
    with pytest.raises(FieldError, match=word):
        Supervisor().decide(_scene(), **kwargs)


def test_decide_takes_one_state_only() -> None:
    scenes = scenes_from_columns(episode_records(FIXTURES[0])[0].columns)
    with pytest.raises(FieldError, match="^scene must be a SceneBatch of one state"):
        Supervisor().decide(scenes, q_values=np.zeros(5))
    with pytest.raises(FieldError, match="^scenes must be a SceneBatch"):
        Supervisor().decide_batch("scene", q_values=np.zeros((1, 5)))  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        Supervisor().decide(scenes[0], q_values=np.zeros(5))[0]


@pytest.mark.parametrize("use_filter", [True, False])
def test_assess_is_the_decisions_view_of_the_state(use_filter: bool) -> None:
    supervisor = Supervisor("cautious", filter=use_filter)
    scene = _scene()
    assessment = supervisor.assess(scene)
    decision = supervisor.decide(scene, q_values=np.array([0.3, 0.1, 0.0, 2.0, -1.0]))
    np.testing.assert_array_equal(assessment.permissible, decision.permissible)
    np.testing.assert_array_equal(assessment.violation, decision.violation)
    np.testing.assert_array_equal(assessment.cost, decision.cost)
    assert assessment.ttc_front_s == decision.ttc_front_s
    assert assessment.norms.keys() == decision.norms.keys()
    expected = (assessment.violation == assessment.violation.min()) if use_filter else np.ones(5)
    np.testing.assert_array_equal(assessment.permissible, expected.astype(bool))
    assert not use_filter or not assessment.permissible[3]  # FASTER into the car ahead


# ---------------------------------------------------------------------------- one state = its row
def _assert_same_decision(one: Decision, row: Decision, where: str) -> None:
    """Every field of two single decisions equal bit for bit (NaN where NaN, same dtypes)."""
    for field in dataclasses.fields(Decision):
        a, b = getattr(one, field.name), getattr(row, field.name)
        if isinstance(a, dict):
            assert list(a) == list(b), f"{where}: {field.name} names"
            pairs = [(f"{field.name}[{k}]", a[k], b[k]) for k in a]
        else:
            pairs = [(field.name, a, b)]
        for name, x, y in pairs:
            assert type(x) is type(y), f"{where}: {name} {type(x)} != {type(y)}"
            x, y = np.asarray(x), np.asarray(y)
            assert (x.dtype, x.shape) == (y.dtype, y.shape), f"{where}: {name}"
            assert x.tobytes() == y.tobytes(), f"{where}: {name} {x!r} != {y!r}"


def _agent_outputs(rng: np.random.Generator, n: int, kind: str) -> np.ndarray:
    """(n, 5) Q-values or probabilities, with ties, extremes and zero-mass actions."""
    q = rng.normal(size=(n, 5)) * rng.choice([0.01, 1.0, 30.0, 800.0], (n, 1))
    q[rng.random((n, 5)) < 0.2] = 0.0  # ties
    if kind == "q_values":
        return q
    probs = softmax(q, 1.0)
    probs[rng.random((n, 5)) < 0.25] = 0.0  # zero mass (Assumptions 1 and 2 broken)
    empty = probs.sum(axis=1) == 0.0
    probs[empty, 1] = 1.0
    return probs / probs.sum(axis=1, keepdims=True)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 6), coarse=st.booleans(),
       profile=st.sampled_from(shipped_profiles()), method=st.sampled_from(METHODS),
       use_filter=st.booleans(), kind=st.sampled_from(["q_values", "probs"]),
       delta=st.sampled_from([1e-6, 0.01, 0.1, 1.0, 5.0]), beta=st.sampled_from([0.01, 0.1, 2.0]),
       temperature=st.sampled_from([0.05, 1.0, 7.0]), sample=st.booleans())
def test_decide_equals_its_row_of_decide_batch_exactly(
        seed: int, n: int, coarse: bool, profile: str, method: str, use_filter: bool, kind: str,
        delta: float, beta: float, temperature: float, sample: bool) -> None:
    """decide (one state) is the batched path's row, every field bit for bit, for random scenes
    and agent outputs, every method and shipped profile, with and without the filter."""
    rng = np.random.default_rng(seed)
    scenes = random_scenes(rng, n, max_vehicles=9, coarse=coarse)
    given_outputs = _agent_outputs(rng, n, kind)
    supervisor = Supervisor(profile, method=method, delta=delta, beta=beta, filter=use_filter,
                            temperature=temperature)
    draw = np.random.default_rng(seed) if sample else None
    inputs: dict[str, Any] = {kind: given_outputs}
    batch = supervisor.decide_batch(scenes, rng=draw, **inputs)
    draw = np.random.default_rng(seed) if sample else None  # the same draws, state by state
    for i in range(n):
        one = supervisor.decide(scenes[i], rng=draw, **{kind: given_outputs[i]})
        _assert_same_decision(one, batch[i], f"state {i}")


def test_loaded_terms_follow_a_replaced_profile_and_are_not_copied() -> None:
    supervisor = Supervisor("cautious")
    q = np.array([0.3, 0.1, 0.0, 2.0, -1.0])
    scene = _scene(front_gap_m=30.0)
    supervisor.decide(scene, q_values=q)  # loads cautious's terms
    supervisor.profile = load_profile("efficient")
    decision = supervisor.decide(scene, q_values=q)
    fresh = Supervisor("efficient").decide(scene, q_values=q)
    assert not np.array_equal(Supervisor("cautious").decide(scene, q_values=q).cost, fresh.cost)
    np.testing.assert_array_equal(decision.cost, fresh.cost)
    copy = deepcopy(supervisor)
    assert copy._terms is None
    np.testing.assert_array_equal(copy.decide(scene, q_values=q).probs, fresh.probs)
