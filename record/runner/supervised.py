"""An agent behind the SCPS supervisor: ``act(obs, env) -> (action, Decision)`` is the whole decision.

``scps record`` decides through :meth:`SupervisedPolicy.decide` too, so a user's own loop and the
recorder take the same decision in the same state.

With a profile that has norms with memory (stateful terms), the policy is the stateful wrapper
around the :class:`scps.Supervisor`'s explicit episode state: it keeps the state of the episode
it acts in (:attr:`SupervisedPolicy.state`), starts it afresh at each episode's start and
advances it after every decision.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from record.agents.policy import FunctionAgent, QPolicy, load_agent
from record.logs.metadata import policy_period_s
from record.sim.scenes import scene_from_env
from scps.errors import FieldError, ScpsError
from scps.history import EpisodeState, stack_states
from scps.scene import SceneBatch
from scps.supervisor import NUM_ACTIONS, Decision, Supervisor


def policy_dt_s(env: Any) -> float:
    """Seconds per policy step of a highway-env environment."""
    return policy_period_s(env.unwrapped.config)


def as_agent(agent: Any, *, output: str = "q_values") -> QPolicy | FunctionAgent:
    """An agent from a loaded agent, an SB3 zip path, or a callable ``obs -> q_values | probs``.

    Args:
        agent: a :class:`record.agents.policy.QPolicy` / :class:`record.agents.policy.FunctionAgent`, the
            path of an SB3 zip (:func:`record.agents.policy.load_agent`), or a callable.
        output: what a callable returns, ``q_values`` or ``probs`` (ignored otherwise).

    Raises:
        FieldError: anything else (ModelError for a bad zip).
    """
    if isinstance(agent, QPolicy | FunctionAgent):
        return agent
    if isinstance(agent, str | os.PathLike):
        return load_agent(agent)
    if callable(agent):
        return FunctionAgent(agent, output=output)
    raise FieldError("agent", f"must be an SB3 zip path, a loaded agent or a callable "
                     f"obs -> q_values | probs, got {type(agent).__name__}")


class SupervisedPolicy:
    """An agent whose every action goes through a :class:`scps.Supervisor`.

    Example::

        policy = SupervisedPolicy("ppo.zip", Supervisor("cautious", delta=0.1))
        obs, _ = env.reset(seed=0)
        action, decision = policy.act(obs, env)

    Args:
        agent: see :func:`as_agent`.
        supervisor: the supervisor.
        output: what a callable agent returns (``q_values`` or ``probs``).
        rng: draw actions from the final distribution with this generator (None: arg-max).

    Attributes:
        state: the episode state of the supervisor's stateful terms (None without any, or
            before the first episode). :meth:`act` starts it at each episode's start (the env's
            step counter is 0) and advances it after each decision; a loop that calls
            :meth:`decide` itself calls :meth:`reset` at each episode's start.
    """

    def __init__(self, agent: QPolicy | FunctionAgent | str | os.PathLike[str] |
                 Callable[[np.ndarray], Any], supervisor: Supervisor, *,
                 output: str = "q_values", rng: np.random.Generator | None = None) -> None:
        if not isinstance(supervisor, Supervisor):
            raise FieldError("supervisor", f"must be a scps.Supervisor, got {type(supervisor).__name__}")
        self.agent = as_agent(agent, output=output)
        self.supervisor = supervisor
        self.rng = rng
        self.state: EpisodeState | None = None
        # (env, step) of the last act() and the state it decided in: deciding again in the
        # same step starts from that state, not from the advanced one
        self._last_act: tuple[tuple[int, int], EpisodeState | None] | None = None

    def reset(self, *, dt_s: float) -> None:
        """Start an episode: its state afresh (``dt_s``: the policy period [s]); a no-op for a
        profile without stateful terms."""
        self.state = self.supervisor.initial_state(dt_s=dt_s) \
            if self.supervisor.stateful_names else None
        self._last_act = None

    def decide(self, obs: np.ndarray, scene: SceneBatch, rng: np.random.Generator | None = None,
               *, state: EpisodeState | None = None) -> Decision:
        """The supervised decision for observation ``obs`` in the one-state ``scene``.

        ``rng`` overrides the policy's own generator for this call. ``state`` is an explicit
        episode state for this decision, kept by the caller; without one, the policy's own
        :attr:`state` is used and advanced to ``decision.next_state``.

        Raises:
            ScpsError: the profile has stateful terms and no episode was started
                (:meth:`reset`).
        """
        inputs = {self.agent.output: self.agent(obs)}
        own = state is None and bool(self.supervisor.stateful_names)
        if own and self.state is None:
            raise ScpsError("SupervisedPolicy: the profile has stateful terms "
                             f"({', '.join(self.supervisor.stateful_names)}); call "
                             "reset(dt_s=...) at each episode's start (act(obs, env) does it)")
        decision = self.supervisor.decide(scene, rng=self.rng if rng is None else rng,
                                          state=self.state if own else state, **inputs)
        if own:
            self.state = decision.next_state
        return decision

    def decide_batch(self, obs: np.ndarray, scenes: SceneBatch,
                     rng: np.random.Generator | Sequence[np.random.Generator | None] | None = None,
                     *, state: EpisodeState | None = None) -> Decision:
        """The supervised decisions for B observations in the B states of ``scenes``, in one
        agent call and one :meth:`scps.Supervisor.decide_batch` call; ``decision[i]`` equals
        :meth:`decide` of state i bit for bit.

        Args:
            obs: (B, ...) observations (e.g. a vector environment's).
            scenes: the B states (:func:`scene_batch_from_envs` for a list of live envs).
            rng: None (the policy's own generator, or arg-maxes), one generator drawing the B
                actions in order, or one generator (or None: arg-max) per state, as
                :meth:`decide` with that state's generator would draw.
            state: the B episodes' states (``scps.history.stack_states``), for a profile with
                stateful terms; ``decision.next_state`` holds the B states after the actions.
        """
        obs = np.asarray(obs)
        if len(obs) != len(scenes):
            raise ValueError(f"decide_batch: {len(obs)} observations for {len(scenes)} states")
        outputs = agent_outputs(self.agent, obs)
        chosen = self.rng if rng is None else rng
        if not isinstance(chosen, Sequence):
            return self.decide_outputs(scenes, outputs, chosen, state=state)
        if len(chosen) != len(scenes):
            raise ValueError(f"decide_batch: {len(chosen)} generators for {len(scenes)} states")
        batch = self.decide_outputs(scenes, outputs, None, state=state)
        return stack_decisions(row_decisions(batch, chosen, self.supervisor, scenes, state))

    def decide_outputs(self, scenes: SceneBatch, outputs: np.ndarray,
                       rng: np.random.Generator | None = None, *,
                       state: EpisodeState | None = None) -> Decision:
        """:meth:`scps.Supervisor.decide_batch` of the agent's (B, K) ``outputs`` (its Q-values
        or probabilities) in the B states of ``scenes`` (``state``: their episode states)."""
        if self.agent.output == "probs":
            return self.supervisor.decide_batch(scenes, probs=outputs, rng=rng, state=state)
        return self.supervisor.decide_batch(scenes, q_values=outputs, rng=rng, state=state)

    def act_batch(self, obs: np.ndarray, envs: Sequence[Any]) -> tuple[np.ndarray, Decision]:
        """The supervised actions in B live environments (e.g. ``SyncVectorEnv.envs``), in
        one batched decision; ``obs`` (B, ...) their observations. Each env's LogRecorder, if
        it has one, gets its state's decision."""
        decision = self.decide_batch(obs, scene_batch_from_envs(envs))
        for index, env in enumerate(envs):
            recorder = _find_recorder(env)
            if recorder is not None:
                recorder.observe_decision(decision[index])
        return np.asarray(decision.action, dtype=np.int64), decision

    def act(self, obs: np.ndarray, env: Any) -> tuple[int, Decision]:
        """The supervised action in ``env``'s current state (scene read off the live env).

        If ``env``'s wrapper chain holds a :class:`record.runner.wrappers.LogRecorder`, the decision is
        handed to it, so the next ``env.step(action)`` logs it. With stateful terms, the
        episode state starts afresh when the env's step counter is 0, and deciding twice in the
        same step decides both times from the state of that step.
        """
        self._episode_state(env)
        decision = self.decide(obs, scene_from_env(env))
        recorder = _find_recorder(env)
        if recorder is not None:
            recorder.observe_decision(decision)
        return int(decision.action), decision

    def _episode_state(self, env: Any) -> None:
        """Set :attr:`state` for a decision in ``env``'s current step (stateful profiles)."""
        steps = getattr(env.unwrapped, "steps", None)
        if not self.supervisor.stateful_names or not isinstance(steps, int):
            return
        key = (id(env.unwrapped), steps)
        if self._last_act is not None and self._last_act[0] == key:
            self.state = self._last_act[1]
        elif steps == 0:
            self.reset(dt_s=policy_dt_s(env))
        self._last_act = (key, self.state)


def _find_recorder(env: Any) -> Any:
    """The outermost wrapper with ``observe_decision`` (a LogRecorder), or None."""
    seen = 0
    while env is not None and seen < 64:
        if hasattr(type(env), "observe_decision"):
            return env
        env, seen = getattr(env, "env", None), seen + 1
    return None


def row_decisions(batch: Decision, rngs: Sequence[np.random.Generator | None],
                  supervisor: Supervisor, scenes: SceneBatch,
                  state: EpisodeState | None) -> list[Decision]:
    """Each state of a batch decided with arg-maxes, as :meth:`scps.Supervisor.decide` with
    that state's generator decides it alone: the same fields, the action drawn with ``rngs[i]``
    from the state's final distribution when given (the supervisor's own draw), and with
    stateful terms the next state advanced with the drawn actions (one batched
    :meth:`scps.Supervisor.advance` from ``state``, the rows' stacked states, in ``scenes``)."""
    decisions = [batch[i] for i in range(len(batch))]
    drawn = [d if g is None else dataclasses.replace(d, action=int(g.choice(NUM_ACTIONS, p=d.probs)))
             for d, g in zip(decisions, rngs, strict=True)]
    if state is not None and any(g is not None for g in rngs):
        following = supervisor.advance(state, scenes, np.array([d.action for d in drawn]))
        drawn = [dataclasses.replace(d, next_state=following.take(i))
                 for i, d in enumerate(drawn)]
    return drawn


def stack_decisions(decisions: Sequence[Decision]) -> Decision:
    """B single decisions as one batched :class:`scps.Decision` (the inverse of indexing)."""
    first = decisions[0]
    fields: dict[str, Any] = {}
    for item in dataclasses.fields(first):
        values = [getattr(d, item.name) for d in decisions]
        if item.name in ("state", "next_state"):
            fields[item.name] = None if values[0] is None else stack_states(values)
        elif isinstance(values[0], dict):
            fields[item.name] = {k: np.stack([v[k] for v in values]) for k in values[0]}
        else:
            fields[item.name] = np.stack([np.asarray(v) for v in values])
    fields["action"] = fields["action"].astype(np.int64)
    return Decision(**fields)


def scene_batch_from_envs(envs: Sequence[Any]) -> SceneBatch:
    """The current states of B live highway-env environments as one B-state scene."""
    from record.sim.scenes import check_scene_env, live_scene_columns, scenes_from_columns

    columns = []
    for env in envs:
        check_scene_env(env)
        columns.append(live_scene_columns(env))
    return scenes_from_columns({name: np.concatenate([c[name] for c in columns])
                                for name in columns[0]})


def agent_outputs(agent: Any, obs: np.ndarray) -> np.ndarray:
    """(n, K) outputs of ``agent`` for n observations: one forward pass of a
    :class:`record.agents.policy.QPolicy` (whose rows equal its one-row passes bit for bit: its
    layers sum each row in a fixed order), one call per observation, in order, of any other
    agent (a user's function takes one observation)."""
    if isinstance(agent, QPolicy):
        return np.asarray(agent(obs), dtype=np.float64).reshape(len(obs), agent.n_actions)
    return np.stack([np.asarray(agent(row), dtype=np.float64) for row in obs])
