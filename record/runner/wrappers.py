"""Gymnasium wrappers: the supervisor's view of every state, and logging any loop to an SCPS log.

* :class:`SupervisedEnv` adds ``action_masks()`` (the permissible set, SB3-contrib MaskablePPO's
  convention) and ``info["scps"]`` (per-action violation and cost of the state just reached).
* :class:`LogRecorder` writes every step of any loop that steps through it to an SCPS MCAP log
  (``docs/log-format.md``: the same crash safety, ``.partial`` naming and metadata as
  ``scps record``), so ``scps analyze``, ``replay`` and ``verify`` read it unchanged.

A loop::

    supervisor = Supervisor("cautious", method="adaptive", delta=0.1)
    policy = SupervisedPolicy("ppo.zip", supervisor)
    env = LogRecorder(gym.make("highway-fast-v0"), "run.mcap", policy=policy, episodes=3)
    for seed in range(3):
        obs, info = env.reset(seed=seed)
        done = False
        while not done:
            action, decision = policy.act(obs, env)   # hands the decision to the recorder
            obs, reward, terminated, truncated, info = env.step(action)
            done = terminated or truncated
    env.close()                                        # complete: renamed from run.mcap.partial
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from record.logs.logfile import LogWriter
from record.runner.config import AUTHORS_BASE_SEED, RunConfig
from record.runner.provenance import metadata_record
from record.runner.rollout import EpisodeSteps, check_custom_names, policy_dt_s
from record.runner.supervised import SupervisedPolicy
from record.sim.scenes import env_name, live_scene_columns, scene_from_env
from scps.errors import FieldError, ScpsError
from scps.history import EpisodeState
from scps.scene import SceneBatch
from scps.supervisor import Assessment, Decision, Supervisor


def _info(assessment: Assessment, state: EpisodeState | None) -> dict[str, Any]:
    info = {"permissible": assessment.permissible, "violation": assessment.violation,
            "cost": assessment.cost, "constraints": assessment.constraints,
            "norms": assessment.norms, "ttc_front_s": assessment.ttc_front_s}
    if state is not None:
        info["state"] = {name: values[0] for name, values in state.columns().items()}
    return info


class SupervisedEnv(gym.Wrapper[Any, Any, Any, Any], gym.utils.RecordConstructorArgs):
    """A highway-env environment seen through a supervisor.

    After ``reset`` and ``step``, ``info["scps"]`` holds the supervisor's assessment of the state
    reached: ``permissible`` (K,) bool, ``violation`` and ``cost`` (K,) per action,
    ``constraints`` and ``norms`` by name, ``ttc_front_s``. :meth:`action_masks` returns the
    permissible set of the current state (a bool array of length n_actions), which is how
    SB3-contrib's MaskablePPO learns only among actions the supervisor permits.

    With stateful terms in the profile, the wrapper keeps the episode's state
    (:attr:`state`): ``reset`` starts it afresh, ``step(action)`` advances it with the executed
    action from the state it assessed; ``info["scps"]["state"]`` holds its values by
    ``<term>.<name>``, like the log's state columns.

    Args:
        env: an environment of highway-env's straight-road highway family.
        supervisor: the supervisor whose profile and filter define costs and the mask.

    Raises:
        FieldError: ``supervisor`` is not a :class:`scps.Supervisor`.
    """

    def __init__(self, env: gym.Env[Any, Any], supervisor: Supervisor) -> None:
        if not isinstance(supervisor, Supervisor):
            raise FieldError("supervisor", f"must be a scps.Supervisor, got {type(supervisor).__name__}")
        gym.utils.RecordConstructorArgs.__init__(self, supervisor=supervisor)
        gym.Wrapper.__init__(self, env)
        self.supervisor = supervisor
        self._assessment: Assessment | None = None
        self.state: EpisodeState | None = None
        self._scene: SceneBatch | None = None  # the scene the current state was assessed in

    def _assess(self) -> Assessment:
        self._scene = scene_from_env(self.env)
        self._assessment = self.supervisor.assess(self._scene, state=self.state)
        return self._assessment

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """Reset the environment (and the episode state); ``info["scps"]`` assesses the first
        state."""
        obs, info = self.env.reset(seed=seed, options=options)
        self.state = self.supervisor.initial_state(dt_s=policy_dt_s(self.env)) \
            if self.supervisor.stateful_names else None
        return obs, {**info, "scps": _info(self._assess(), self.state)}

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Step the environment (and advance the episode state); ``info["scps"]`` assesses the
        state reached."""
        state = self.state
        if state is not None:
            scene = self._scene if self._scene is not None else scene_from_env(self.env)
            state = self.supervisor.advance(state, scene, int(action))
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.state = state
        return obs, reward, terminated, truncated, {**info, "scps": _info(self._assess(),
                                                                          self.state)}

    def action_masks(self) -> np.ndarray:
        """(n_actions,) bool: the permissible actions of the current state."""
        assessment = self._assessment if self._assessment is not None else self._assess()
        return np.array(assessment.permissible, dtype=bool)


class LogRecorder(gym.Wrapper[Any, Any, Any, Any]):
    """Write every step taken through this wrapper to an SCPS log.

    Each step needs the decision it executes: :meth:`SupervisedPolicy.act` hands it over by
    itself when the env it is given contains this wrapper; any other loop calls
    :meth:`observe_decision` before ``step``. Each episode is written when it ends; every reset
    needs a seed (it is logged, so the episode can be replayed). The file is ``path + .partial``
    until :meth:`close` after ``episodes`` finished episodes; closed earlier (or killed), it stays
    a readable ``.partial`` holding the finished episodes.

    Args:
        env: an environment of highway-env's straight-road highway family.
        path: the ``.mcap`` file to write.
        policy: the supervised policy whose decisions are logged (its supervisor and agent go
            into the metadata).
        episodes: planned number of episodes.
        base_seed: base of the seed scheme the loop's seeds follow (metadata only; the seeds
            actually used are logged per episode).
        experiment: experiment index of the seed scheme (metadata only).
        sample: the policy draws actions (metadata ``action_selection``; default: whether the
            policy has a generator).

    Raises:
        ScpsError: an unsupported environment, an agent that does not fit it, a bad argument.
    """

    def __init__(self, env: gym.Env[Any, Any], path: str | os.PathLike[str], *,
                 policy: SupervisedPolicy, episodes: int, base_seed: int = AUTHORS_BASE_SEED,
                 experiment: int = 0, sample: bool | None = None) -> None:
        from record.agents.policy import check_agent_env

        if not isinstance(policy, SupervisedPolicy):
            raise ScpsError(f"policy must be a SupervisedPolicy, got {type(policy).__name__}")
        if not (isinstance(episodes, int) and episodes >= 1):
            raise ScpsError(f"episodes must be an integer >= 1, got {episodes!r}")
        super().__init__(env)
        check_agent_env(policy.agent, env)
        check_custom_names(policy.supervisor.profile)
        self.policy = policy
        self.episodes = episodes
        self._dt_s = policy_dt_s(env)
        self._config = self._run_config(policy, episodes, base_seed, sample)
        agent = policy.agent
        metadata = metadata_record(
            self._config, experiment, agent.sha256, profile=policy.supervisor.profile,
            env_name=env_name(env), env_config=dict(env.unwrapped.config),  # type: ignore[attr-defined]
            agent=agent.algorithm)
        self._writer = LogWriter(Path(path), metadata, dt_s=self._dt_s)
        self._writer.__enter__()
        self._written = 0
        self._episode: EpisodeSteps | None = None  # the episode being recorded
        self._obs: Any = None
        self._closed = False

    @staticmethod
    def _run_config(policy: SupervisedPolicy, episodes: int, base_seed: int,
                    sample: bool | None) -> RunConfig:
        supervisor, agent = policy.supervisor, policy.agent
        is_function = agent.algorithm == "function"
        return RunConfig(
            env="live", method=supervisor.method, profile=supervisor.profile.name,
            delta=supervisor.delta, beta=supervisor.beta, filter=supervisor.filter,
            model=Path(agent.name) if not is_function else RunConfig.model,
            episodes=episodes, base_seed=base_seed, temperature=supervisor.temperature,
            sample=policy.rng is not None if sample is None else bool(sample),
            policy=agent.name if is_function else "", policy_output=agent.output)

    @property
    def path(self) -> Path:
        """The log's final path."""
        return self._writer.path

    @property
    def episodes_written(self) -> int:
        """Finished episodes written so far."""
        return self._written

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """Start an episode (an unfinished one is dropped, as a killed recorder would)."""
        if self._closed:
            raise ScpsError(f"LogRecorder for {str(self.path)!r} is closed")
        if seed is None:
            raise ScpsError("LogRecorder: reset needs seed=... (the seed is logged so that the "
                            "episode can be replayed)")
        if self._written >= self.episodes:
            raise ScpsError(f"LogRecorder: all {self.episodes} planned episodes of "
                            f"{str(self.path)!r} are recorded")
        obs, info = self.env.reset(seed=seed, options=options)
        self._episode = EpisodeSteps.of_policy(self.policy, episode=self._written, seed=int(seed),
                                               dt_s=self._dt_s)
        self._obs = obs
        return obs, info

    def observe_decision(self, decision: Decision) -> None:
        """Register the decision the next :meth:`step` executes, taken in the current state."""
        if self._episode is None:
            raise ScpsError("LogRecorder: reset(seed=...) before deciding")
        if not isinstance(decision, Decision) or np.ndim(decision.action) != 0:
            raise ScpsError("LogRecorder: observe_decision takes one state's scps.Decision")
        self._episode.take(decision, self._obs, live_scene_columns(self.env),
                              self.env.unwrapped.vehicle.speed)  # type: ignore[attr-defined]

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Execute ``action`` (it must be the observed decision's) and log the step."""
        episode = self._episode
        pending = None if episode is None else episode.pending_action
        if episode is None or pending is None:
            raise ScpsError("LogRecorder: no decision for this step; use SupervisedPolicy.act(obs, "
                            "env) or call observe_decision(decision) before step")
        if int(action) != pending:
            raise ScpsError(f"LogRecorder: stepped action {action!r} is not the decision's "
                            f"action {pending}")
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._obs = obs
        if episode.outcome(float(reward), terminated, truncated, info["crashed"]):
            self._writer.write_episode(episode.record())
            self._written, self._episode = self._written + 1, None
        return obs, reward, terminated, truncated, info

    def close(self) -> None:
        """Finish the log (final name if every planned episode is written) and close the env."""
        if not self._closed:
            self._closed = True
            if self._written == self.episodes:
                self._writer.mark_complete()
            self._writer.__exit__(None, None, None)
        super().close()
