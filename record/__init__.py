"""Recording: highway-env + Stable-Baselines3 rollouts under the SCPS supervisor, logged to MCAP.

The Python API for your own loop (imported lazily, so ``import record.runner.config`` stays light):

* :func:`scene_from_env` — the live environment's state as a one-state ``scps.SceneBatch``.
* :func:`load_agent` — any SB3 DQN / QR-DQN / PPO / A2C / MaskablePPO MLP zip, without unpickling.
* :class:`FunctionAgent` — your own ``obs -> q_values | probs`` function as an agent.
* :class:`SupervisedPolicy` — an agent behind a ``scps.Supervisor``: ``act(obs, env)``.
* :class:`SupervisedEnv` — ``action_masks()`` and ``info["scps"]`` (Gymnasium wrapper).
* :class:`LogRecorder` — log any loop to an SCPS log (Gymnasium wrapper).
* :class:`BatchHighwayVectorEnv` / :class:`BatchHighwayVecEnv` — N highway environments in one
  batch simulator, as a Gymnasium ``VectorEnv`` / an SB3 ``VecEnv`` (docs/vector-envs.md).
* :data:`DEFAULT_MODEL` — the shipped DQN's zip (``record/data/models/highway_dqn/model.zip``).
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "scene_from_env": "record.sim.scenes",
    "load_agent": "record.agents.policy",
    "FunctionAgent": "record.agents.policy",
    "ModelError": "record.agents.policy",
    "SupervisedPolicy": "record.runner.supervised",
    "SupervisedEnv": "record.runner.wrappers",
    "LogRecorder": "record.runner.wrappers",
    "BatchHighwayVectorEnv": "record.sim.vector",
    "BatchHighwayVecEnv": "record.sim.vecenv",
    "DEFAULT_MODEL": "record.runner.config",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'record' has no attribute {name!r}")
