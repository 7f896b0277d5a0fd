"""An agent behind the SCPS supervisor: ``act(obs, env) -> (action, Decision)`` is the whole decision.

``scps record`` decides through :meth:`SupervisedPolicy.decide` too, so a user's own loop and the
recorder take the same decision in the same state.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import numpy as np

from record.agents.policy import FunctionAgent, QPolicy, load_agent
from record.sim.scenes import scene_from_env
from scps.scene import SceneBatch
from scps.supervisor import Decision, Supervisor


def as_agent(agent: Any, *, output: str = "q_values") -> QPolicy | FunctionAgent:
    """An agent from a loaded agent, an SB3 zip path, or a callable ``obs -> q_values | probs``.

    Args:
        agent: a :class:`record.agents.policy.QPolicy` / :class:`record.agents.policy.FunctionAgent`, the
            path of an SB3 zip (:func:`record.agents.policy.load_agent`), or a callable.
        output: what a callable returns, ``q_values`` or ``probs`` (ignored otherwise).

    Raises:
        ValueError: anything else (ModelError for a bad zip).
    """
    if isinstance(agent, QPolicy | FunctionAgent):
        return agent
    if isinstance(agent, str | os.PathLike):
        return load_agent(agent)
    if callable(agent):
        return FunctionAgent(agent, output=output)
    raise ValueError(f"agent must be an SB3 zip path, a loaded agent or a callable "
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
    """

    def __init__(self, agent: QPolicy | FunctionAgent | str | os.PathLike[str] |
                 Callable[[np.ndarray], Any], supervisor: Supervisor, *,
                 output: str = "q_values", rng: np.random.Generator | None = None) -> None:
        if not isinstance(supervisor, Supervisor):
            raise ValueError(f"supervisor must be a scps.Supervisor, got {type(supervisor).__name__}")
        self.agent = as_agent(agent, output=output)
        self.supervisor = supervisor
        self.rng = rng

    def decide(self, obs: np.ndarray, scene: SceneBatch,
               rng: np.random.Generator | None = None) -> Decision:
        """The supervised decision for observation ``obs`` in the one-state ``scene``.

        ``rng`` overrides the policy's own generator for this call.
        """
        inputs = {self.agent.output: self.agent(obs)}
        return self.supervisor.decide(scene, rng=self.rng if rng is None else rng, **inputs)

    def act(self, obs: np.ndarray, env: Any) -> tuple[int, Decision]:
        """The supervised action in ``env``'s current state (scene read off the live env).

        If ``env``'s wrapper chain holds a :class:`record.runner.wrappers.LogRecorder`, the decision is
        handed to it, so the next ``env.step(action)`` logs it.
        """
        decision = self.decide(obs, scene_from_env(env))
        recorder = _find_recorder(env)
        if recorder is not None:
            recorder.observe_decision(decision)
        return int(decision.action), decision


def _find_recorder(env: Any) -> Any:
    """The outermost wrapper with ``observe_decision`` (a LogRecorder), or None."""
    seen = 0
    while env is not None and seen < 64:
        if hasattr(type(env), "observe_decision"):
            return env
        env, seen = getattr(env, "env", None), seen + 1
    return None
