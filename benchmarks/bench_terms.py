"""Benchmark: costing with one custom term, stateless or stateful, against the built-ins only.

Random highway-like scenes (20 vehicles, 4 lanes) are costed under the shipped cautious profile
(built-in terms only) and, interleaved, best of ``--repeat``:

* ``custom``: the worked example ``scps/examples/keep_right.toml`` (the built-ins plus the
  stateless ``KeepRightNorm``, three extra lane searches per batch), re-costed with
  ``scps.costs.evaluate``;
* one arm per stateful example (``scps/examples/stateful.toml``): the cautious profile plus that
  one norm with memory, costed as the online batched path does it, N rows each its own episode:
  the costs given the rows' states (``scps.costs.evaluate_terms``) *and* the state update after
  the executed actions (``scps.history.advance``);
* ``history``: offline re-costing of the same N scenes as a logged history (episodes of
  ``--episode-steps`` steps) under the cautious profile plus the sustained-tailgating norm
  (``scps.history.evaluate_history``: the stateful term runs position by position).

Prints scenes/s per arm and its ratio to the built-ins only (the goal is >= 50 % for one
custom term, stateless or stateful). Asserts that each arm evaluated what it claims: the
built-ins arm no custom norm, every other arm its own norm with some violations (the stateful
arms from states warmed up over a few steps), and the same built-in values in every arm.

Run from the repository root::

    python benchmarks/bench_terms.py [--scenes 100000] [--repeat 5]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Callable
from importlib import resources
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from costs_reference import realistic_scenes  # noqa: E402
from timing import best_times_interleaved  # noqa: E402  (benchmarks/timing.py)

from scps.costs import NORM_NAMES, evaluate, evaluate_terms, profile_terms  # noqa: E402
from scps.history import EpisodeState, advance, evaluate_history, initial_state  # noqa: E402
from scps.profiles import Profile, load_profile  # noqa: E402
from scps.scene import SceneBatch  # noqa: E402

EXAMPLES = Path(str(resources.files("scps.examples")))
#: stateful arm -> its norm in scps/examples/stateful.toml, and params that make it fire here
STATEFUL_ARMS: dict[str, tuple[str, dict[str, float]]] = {
    "cooldown": ("LaneChangeCooldownNorm", {}),
    "tailgating": ("SustainedTailgatingNorm", {"max_s": 1.0}),
    "return_right": ("ReturnRightNorm", {"return_s": 0.5}),
}
WARMUP_STEPS = 4


def with_one(base: Profile, source: Profile, name: str, params: dict[str, float]) -> Profile:
    """``base`` plus the custom norm ``name`` of ``source`` (its params updated)."""
    term = next(t for t in source.custom_norms if t.name == name)
    term = dataclasses.replace(term, params={**term.params, **params})
    return dataclasses.replace(base, custom_norms=(term,))


def warm_state(profile: Profile, scenes: SceneBatch, rng: np.random.Generator) -> EpisodeState:
    """The rows' state after WARMUP_STEPS steps of random actions in shuffled scenes."""
    terms = profile_terms(profile)
    state = initial_state(terms, len(scenes), 1.0)
    for _ in range(WARMUP_STEPS):
        shuffled = scenes.take(rng.permutation(len(scenes)))
        costs = evaluate_terms(shuffled, profile, terms, state)
        state = advance(terms, state, shuffled, costs, rng.integers(0, 5, len(scenes)))
    return state


def online_step(profile: Profile, scenes: SceneBatch, state: EpisodeState,
                actions: np.ndarray) -> Callable[[], object]:
    """One batched online step: costs given the state, then the state update."""
    terms = profile_terms(profile)

    def step() -> EpisodeState:
        costs = evaluate_terms(scenes, profile, terms, state)
        return advance(terms, state, scenes, costs, actions)

    return step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=100_000, help="scenes per costing")
    parser.add_argument("--repeat", type=int, default=5, help="best of this many runs")
    parser.add_argument("--episode-steps", type=int, default=40,
                        help="steps per episode of the history arm")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    rng = np.random.default_rng(args.seed)
    scenes = realistic_scenes(rng, args.scenes, vehicles=20, lanes=4)
    actions = rng.integers(0, 5, len(scenes))
    builtin = load_profile("cautious")
    custom = load_profile(EXAMPLES / "keep_right.toml")
    examples = load_profile(EXAMPLES / "stateful.toml")
    plain, extra = evaluate(scenes, builtin), evaluate(scenes, custom)
    assert list(plain.norms) == list(NORM_NAMES), "built-ins arm: built-in norms only"
    assert list(extra.norms) == [*NORM_NAMES, "KeepRightNorm"], "custom arm: KeepRightNorm"
    assert 0 < extra.norms["KeepRightNorm"].mean() < 1, "custom arm: the term really ran"
    for name in NORM_NAMES[:-1]:  # LaneKeepingNorm differs: the example sets no lane preference
        assert np.array_equal(plain.norms[name], extra.norms[name])
    arms: dict[str, Callable[[], object]] = {
        "builtin": lambda: evaluate(scenes, builtin), "custom": lambda: evaluate(scenes, custom)}
    for arm, (name, params) in STATEFUL_ARMS.items():
        profile = with_one(builtin, examples, name, params)
        state = warm_state(profile, scenes, np.random.default_rng(args.seed + 1))
        costs = evaluate_terms(scenes, profile, profile_terms(profile), state)
        assert list(costs.norms) == [*NORM_NAMES, name], f"{arm} arm: {name}"
        assert 0 < costs.norms[name].mean() < 1, f"{arm} arm: {name} really ran, from a state"
        for builtin_name in NORM_NAMES:
            assert np.array_equal(plain.norms[builtin_name], costs.norms[builtin_name])
        arms[arm] = online_step(profile, scenes, state, actions)
    history_profile = with_one(builtin, examples, "SustainedTailgatingNorm", {})
    history_terms = profile_terms(history_profile)
    starts = np.arange(len(scenes)) % args.episode_steps == 0
    logged = evaluate_history(scenes, history_profile, history_terms, starts=starts,
                              actions=actions, dt_s=1.0)
    assert logged.states["SustainedTailgatingNorm.tailgating_s"].max() > 0, "history: streaks"
    arms["history"] = lambda: evaluate_history(scenes, history_profile, history_terms,
                                               starts=starts, actions=actions, dt_s=1.0)

    times = best_times_interleaved(arms, args.repeat)
    rates = {arm: len(scenes) / seconds for arm, seconds in times.items()}
    labels = {"builtin": "built-ins only", "custom": "+ KeepRightNorm (stateless)",
              **{arm: f"+ {name} (stateful, cost + update)"
                 for arm, (name, _) in STATEFUL_ARMS.items()},
              "history": f"+ SustainedTailgatingNorm, history of {args.episode_steps}-step "
                         "episodes"}
    print(f"{len(scenes):,} scenes, best of {args.repeat}")
    for arm, rate in rates.items():
        print(f"{labels[arm]:<58} {rate:12,.0f} scenes/s ({times[arm]:.3f} s)")
    for arm in rates:
        if arm != "builtin":
            print(f"RATIO {arm} / built-ins: {rates[arm] / rates['builtin']:.0%} (goal >= 50 %)")


if __name__ == "__main__":
    main()
