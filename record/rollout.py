"""Simulate one episode under the SCPS supervisor and return everything to log.

Per policy step: Q-values -> softmax (temperature) -> scene from the live simulator -> constraint
and norm costs under the profile -> ``scps.shape`` -> executed action = arg-max of the final
distribution (or a seeded draw with ``sample``). Speed, TTC and costs describe the state in which
the decision is taken; reward and ``crashed`` are the outcome of the executed action.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from record.config import RunConfig, Task, episode_seed
from record.logfile import ACTION_FIELDS, SCALAR_FIELDS, EpisodeRecord
from record.scenes import ego_lanes, live_scene_columns, scenes_from_columns
from scps.costs import evaluate, front_ttc_s
from scps.profiles import Profile, load_profile
from scps.shaping import shape


def softmax(q_values: np.ndarray, temperature: float) -> np.ndarray:
    """Softmax of (..., K) Q-values at a temperature > 0, stable in float64."""
    z = np.asarray(q_values, dtype=np.float64) / temperature
    z = np.exp(z - z.max(axis=-1, keepdims=True))
    return z / z.sum(axis=-1, keepdims=True)


@dataclass
class Supervisor:
    """The run-time supervisor of one configuration: profile, shaping method and its parameters."""

    config: RunConfig
    profile: Profile

    @classmethod
    def from_config(cls, config: RunConfig) -> Supervisor:
        """Load the profile of ``config``."""
        return cls(config, load_profile(config.profile))

    def decide(self, q_values: np.ndarray, scene_columns: dict[str, np.ndarray],
               rng: np.random.Generator | None) -> dict[str, Any]:
        """One decision: every per-step field of the log except the environment's outcome."""
        scene = scenes_from_columns(scene_columns)
        costs = evaluate(scene, self.profile)
        probs = softmax(q_values, self.config.temperature)
        out = shape(probs, cost=costs.cost[0], violation=costs.violation[0],
                    method=self.config.method, delta=self.config.delta, beta=self.config.beta,
                    filter=self.config.filter)
        final = np.asarray(out.probs)
        action = int(rng.choice(len(final), p=final)) if rng is not None else int(np.argmax(final))
        fields: dict[str, Any] = {
            "q_values": q_values, "probs_base": probs, "probs_filtered": np.asarray(out.filtered),
            "probs_shaped": final, "beta": float(out.beta), "kl": float(out.kl),
            "branch": int(out.branch), "action": action, "violation": costs.violation[0],
            "cost": costs.cost[0], "ttc_front": float(front_ttc_s(scene)[0]),
        }
        for name, values in {**costs.constraints, **costs.norms}.items():
            fields[name] = values[0]
        return fields


def _stack(steps: list[dict[str, Any]], n_actions: int) -> dict[str, np.ndarray]:
    columns: dict[str, np.ndarray] = {}
    for name, dtype in SCALAR_FIELDS.items():
        columns[name] = np.array([s[name] for s in steps], dtype=np.dtype(dtype))
    for name in ACTION_FIELDS:
        # a constraint that the profile does not enable is logged empty: (T, 0)
        width = n_actions if name in steps[0] else 0
        columns[name] = np.array([s.get(name, ()) for s in steps],
                                 dtype=np.float64).reshape(len(steps), width)
    columns["observation"] = np.stack([s["observation"] for s in steps]).astype(np.float32)
    for name in steps[0]["scene"]:
        columns[name] = np.concatenate([s["scene"][name] for s in steps])
    return columns


def simulate_episode(env: Any, policy: Any, supervisor: Supervisor, task: Task,
                     episode: int) -> EpisodeRecord:
    """Run one episode of ``task`` to its end and return its log record.

    Args:
        env: a highway-env environment built from the task's env config.
        policy: a :class:`record.policy.QPolicy`.
        supervisor: the task configuration's supervisor.
        task: the task (configuration and experiment).
        episode: the episode index within the experiment.
    """
    config = task.config
    seed = episode_seed(config.base_seed, task.experiment, episode)
    rng = np.random.default_rng([config.base_seed, task.experiment, episode]) \
        if config.sample else None
    dt_s = 1.0 / float(env.unwrapped.config["policy_frequency"])
    obs, _ = env.reset(seed=seed)
    steps: list[dict[str, Any]] = []
    done = False
    while not done:
        scene = live_scene_columns(env)
        fields = supervisor.decide(policy.q_values(obs), scene, rng)
        fields.update(observation=np.asarray(obs, dtype=np.float32), scene=scene,
                      speed=float(env.unwrapped.vehicle.speed), ego_lane=int(ego_lanes(scene)[0]))
        obs, reward, terminated, truncated, info = env.step(fields["action"])
        done = bool(terminated or truncated)
        t = len(steps)
        fields.update(episode=episode, step=t, is_first=t == 0, is_last=done,
                      is_terminal=bool(terminated), truncated=bool(truncated and not terminated),
                      sim_time_s=t * dt_s, reward=float(reward), crashed=bool(info["crashed"]),
                      seed=seed)
        steps.append(fields)
    columns = _stack(steps, policy.n_actions)
    executed = columns["action"].astype(np.int64)
    rows = np.arange(len(executed))
    summary = {
        "episode": episode, "seed": seed, "length": len(steps),
        "crashed": bool(columns["crashed"][-1]), "truncated": bool(columns["truncated"][-1]),
        "return": float(columns["reward"].sum()),
        "cost": float(columns["cost"][rows, executed].sum()),
        "violations": int((columns["violation"][rows, executed] > 0).sum()),
        "mean_speed": float(columns["speed"].mean()),
    }
    return EpisodeRecord(columns, summary)
