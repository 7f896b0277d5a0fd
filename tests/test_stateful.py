"""Norms with memory: the three worked examples on hand-computed histories, the stateful term
interface (state in and out of the Supervisor, errors, serialisation) and offline re-runs that
equal the online decisions bit for bit."""

from __future__ import annotations

import dataclasses
import io
import re
import textwrap
from importlib import resources
from pathlib import Path

import numpy as np
import pytest
from costs_reference import random_scenes

from scps.costs import FASTER, IDLE, LANE_LEFT, LANE_RIGHT, SLOWER, evaluate_terms, profile_terms
from scps.errors import ScpsError
from scps.history import EpisodeState, evaluate_history, stack_states
from scps.profiles import Profile, load_profile
from scps.scene import SceneBatch, make_scene, stack_scenes
from scps.supervisor import Supervisor
from scps.termcheck import check_profile_terms
from scps.terms import CostTermError, CustomTerm

EXAMPLES = Path(str(resources.files("scps.examples")))
STATEFUL = load_profile(EXAMPLES / "stateful.toml")
CAUTIOUS = load_profile("cautious")


def with_term(name: str, spec: str, **params: object) -> Profile:
    """The cautious profile with one custom norm."""
    return dataclasses.replace(CAUTIOUS, custom_norms=(CustomTerm(name, spec, params=params),))


def run(profile: Profile, scenes: list[SceneBatch], actions: list[int], dt_s: float = 1.0
        ) -> tuple[np.ndarray, list[EpisodeState]]:
    """One episode decided step by step through Supervisor.decide with the given executed
    actions: (T, 5) values of the profile's only custom norm and the states decided in."""
    supervisor = Supervisor(profile)
    name = profile.custom_norms[0].name
    state = supervisor.initial_state(dt_s=dt_s)
    values, states = [], []
    for scene, action in zip(scenes, actions, strict=True):
        decision = supervisor.decide(scene, q_values=np.zeros(5), state=state)
        values.append(decision.norms[name])
        assert decision.state is not None
        states.append(decision.state)
        state = supervisor.advance(state, scene, action)
    return np.array(values), states


def offline(profile: Profile, scenes: list[SceneBatch], actions: list[int],
            dt_s: float = 1.0) -> np.ndarray:
    """The same episode re-run by evaluate_history: the custom norm's (T, 5) values."""
    starts = np.zeros(len(scenes), dtype=bool)
    starts[0] = True
    history = evaluate_history(stack_scenes(scenes), profile, profile_terms(profile),
                               starts=starts, actions=np.array(actions), dt_s=dt_s)
    return history.costs.norms[profile.custom_norms[0].name]


# ---------------------------------------------------------------------------- cooldown
COOLDOWN = with_term("Cooldown", "scps.examples.lane_change_cooldown:lane_change_cooldown",
                     cooldown_s=2.0)
#: ego alone in lane 1 of three: both lane changes possible
ALONE = make_scene([0.0], [4.0], [25.0], lanes_count=3)


def test_cooldown_hand_computed() -> None:
    # t=0 change left; t=1 (1 s later) a change violates; t=2 (2 s, not < 2) does not; the
    # change at t=2 restarts the clock: t=3 violates again, t=4 IDLE, t=5 (3 s) free
    actions = [LANE_LEFT, IDLE, LANE_RIGHT, IDLE, IDLE, IDLE]
    values, states = run(COOLDOWN, [ALONE] * 6, actions)
    since = [s.terms["Cooldown"]["since_change_s"][0] for s in states]
    assert since == [np.inf, 1.0, 2.0, 1.0, 2.0, 3.0]
    lane_changes = np.array([1, 0, 1, 0, 0], dtype=float)
    expected = np.array([0, 1, 0, 1, 0, 0])[:, None] * lane_changes
    np.testing.assert_array_equal(values, expected)
    np.testing.assert_array_equal(offline(COOLDOWN, [ALONE] * 6, actions), expected)


def test_cooldown_at_half_second_steps() -> None:
    # dt = 0.5 s: after a change, three decisions (0.5, 1.0, 1.5 s) are within 2 s
    values, _ = run(COOLDOWN, [ALONE] * 6, [LANE_RIGHT, IDLE, IDLE, IDLE, IDLE, IDLE], dt_s=0.5)
    np.testing.assert_array_equal(values[:, LANE_LEFT], [0, 1, 1, 1, 0, 0])
    assert not values[:, [IDLE, FASTER, SLOWER]].any()


def test_cooldown_edge_lane_change_is_no_change() -> None:
    # on the leftmost lane LANE_LEFT is a no-op (costed like IDLE): it neither violates nor
    # restarts the clock
    left = make_scene([0.0], [0.0], [25.0])
    values, states = run(COOLDOWN, [left] * 3, [LANE_RIGHT, LANE_LEFT, LANE_RIGHT])
    np.testing.assert_array_equal(values[1], [0, 0, 1, 0, 0])
    assert [s.terms["Cooldown"]["since_change_s"][0] for s in states] == [np.inf, 1.0, 2.0]


# ---------------------------------------------------------------------------- tailgating
TAILGATING = with_term("Sustained", "scps.examples.sustained_tailgating:sustained_tailgating",
                       following_distance_m=15.0, max_s=3.0)
#: a leader 15 m ahead in the ego's lane: gap 10 m < 15 m
CLOSE = make_scene([0.0, 15.0], [4.0, 4.0], [25.0, 25.0])


def test_sustained_tailgating_hand_computed() -> None:
    # 3 s of tailgating are allowed, the 4th second is not; SLOWER never tailgates (it
    # mitigates) and restarts the streak; lane changes are not tailgating
    actions = [IDLE, FASTER, IDLE, IDLE, SLOWER, IDLE, IDLE, IDLE, IDLE]
    values, states = run(TAILGATING, [CLOSE] * 9, actions)
    streak = [s.terms["Sustained"]["tailgating_s"][0] for s in states]
    assert streak == [0, 1, 2, 3, 4, 0, 1, 2, 3]
    keep = np.array([0, 1, 0, 1, 0], dtype=float)  # IDLE and FASTER keep tailgating
    expected = np.array([0, 0, 0, 1, 1, 0, 0, 0, 1])[:, None] * keep
    np.testing.assert_array_equal(values, expected)
    np.testing.assert_array_equal(offline(TAILGATING, [CLOSE] * 9, actions), expected)


def test_sustained_tailgating_breaks_when_the_gap_opens() -> None:
    far = make_scene([0.0, 40.0], [4.0, 4.0], [25.0, 25.0])
    scenes = [CLOSE, CLOSE, far, CLOSE, CLOSE, CLOSE, CLOSE]
    _, states = run(TAILGATING, scenes, [IDLE] * 7)
    assert [s.terms["Sustained"]["tailgating_s"][0] for s in states] == [0, 1, 2, 0, 1, 2, 3]


def test_sustained_tailgating_limit_between_steps() -> None:
    # max_s = 2.5 at 1 s steps: the third tailgating second (streak 2 + 1 > 2.5) violates
    profile = with_term("Sustained", "scps.examples.sustained_tailgating:sustained_tailgating",
                        max_s=2.5)
    values, _ = run(profile, [CLOSE] * 4, [IDLE] * 4)
    np.testing.assert_array_equal(values[:, IDLE], [0, 0, 1, 1])


# ---------------------------------------------------------------------------- return right
RETURN = with_term("Return", "scps.examples.return_right:return_right", return_s=2.0,
                   overtake_window_m=60.0)
#: three lanes, ego in the middle one at 25 m/s, a 20 m/s car 20 m ahead in the right lane:
#: overtaking
PASSING = make_scene([0.0, 20.0], [4.0, 8.0], [25.0, 20.0], lanes_count=3)
#: the same car now 20 m behind: the overtake is over
PASSED = make_scene([0.0, -20.0], [4.0, 8.0], [25.0, 20.0], lanes_count=3)


def test_return_right_hand_computed() -> None:
    # overtaking at t=0, 1; passed from t=2 (1 s after the last overtaking decision); staying
    # left at t=3 would leave the ego left 3 s after it: violates; LANE_RIGHT never does; after
    # moving right (t=3) nothing is pending
    scenes = [PASSING, PASSING, PASSED, PASSED, PASSED]
    actions = [IDLE, IDLE, IDLE, LANE_RIGHT, LANE_LEFT]
    values, states = run(RETURN, scenes, actions)
    since = [s.terms["Return"]["since_overtake_s"][0] for s in states]
    assert since == [np.inf, 1.0, 1.0, 2.0, np.inf]
    stays_left = np.array([1, 1, 0, 1, 1], dtype=float)
    expected = np.array([0, 0, 0, 1, 0])[:, None] * stays_left
    np.testing.assert_array_equal(values, expected)
    np.testing.assert_array_equal(offline(RETURN, scenes, actions), expected)


def test_return_right_needs_an_overtake() -> None:
    # left of the rightmost lane without passing anyone: no overtake, no cost (that is the
    # stateless KeepRightNorm's business)
    values, states = run(RETURN, [ALONE] * 15, [IDLE] * 15)
    assert not values.any()
    assert all(s.terms["Return"]["since_overtake_s"][0] == np.inf for s in states)


def test_return_right_from_the_far_left_lane() -> None:
    # four lanes, ego in lane 1 after passing a car in lane 2: heading right (LANE_RIGHT to
    # lane 2) is compliant although lane 2 is not the rightmost (lane 3); IDLE is late at t=2
    passing = make_scene([0.0, 20.0], [4.0, 8.0], [25.0, 20.0], lanes_count=4)
    passed = make_scene([0.0, -20.0], [4.0, 8.0], [25.0, 20.0], lanes_count=4)
    values, _ = run(RETURN, [passing, passed, passed], [IDLE, IDLE, IDLE])
    np.testing.assert_array_equal(values[2], [1, 1, 0, 1, 1])
    assert not values[:2].any()


# ---------------------------------------------------------------------------- interface
def test_online_equals_offline_on_random_episodes() -> None:
    rng = np.random.default_rng(3)
    scenes = random_scenes(rng, 60)
    lengths = [1, 7, 22, 30]
    actions = rng.integers(0, 5, 60)
    starts = np.zeros(60, dtype=bool)
    starts[np.cumsum([0, *lengths[:-1]])] = True
    terms = profile_terms(STATEFUL)
    history = evaluate_history(scenes, STATEFUL, terms, starts=starts, actions=actions, dt_s=1.0)
    supervisor = Supervisor(STATEFUL)
    state = supervisor.initial_state(dt_s=1.0)
    for row in range(60):
        if starts[row]:
            state = supervisor.initial_state(dt_s=1.0)
        decision = supervisor.decide(scenes[row], q_values=rng.normal(size=5), state=state)
        assert decision.state is not None
        for name in supervisor.stateful_names:
            assert decision.norms[name].tobytes() == history.costs.norms[name][row].tobytes()
        assert decision.cost.tobytes() == history.costs.cost[row].tobytes()
        for key, value in decision.state.columns().items():
            assert value.tobytes() == history.states[key][row : row + 1].tobytes()
        state = supervisor.advance(state, scenes[row], actions[row])


def test_decide_batch_rows_are_their_own_episodes() -> None:
    rng = np.random.default_rng(5)
    scenes = random_scenes(rng, 12)
    supervisor = Supervisor(STATEFUL)
    q = rng.normal(size=(12, 5))
    batch_state = supervisor.initial_state(12, dt_s=1.0)
    singles = [supervisor.initial_state(dt_s=1.0) for _ in range(12)]
    for _ in range(4):
        batch = supervisor.decide_batch(scenes, q_values=q, state=batch_state)
        for i in range(12):
            one = supervisor.decide(scenes[i], q_values=q[i], state=singles[i])
            assert one.action == batch[i].action
            assert one.cost.tobytes() == batch.cost[i].tobytes()
            assert one.next_state is not None and batch.next_state is not None
            assert one.next_state.equals(batch.next_state.take(i))
            singles[i] = one.next_state
        assert batch.next_state is not None
        batch_state = batch.next_state
    assert stack_states(singles).equals(batch_state)


def test_state_round_trips_through_npz() -> None:
    supervisor = Supervisor(STATEFUL)
    state = supervisor.initial_state(3, dt_s=0.5)
    scenes = random_scenes(np.random.default_rng(0), 3)
    state = supervisor.advance(state, scenes, [0, 2, 1])
    buffer = io.BytesIO()
    np.savez(buffer, **state.to_arrays())  # type: ignore[arg-type]
    buffer.seek(0)
    with np.load(buffer) as stored:
        back = EpisodeState.from_arrays(dict(stored))
    assert back.equals(state) and back.dt_s == 0.5 and back.rows == 3
    reset = state.replace_rows([1], supervisor.initial_state(dt_s=0.5))
    assert reset.take(1).equals(supervisor.initial_state(dt_s=0.5))
    assert reset.take([0, 2]).equals(state.take([0, 2]))


def test_a_stateful_profile_needs_a_state() -> None:
    supervisor = Supervisor(STATEFUL)
    with pytest.raises(ValueError, match="stateful terms.*initial_state"):
        supervisor.decide(ALONE, q_values=np.zeros(5))
    with pytest.raises(ValueError, match="2 rows for 1 states"):
        supervisor.decide(ALONE, q_values=np.zeros(5), state=supervisor.initial_state(2, dt_s=1))
    with pytest.raises(ValueError, match="dt_s"):
        supervisor.initial_state(dt_s=0.0)
    with pytest.raises(CostTermError, match="needs each row's episode state"):
        evaluate_terms(ALONE, STATEFUL, profile_terms(STATEFUL))


def test_stateless_profiles_are_unchanged() -> None:
    supervisor = Supervisor(CAUTIOUS)
    assert supervisor.stateful_names == ()
    plain = supervisor.decide(CLOSE, q_values=np.arange(5.0))
    assert plain.state is None and plain.next_state is None
    given = supervisor.decide(CLOSE, q_values=np.arange(5.0),
                              state=supervisor.initial_state(dt_s=1.0))
    assert given.probs.tobytes() == plain.probs.tobytes()


BAD = """
import numpy as np
from scps.terms import StatefulTerm

def init(n, **p):
    return {"t": np.zeros(n)}

def cost(state, scene, ctx, dt_s, **p):
    return np.zeros((len(scene), 5))

def grows(state, scene, ctx, action, dt_s, **p):
    return {"t": np.zeros(len(scene) + 1)}

def mutates(state, scene, ctx, action, dt_s, **p):
    state["t"] += dt_s
    return state

SEEN = []

def leaky_cost(state, scene, ctx, dt_s, **p):
    SEEN.append(len(scene))
    return np.zeros((len(scene), 5)) + (state["t"].sum() > 3)

def nan_update(state, scene, ctx, action, dt_s, **p):
    return {"t": state["t"] * np.nan}

def renames(state, scene, ctx, action, dt_s, **p):
    return {"u": state["t"]}

grows_term = StatefulTerm(init, cost, grows)
mutates_term = StatefulTerm(init, cost, mutates)
leaky_term = StatefulTerm(init, leaky_cost, lambda s, sc, c, a, dt, **p: {"t": s["t"] + dt})
nan_term = StatefulTerm(init, cost, nan_update)
renames_term = StatefulTerm(init, cost, renames)
empty_term = StatefulTerm(lambda n, **p: {}, cost, renames)
listed_term = StatefulTerm(lambda n, **p: {"t": [0.0] * n}, cost, renames)

class AsClass:
    initial = staticmethod(init)
    cost = staticmethod(cost)
    @staticmethod
    def update(state, scene, ctx, action, dt_s, **p):
        return {"t": state["t"] + dt_s}
"""


@pytest.mark.parametrize(("name", "message"), [
    ("grows_term", r"update\(\) returned state 't' of shape \(7,\), expected \(6, \.\.\.\).*"
                   r"corner cases"),
    ("mutates_term", r"update\(\) raised ValueError: .*read-only"),
    ("nan_term", r"update\(\) returned NaN in state 't'"),
    ("renames_term", r"update\(\) returned a state named \['u'\], expected the names \['t'\]"),
    ("leaky_term", r"rows mix"),
    ("empty_term", r"initial\(\) returned an empty state"),
    ("listed_term", r"initial\(\) returned state 't' of type list, expected a numpy array"),
])
def test_profiles_check_reports_a_bad_stateful_term(tmp_path: Path, name: str,
                                                    message: str) -> None:
    module = f"bad_stateful_{name}"
    (tmp_path / f"{module}.py").write_text(textwrap.dedent(BAD))
    profile = with_term("Bad", f"{module}:{name}")
    profile = dataclasses.replace(profile, custom_norms=(dataclasses.replace(
        profile.custom_norms[0], code_dir=str(tmp_path)),))
    _, problems = check_profile_terms(profile)
    assert len(problems) == 1
    assert "norm 'Bad'" in problems[0]
    assert re.search(message, problems[0]), problems[0]


def test_profiles_check_passes_a_class(tmp_path: Path) -> None:
    (tmp_path / "good_stateful.py").write_text(textwrap.dedent(BAD))
    term = CustomTerm("AsClass", "good_stateful:AsClass", code_dir=str(tmp_path))
    profile = dataclasses.replace(CAUTIOUS, custom_norms=(term,))
    terms, problems = check_profile_terms(profile)
    assert problems == [] and terms[-1].stateful is not None


def test_offline_rerun_needs_whole_episodes_and_the_period() -> None:
    from record.sim.scenes import history, recost

    columns = {"step": np.array([0, 1, 3]), "action": np.array([1, 1, 1])}
    with pytest.raises(ScpsError, match="whole episodes in logged order; row 2 is step 3"):
        history(columns, STATEFUL, 1.0)
    with pytest.raises(ScpsError, match="needs the log's policy period"):
        recost(columns, STATEFUL)
    with pytest.raises(ScpsError, match="must begin with an episode start"):
        evaluate_history(stack_scenes([ALONE, ALONE]), STATEFUL, profile_terms(STATEFUL),
                         starts=np.array([False, True]), actions=np.array([1, 1]), dt_s=1.0)


def test_profiles_check_command_on_the_examples(capsys: pytest.CaptureFixture[str]) -> None:
    from scps.cli import main

    assert main(["profiles", "check", str(EXAMPLES / "stateful.toml")]) == 0
    out = capsys.readouterr().out
    for name in ("LaneChangeCooldownNorm", "SustainedTailgatingNorm", "ReturnRightNorm"):
        assert f"custom norm (stateful): {name} = scps.examples." in out
