"""The batch simulator as a Stable-Baselines3 ``VecEnv`` (SB3 does not take Gymnasium vector envs).

:class:`BatchHighwayVecEnv` gives, for the same seeds and actions, exactly what
``DummyVecEnv([lambda: gym.make(env_id, config=...)] * N)`` gives: observations, rewards (float32,
as DummyVecEnv buffers them), dones, the step infos (``speed``, ``crashed``, ``action``,
``rewards``, ``TimeLimit.truncated`` and, on the last step of an episode,
``terminal_observation``) and ``reset_infos``; seeding as SB3 does it (``seed(s)`` gives
environment i the seed ``s + i`` at the next ``reset()``, autoresets continue each environment's
generator). ``tests/test_vecenv.py`` checks it.

With a supervisor, ``env_method("action_masks")`` returns each environment's permissible set in
its current state, as :class:`record.runner.wrappers.SupervisedEnv` gives it, which is what
sb3-contrib's MaskablePPO asks for; the B states are assessed in one batched call. A profile
with stateful terms keeps each episode's state, as SupervisedEnv does: started afresh at every
reset (autoresets included), advanced with the executed action from the state assessed.
(highway-env's reset info also has a random ``action``, see :mod:`record.sim.vector`; it is left
out of ``reset_infos`` here.)
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium.error import ResetNeeded
from stable_baselines3.common.vec_env import VecEnv

from record.logs.metadata import policy_period_s
from record.sim.batchsim import UnsupportedConfigError
from record.sim.vector import BatchRows, observation_space


def batch_scenes(sim: Any) -> Any:
    """Every row's scene of a :class:`record.sim.batchsim.BatchHighway` as one SceneBatch, the
    arrays ``record.sim.scenes.batch_scene_columns`` gives row by row, concatenated."""
    from record.sim.scenes import scenes_from_columns

    b, v = sim.x.shape
    heading, speed = sim.heading, sim.speed
    columns: dict[str, np.ndarray] = {
        "scene_count": np.full(b, v, dtype=np.uint32),
        "scene_lane": sim.lane.reshape(-1).astype(np.int32),
        "scene_target_lane": sim.target_lane.reshape(-1).astype(np.int32),
        "scene_ego": np.zeros(b, dtype=np.uint32),
        "scene_lanes_count": np.full(b, sim.config["lanes_count"], dtype=np.uint32),
        "scene_lane_width_m": np.full(b, sim.lane_width_m),
        "scene_vehicle_length_m": np.full(b, sim.vehicle_length_m),
        "scene_target_speeds_mps": np.tile(np.asarray(sim.target_speeds, dtype=np.float64), (b, 1)),
        "scene_x_m": sim.x.reshape(-1).copy(), "scene_y_m": sim.y.reshape(-1).copy(),
        "scene_vx_mps": (speed * np.cos(heading)).reshape(-1),
        "scene_speed_mps": speed.reshape(-1).copy(), "scene_heading_rad": heading.reshape(-1).copy(),
    }
    return scenes_from_columns(columns)


class BatchHighwayVecEnv(VecEnv):
    """N highway-env environments in one batch simulator, behind SB3's ``VecEnv``.

    Args:
        num_envs: number of environments.
        config: highway-env config overrides.
        env_id: ``highway-fast-v0`` or ``highway-v0``.
        supervisor: a :class:`scps.Supervisor` whose permissible sets ``action_masks`` returns
            (None: no ``action_masks``, so MaskablePPO refuses the env).

    Raises:
        UnsupportedConfigError: a configuration the batch simulator does not reproduce.
    """

    def __init__(self, num_envs: int = 1, *, config: dict[str, Any] | None = None,
                 env_id: str = "highway-fast-v0", supervisor: Any = None) -> None:
        import gymnasium as gym

        from scps.supervisor import Supervisor

        if supervisor is not None and not isinstance(supervisor, Supervisor):
            raise UnsupportedConfigError(f"supervisor must be a scps.Supervisor, got "
                                         f"{type(supervisor).__name__}")
        self.rows = BatchRows(num_envs, config, env_id)
        self.supervisor = supervisor
        self.config = self.rows.sim.config
        super().__init__(num_envs, observation_space(),
                         gym.spaces.Discrete(len(self.rows.sim.actions)))
        self._actions = np.zeros(num_envs, dtype=np.int64)
        self._masks: np.ndarray | None = None
        self._was_reset = False
        #: the N episodes' states of the supervisor's stateful terms (None: it has none)
        self.state: Any = None
        self._dt_s = policy_period_s(self.config)

    # ------------------------------------------------------------------ stepping
    def reset(self) -> np.ndarray:
        """Reset every environment with the seeds of :meth:`seed` (once), as DummyVecEnv."""
        if any(self._options):
            raise UnsupportedConfigError("reset options are not supported by BatchHighwayVecEnv "
                                         "(the batch is built for one configuration)")
        self.rows.reset(np.arange(self.num_envs), list(self._seeds))
        self._reset_seeds()
        self._reset_options()
        self.reset_infos = self._infos(np.arange(self.num_envs))
        self._masks = None
        self._was_reset = True
        if self.supervisor is not None and self.supervisor.stateful_names:
            self.state = self.supervisor.initial_state(self.num_envs, dt_s=self._dt_s)
        return self.rows.sim.observe()

    def step_async(self, actions: np.ndarray) -> None:
        """Remember the actions of the next :meth:`step_wait`."""
        array = np.asarray(actions).reshape(-1)
        n_actions = self.action_space.n  # type: ignore[attr-defined]
        if array.shape != (self.num_envs,) or array.dtype.kind not in "iu" or \
                not ((array >= 0) & (array < n_actions)).all():
            raise ValueError(f"actions must be {self.num_envs} integers in [0, {n_actions}), "
                             f"got {actions!r}")
        self._actions = np.asarray(actions).reshape(self.num_envs)

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        """Step every environment; a finished one is reset (its generator continued) and its
        info carries ``terminal_observation``, as DummyVecEnv does."""
        if not self._was_reset:
            raise ResetNeeded("Cannot call step() before calling reset()")
        supervisor = self.supervisor
        if self.state is not None and supervisor is not None:
            # advanced with the executed actions from the states assessed
            self.state = supervisor.advance(self.state, batch_scenes(self.rows.sim),
                                                 self._actions.astype(np.int64))
        obs, reward, terminated, truncated, _ = self.rows.sim.step(self._actions.astype(np.int64))
        dones = terminated | truncated
        infos = self._infos(np.arange(self.num_envs), self._actions)
        for i, info in enumerate(infos):
            info["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
        ended = np.flatnonzero(dones)
        if len(ended):
            for row in ended:
                infos[row]["terminal_observation"] = obs[row]
            self.rows.reset(ended, [None] * len(ended))
            obs = self.rows.sim.observe()
            for row, info in zip(ended, self._infos(ended), strict=True):
                self.reset_infos[row] = info
            if self.state is not None and supervisor is not None:
                self.state = self.state.replace_rows(
                    ended, supervisor.initial_state(len(ended), dt_s=self._dt_s))
        self._masks = None
        return obs, reward.astype(np.float32), dones, infos

    def _infos(self, rows: np.ndarray, actions: np.ndarray | None = None) -> list[dict[str, Any]]:
        """highway-env's info dict of each of ``rows`` (with ``action`` after a step)."""
        values = self.rows.info_values()
        speed, crashed, rewards = values["speed"], values["crashed"], values["rewards"]
        infos = []
        for i in rows:
            info: dict[str, Any] = {"speed": speed[i], "crashed": bool(crashed[i])}
            if actions is not None:
                info["action"] = actions[i]
            info["rewards"] = {name: value[i] for name, value in rewards.items()}
            infos.append(info)
        return infos

    # ------------------------------------------------------------------ masks
    def action_masks(self) -> np.ndarray:
        """(N, n_actions) bool: every environment's permissible set in its current state."""
        if self.supervisor is None:
            raise AttributeError("BatchHighwayVecEnv has no action_masks without a supervisor "
                                 "(BatchHighwayVecEnv(..., supervisor=Supervisor(...)))")
        if not self._was_reset:
            raise ResetNeeded("Cannot call action_masks() before calling reset()")
        if self._masks is None:
            n = self.action_space.n  # type: ignore[attr-defined]
            uniform = np.full((self.num_envs, n), 1.0 / n)
            decision = self.supervisor.decide_batch(batch_scenes(self.rows.sim), probs=uniform,
                                                    state=self.state)
            self._masks = np.asarray(decision.permissible, dtype=bool)
        return self._masks

    # ------------------------------------------------------------------ VecEnv plumbing
    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        """Per environment: ``render_mode`` (None), ``config``, the spaces, or ``action_masks``
        (a function of no argument returning that environment's mask)."""
        rows = list(self._get_indices(indices))
        if attr_name == "action_masks":
            if self.supervisor is None:
                self.action_masks()  # raises the AttributeError naming what is missing
            return [lambda i=i: self.action_masks()[i] for i in rows]
        known = {"render_mode": None, "config": self.config,
                 "observation_space": self.observation_space, "action_space": self.action_space}
        if attr_name not in known:
            raise AttributeError(f"BatchHighwayVecEnv environments have no attribute {attr_name!r}")
        return [known[attr_name] for _ in rows]

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        """Refused: the environments share one batch simulator."""
        raise AttributeError(f"BatchHighwayVecEnv cannot set {attr_name!r} on its environments "
                             "(they share one batch simulator); build a new one")

    def env_method(self, method_name: str, *method_args: Any, indices: Any = None,
                   **method_kwargs: Any) -> list[Any]:
        """Only ``action_masks`` (MaskablePPO's call): each environment's permissible set."""
        if method_name != "action_masks" or method_args or method_kwargs:
            raise AttributeError(f"BatchHighwayVecEnv environments have no method {method_name!r} "
                                 "(only action_masks(), with a supervisor)")
        masks = self.action_masks()
        return [masks[i] for i in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        """No environment is wrapped (use SB3's VecMonitor for episode statistics)."""
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        """Refused: the batch simulator draws nothing."""
        raise UnsupportedConfigError("BatchHighwayVecEnv does not render; render a highway-env "
                                     "environment (record.sim.envs.make_env)")

    def close(self) -> None:
        """Nothing to release."""
