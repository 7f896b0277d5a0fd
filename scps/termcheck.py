"""Run every term of a profile on built-in test scenes and report what is wrong, term by term.

``scps profiles check FILE`` uses this: after the profile parses (and its custom terms import),
each term is called on three fixed batches -- hand-built corner cases (an empty road, a one-lane
road, the ego on the edge lanes, mid lane change, stopped, overlapping a neighbour), 256 seeded
random scenes, and an empty batch (N = 0) -- and every exception, wrong shape or dtype, NaN,
infinite or negative value becomes one line naming the term and the file. A term that writes
into the shared context fails there too (its arrays are read-only), and so does a weight x
value that overflows the profile's weighted sum.

A stateful term (:class:`scps.terms.StatefulTerm`) is also run along generated histories: the
random scenes cut into episodes of 1, 2, 13 and 240 steps (episode starts, a long episode) with
seeded random executed actions, at two policy periods. Besides every output and state being
checked on every call, the histories must come out the same run twice (deterministic), with all
episodes in one batch as with each episode alone (rows never mix), and decided one step at a time
over the long episode's first 40 steps, its state saved through ``np.savez`` and restored
half-way and a fresh episode started in between (serialisable; a reset starts from the initial
state).
"""

from __future__ import annotations

import io

import numpy as np

from scps.costs import action_context, evaluate_terms, profile_terms
from scps.history import EpisodeState, advance, evaluate_history, initial_state
from scps.profiles import Profile
from scps.scene import SceneBatch, make_scene, stack_scenes
from scps.terms import CostTerm, CostTermError

#: seeded random scenes in the "random" batch
RANDOM_SCENES = 256
#: episode lengths of the generated histories (they sum to RANDOM_SCENES)
HISTORY_LENGTHS: tuple[int, ...] = (1, 2, 13, 240)
#: policy periods [s] the histories run at
HISTORY_PERIODS_S: tuple[float, ...] = (1.0, 0.2)
#: decisions of the long episode stepped one at a time (save, restore and reset half-way)
RESUME_STEPS = 40


def _corner_scenes() -> SceneBatch:
    """Hand-built corner cases, stacked (ego = slot 0, lane width 4 m, L = 5 m)."""
    return stack_scenes([
        make_scene([0.0], [4.0], [25.0]),                                  # alone on the road
        make_scene([0.0, 20.0], [0.0, 0.0], [25.0, 20.0], lanes_count=1),  # one lane, a leader
        make_scene([0.0, 8.0, -8.0], [0.0, 4.0, 0.0], [30.0, 10.0, 35.0]),  # leftmost lane
        make_scene([0.0, 3.0, 12.0], [12.0, 12.0, 8.0], [20.0, 20.0, 15.0]),  # rightmost, overlap
        make_scene([0.0, 10.0], [6.0, 4.0], [22.5, 22.0], lane=[1, 1],
                   target_lane=[2, 1]),                                    # mid lane change
        make_scene([0.0, 30.0, -30.0], [4.0, 4.0, 8.0], [0.0, 0.0, 0.0]),  # stopped traffic
    ])


def _random_scenes(n: int, seed: int = 0) -> SceneBatch:
    """``n`` seeded random scenes: 1-5 lanes, 1-12 vehicles within +-60 m of the ego."""
    rng = np.random.default_rng(seed)
    scenes = []
    for _ in range(n):
        lanes = int(rng.integers(1, 6))
        count = int(rng.integers(1, 13))
        x = np.concatenate([[0.0], rng.uniform(-60.0, 60.0, count - 1)])
        y = rng.integers(0, lanes, count) * 4.0 + rng.choice([0.0, 0.0, 0.0, 1.5, -1.5], count)
        y = np.clip(y, 0.0, 4.0 * (lanes - 1))
        vx = rng.uniform(15.0, 35.0, count)
        scenes.append(make_scene(x, y, vx, lanes_count=lanes))
    return stack_scenes(scenes)


def check_batches() -> dict[str, SceneBatch]:
    """The built-in test batches by name (deterministic)."""
    corners = _corner_scenes()
    return {"corner cases": corners, "random scenes": _random_scenes(RANDOM_SCENES),
            "an empty batch": corners[0:0]}


def _problem(term: CostTerm, batch: str, scenes: SceneBatch, profile: Profile) -> str | None:
    """The term's first problem on ``scenes`` as one line, or None."""
    try:
        term(scenes, action_context(scenes, profile))
    except CostTermError as err:
        return f"{err} (on the built-in {batch}, N = {len(scenes)})"
    return None


def _starts(lengths: tuple[int, ...]) -> np.ndarray:
    starts = np.zeros(sum(lengths), dtype=bool)
    starts[np.cumsum([0, *lengths[:-1]])] = True
    return starts


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and a.tobytes() == b.tobytes()


def _history_problem(term: CostTerm, profile: Profile) -> str | None:
    """The stateful ``term``'s first problem along the generated histories, or None."""
    scenes = _random_scenes(RANDOM_SCENES)
    actions = np.random.default_rng(1).integers(0, 5, len(scenes))
    starts = _starts(HISTORY_LENGTHS)
    offsets = np.cumsum([0, *HISTORY_LENGTHS])
    terms = (term,)
    try:
        initial_state(terms, 0, 1.0)
        for dt_s in HISTORY_PERIODS_S:
            run = evaluate_history(scenes, profile, terms, starts=starts, actions=actions,
                                   dt_s=dt_s)
            values = run.costs.norms.get(term.name, run.costs.constraints.get(term.name))
            assert values is not None
            again = evaluate_history(scenes, profile, terms, starts=starts, actions=actions,
                                     dt_s=dt_s)
            if not _same(values, {**again.costs.norms, **again.costs.constraints}[term.name]):
                return f"{term.label()}: not deterministic: the same history gave other values"
            for lo, hi in zip(offsets[:-1], offsets[1:], strict=True):
                rows = np.arange(lo, hi)
                alone = evaluate_history(scenes.take(rows), profile, terms,
                                         starts=starts[rows], actions=actions[rows], dt_s=dt_s)
                if not _same(values[rows], {**alone.costs.norms,
                                            **alone.costs.constraints}[term.name]):
                    return (f"{term.label()}: rows mix: episode {lo}..{hi - 1} alone gives other "
                            "values than in a batch with the other episodes (each row must "
                            "depend on its own state and scene only)")
            if dt_s == HISTORY_PERIODS_S[0]:
                problem = _resume_problem(term, profile, scenes, actions, values, dt_s,
                                          int(offsets[-2]))
                if problem:
                    return problem
    except CostTermError as err:
        return f"{err} (on the built-in generated histories)"
    return None


def _resume_problem(term: CostTerm, profile: Profile, scenes: SceneBatch, actions: np.ndarray,
                    values: np.ndarray, dt_s: float, first: int) -> str | None:
    """Step through the first RESUME_STEPS steps of the long episode (rows ``first``..) from
    its initial state, one decision at a time, saving and restoring the state half-way and
    resetting another episode on the same rows meanwhile; the values must equal the history's
    ``values``."""
    terms = (term,)
    state = initial_state(terms, 1, dt_s)
    last = min(len(scenes), first + RESUME_STEPS)
    middle = (first + last) // 2
    for row in range(first, last):
        if row == middle:
            buffer = io.BytesIO()
            np.savez(buffer, **state.to_arrays())  # type: ignore[arg-type]
            buffer.seek(0)
            with np.load(buffer) as stored:
                state = EpisodeState.from_arrays(dict(stored))
            other = initial_state(terms, 1, dt_s)  # a reset: another episode on the same row
            for step in range(3):
                scene = scenes[step]
                other = advance(terms, other, scene, evaluate_terms(scene, profile, terms, other),
                                actions[step])
        scene = scenes[row]
        costs = evaluate_terms(scene, profile, terms, state)
        value = {**costs.norms, **costs.constraints}[term.name]
        if not _same(value[0], values[row]):
            return (f"{term.label()}: stepping the long episode one decision at a time (its state "
                    f"saved and restored at step {middle - first}) gives other values than the "
                    f"whole history at step {row - first}")
        state = advance(terms, state, scene, costs, actions[row : row + 1])
    return None


def check_profile_terms(profile: Profile) -> tuple[list[CostTerm], list[str]]:
    """Call every active term of ``profile`` on :func:`check_batches` (stateful terms also
    along the generated histories).

    Args:
        profile: a trusted profile (custom terms are imported and run).

    Returns:
        (the terms, one line per failing term: its first problem, naming term and file).

    Raises:
        CostTermError: a custom term cannot be imported.
    """
    terms = profile_terms(profile)
    batches = check_batches()
    problems = []
    for term in terms:
        if term.stateful is not None:
            problem = _stateful_problem(term, batches, profile) or _history_problem(term, profile)
            if problem:
                problems.append(problem)
            continue
        for batch, scenes in batches.items():
            problem = _problem(term, batch, scenes, profile)
            if problem:
                problems.append(problem)
                break
    if not problems:  # each term works alone: now their weighted sums (overflow)
        for batch, scenes in batches.items():
            try:
                evaluate_terms(scenes, profile, terms, initial_state(terms, len(scenes), 1.0))
            except CostTermError as err:
                problems.append(f"{err} (on the built-in {batch}, N = {len(scenes)})")
                break
    return list(terms), problems


def _stateful_problem(term: CostTerm, batches: dict[str, SceneBatch],
                      profile: Profile) -> str | None:
    """A stateful term's first problem on the fixed batches, each row at its episode's start."""
    for batch, scenes in batches.items():
        try:
            terms = (term,)
            state = initial_state(terms, len(scenes), 1.0)
            costs = evaluate_terms(scenes, profile, terms, state)
            advance(terms, state, scenes, costs, np.arange(len(scenes)) % 5)
        except CostTermError as err:
            return f"{err} (on the built-in {batch}, N = {len(scenes)})"
    return None
