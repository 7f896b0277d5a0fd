"""The batch simulator as a Gymnasium 1.x vector environment.

:class:`BatchHighwayVectorEnv` steps N highway environments in one
:class:`record.sim.batchsim.BatchHighway` and gives, for the same seeds and actions, exactly
(``==``) what ``gymnasium.vector.SyncVectorEnv`` over N highway-env environments gives:
observations, rewards, terminations, truncations and the infos (``speed``, ``crashed``,
``action``, ``rewards``, with Gymnasium's ``_key`` masks, and ``final_obs`` / ``final_info``
in ``SAME_STEP`` mode), in both autoreset modes ``NEXT_STEP`` (Gymnasium's default) and
``SAME_STEP``, the autoreset step included (``tests/test_vector.py``).

Reaching it: importing this module registers ``scps/highway-fast-v0`` and ``scps/highway-v0``,
whose ``entry_point`` is highway-env's own class and whose ``vector_entry_point`` is this one, so::

    envs = gym.make_vec("record.sim.vector:scps/highway-fast-v0", num_envs=64, config={...})
    # the same id with vectorization_mode="sync" is SyncVectorEnv over highway-env itself

A vector entry point rather than only a constructor because that is how Gymnasium users ask for
a fast vector version of an environment (``gym.make_vec`` picks it by default), and the same id
then gives the reference (``vectorization_mode="sync"``) for any check. The ids live in their own
``scps/`` namespace so that highway-env's ``highway-fast-v0`` keeps its meaning for everyone.
The constructor :class:`BatchHighwayVectorEnv` is documented too (``docs/vector-envs.md``).

One info value is left out, on purpose: highway-env's *reset* info holds ``action`` =
``action_space.sample()`` of a freshly built, unseeded action space, a random number no seed
controls; this environment's reset info has no ``action`` (its step info has the action taken).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode

from record.sim.batchsim import ENV_IDS, BatchHighway, UnsupportedConfigError

#: the autoreset modes :class:`BatchHighwayVectorEnv` reproduces
AUTORESET_MODES = (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP)
#: registered ids (``scps/<highway-env id>``) -> highway-env's entry point
REGISTERED = {f"scps/{env_id}": env_id for env_id in ENV_IDS}


def observation_space() -> gym.spaces.Box:
    """highway-env's default Kinematics observation space, (5, 5) float32."""
    return gym.spaces.Box(shape=(5, 5), low=-np.inf, high=np.inf, dtype=np.float32)


class BatchRows:
    """N rows of a :class:`BatchHighway` with Gymnasium's per-environment generators and infos.

    The part both vector APIs share (this module's and :mod:`record.sim.vecenv`'s): reset rows
    as ``env.reset(seed=...)`` does (a seed makes a new generator, no seed continues the row's
    own), and each row's info as highway-env builds it.

    Args:
        num_envs: number of environments N.
        config: highway-env config overrides.
        env_id: ``highway-fast-v0`` or ``highway-v0``.

    Raises:
        UnsupportedConfigError: a configuration the batch simulator does not reproduce exactly.
    """

    def __init__(self, num_envs: int, config: dict[str, Any] | None, env_id: str) -> None:
        if not isinstance(num_envs, int) or isinstance(num_envs, bool) or num_envs < 1:
            raise UnsupportedConfigError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        if config is not None and not isinstance(config, dict):
            raise UnsupportedConfigError(f"config must be a dict of highway-env overrides, got "
                                         f"{type(config).__name__}")
        self.sim = BatchHighway(dict(config or {}), num_envs, env_id=env_id)
        self.num_envs = num_envs
        self.rngs: list[np.random.Generator | None] = [None] * num_envs

    def reset(self, rows: np.ndarray, seeds: list[int | None]) -> None:
        """Reset ``rows`` (indexes), each with its seed (None: continue its generator)."""
        for row, seed in zip(rows, seeds, strict=True):
            rng = self.rngs[row]
            if seed is not None or rng is None:
                rng = seeding.np_random(seed)[0]
            self.rngs[row] = rng
            self.sim.reset_row(int(row), rng)

    def info_values(self) -> dict[str, Any]:
        """Every row's info values, (N,) arrays: ``speed``, ``crashed`` and ``rewards`` (a dict)."""
        return {"speed": self.sim.speed[:, 0].copy(), "crashed": self.sim.crashed[:, 0].copy(),
                "rewards": self.sim.reward_terms()}


def _masked_info(values: dict[str, Any], rows: np.ndarray, into: dict[str, Any]) -> dict[str, Any]:
    """Add ``values`` of ``rows`` (bool (N,)) to a vector info dict as ``VectorEnv._add_info``
    would, env by env: the value arrays (zero elsewhere) and their ``_key`` masks (nothing
    when no row is given, as no environment then has the keys)."""
    if not rows.any():
        return into
    for key, value in values.items():
        if isinstance(value, dict):
            array: Any = _masked_info(value, rows, dict(into.get(key, {})))
        else:
            array = into[key].copy() if key in into else \
                np.full(len(rows), None, dtype=object) if value.dtype == object else \
                np.zeros((len(rows), *value.shape[1:]), dtype=value.dtype)
            array[rows] = value[rows]
        mask = into[f"_{key}"].copy() if f"_{key}" in into else np.zeros(len(rows), dtype=np.bool_)
        mask |= rows
        into[key], into[f"_{key}"] = array, mask
    return into


class BatchHighwayVectorEnv(gym.vector.VectorEnv):
    """N highway-env environments in one batch simulator, behind ``gymnasium.vector.VectorEnv``.

    Args:
        num_envs: number of environments.
        config: highway-env config overrides, as ``gym.make(env_id, config=...)`` takes them.
        env_id: ``highway-fast-v0`` or ``highway-v0`` (what the overrides apply to).
        autoreset_mode: ``NEXT_STEP`` (Gymnasium's default) or ``SAME_STEP``.
        render_mode: only None (the batch simulator draws nothing).

    Raises:
        UnsupportedConfigError: naming the reason: a configuration the batch simulator does not
            reproduce (as ``scps record --sim batch`` refuses it), another autoreset mode, a render
            mode, or any other keyword.
    """

    metadata: dict[str, Any] = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, *, config: dict[str, Any] | None = None,
                 env_id: str = "highway-fast-v0",
                 autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP,
                 render_mode: str | None = None, **unsupported: Any) -> None:
        if unsupported:
            raise UnsupportedConfigError(
                f"BatchHighwayVectorEnv takes num_envs, config, env_id, autoreset_mode and "
                f"render_mode; not {', '.join(sorted(unsupported))}")
        if render_mode is not None:
            raise UnsupportedConfigError(f"render_mode {render_mode!r} is not supported: the batch "
                                         "simulator does not render (use highway-env for video)")
        try:
            mode = AutoresetMode(autoreset_mode)
        except ValueError:
            mode = None
        if mode not in AUTORESET_MODES:
            raise UnsupportedConfigError(
                f"autoreset_mode {autoreset_mode!r} is not supported; use one of "
                f"{', '.join(m.name for m in AUTORESET_MODES)}")
        self.rows = BatchRows(num_envs, config, env_id)
        self.num_envs = num_envs
        self.autoreset_mode = mode
        self._was_reset = False
        self.metadata = {"render_modes": [], "autoreset_mode": mode}
        self.render_mode = None
        self.single_observation_space = observation_space()
        self.single_action_space = gym.spaces.Discrete(len(self.rows.sim.actions))
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)
        self._autoreset = np.zeros(num_envs, dtype=np.bool_)

    @property
    def sim(self) -> BatchHighway:
        """The batch simulator (its state arrays are the environments' state)."""
        return self.rows.sim

    def reset(self, *, seed: int | list[int | None] | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every environment (or those of ``options["reset_mask"]``), as SyncVectorEnv.

        Args:
            seed: None (each environment continues its generator, or starts a random one), an
                int (``seed + i`` for environment i) or one seed (or None) per environment.
            options: only ``{"reset_mask": (N,) bool array}``; highway-env's ``config`` option
                is refused (the batch is built for one configuration).
        """
        n = self.num_envs
        seeds = [None] * n if seed is None else \
            [seed + i for i in range(n)] if isinstance(seed, int) else list(seed)
        if len(seeds) != n:
            raise ValueError(f"If seeds are passed as a list the length must match num_envs={n} "
                             f"but got length={len(seeds)}.")
        mask = self._reset_mask(options)
        rows = np.flatnonzero(mask)
        self.rows.reset(rows, [seeds[i] for i in rows])
        self._autoreset[mask] = False
        self._was_reset = True
        return self.sim.observe(), _masked_info(self.rows.info_values(), mask, {})

    def _reset_mask(self, options: dict[str, Any] | None) -> np.ndarray:
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        if options:
            raise UnsupportedConfigError(f"reset options {sorted(options)} are not supported "
                                         "(only reset_mask): make a new vector env for another config")
        if mask is None:
            return np.ones(self.num_envs, dtype=np.bool_)
        if not isinstance(mask, np.ndarray) or mask.dtype != np.bool_ or mask.shape != (self.num_envs,):
            raise ValueError(f"options['reset_mask'] must be a ({self.num_envs},) bool numpy array")
        if not mask.any():
            raise ValueError("options['reset_mask'] must contain at least one True value")
        return mask

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                          dict[str, Any]]:
        """Step every environment; autoreset as :attr:`autoreset_mode` says.

        An environment that restarts in this call (``NEXT_STEP``: the one whose episode ended
        at the previous call; ``SAME_STEP``: at this one) gets its reset observation and reset
        info; ``SAME_STEP`` keeps the step's in ``final_obs`` / ``final_info``.
        """
        if not self._was_reset:
            raise gym.error.ResetNeeded("Cannot call env.step() before calling env.reset()")
        actions = self._check_actions(actions)
        obs, reward, terminated, truncated, _ = self.sim.step(actions)
        step_info = {**self.rows.info_values(), "action": actions}
        infos: dict[str, Any] = {}
        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            restart = self._autoreset
            reward[restart], terminated[restart], truncated[restart] = 0.0, False, False
        else:
            restart = terminated | truncated
            if restart.any():
                final_obs = np.full(self.num_envs, None, dtype=object)
                for row in np.flatnonzero(restart):
                    final_obs[row] = obs[row]
                infos = _masked_info({"final_obs": final_obs}, restart, infos)
                infos["final_info"] = _masked_info(step_info, restart, {})
                infos["_final_info"] = restart.copy()
        infos = _masked_info(step_info, ~restart, infos)
        if restart.any():
            self.rows.reset(np.flatnonzero(restart), [None] * int(restart.sum()))
            obs = self.sim.observe()
            infos = _masked_info(self.rows.info_values(), restart, infos)
        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            self._autoreset = terminated | truncated
        return obs, reward, terminated, truncated, infos

    def _check_actions(self, actions: Any) -> np.ndarray:
        array = np.asarray(actions)
        n_actions = len(self.rows.sim.actions)
        if array.shape != (self.num_envs,) or array.dtype.kind not in "iu" or \
                not ((array >= 0) & (array < n_actions)).all():
            raise ValueError(f"actions must be ({self.num_envs},) integers in [0, {n_actions}), "
                             f"got {actions!r}")
        return array.astype(np.int64)

    def render(self) -> None:
        """Refused: the batch simulator draws nothing."""
        raise UnsupportedConfigError("BatchHighwayVectorEnv does not render; render a highway-env "
                                     "environment (gym.make_vec(..., vectorization_mode='sync'))")

    def close_extras(self, **kwargs: Any) -> None:
        """Nothing to release."""


def _vector_entry(env_id: str) -> Any:
    def make(num_envs: int = 1, **kwargs: Any) -> BatchHighwayVectorEnv:
        return BatchHighwayVectorEnv(num_envs, env_id=env_id, **kwargs)

    make.__name__ = make.__qualname__ = f"make_{env_id.replace('-', '_')}"
    return make


def register() -> None:
    """Register :data:`REGISTERED` (done on import; again does nothing)."""
    import highway_env  # noqa: F401  (its ids, whose entry points ours reuse)

    for scps_id, env_id in REGISTERED.items():
        if scps_id not in gym.registry:
            gym.register(scps_id, entry_point=gym.spec(env_id).entry_point,
                         vector_entry_point=_vector_entry(env_id))


register()
