"""Batched decisions: a frame's rows decided in one agent call and one ``decide_batch`` call give
the records of deciding them one state at a time (the slow reference), bit for bit, and
``SupervisedPolicy.decide_batch`` equals ``decide`` per state."""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from record.agents.policy import FunctionAgent, load_agent
from record.logs.logfile import EpisodeRecord
from record.runner.config import RunConfig, Task
from record.runner.rollout import simulate_batch, simulate_batch_finished, supervisor_for
from record.runner.supervised import SupervisedPolicy, scene_batch_from_envs
from record.sim.batchsim import BatchHighway
from record.sim.envs import ENV_ID, make_env, resolve_env
from record.sim.scenes import scene_from_env
from scps.supervisor import Supervisor


def _first_obs_sum(obs: np.ndarray) -> np.ndarray:
    """A policy function: Q-values from the observation's first rows (deterministic)."""
    return np.asarray(obs, dtype=np.float64)[:5, 1] * np.arange(1.0, 6.0)


def _records(sim_overrides: dict, jobs: list[tuple[Task, int]], agents: dict, *,
             batched: bool, batch: int) -> list[EpisodeRecord]:
    sim = BatchHighway(sim_overrides, batch, env_id=ENV_ID)
    supervisors = {t.config: supervisor_for(t.config) for t, _ in jobs}
    return list(simulate_batch(sim, jobs, lambda t: agents[t.config],
                               lambda t: supervisors[t.config], batched=batched))


def _same(a: list[EpisodeRecord], b: list[EpisodeRecord]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert x.summary == y.summary
        assert list(x.columns) == list(y.columns)
        for name in x.columns:
            assert x.columns[name].dtype == y.columns[name].dtype, name
            assert x.columns[name].tobytes() == y.columns[name].tobytes(), name


@pytest.mark.parametrize("batch", [3, 8])
def test_batched_frames_equal_row_by_row(tiny_model: Path, tiny_ppo: Path, short_env: Path,
                                         batch: int) -> None:
    """Mixed supervisors, agents (Q-values, probabilities, a function), --sample and stateful
    norms in the same frames: every record equals the reference's."""
    base = RunConfig(env=str(short_env), model=tiny_model, episodes=4)
    configs = [base, base.with_(method="fixed", sample=True), base.with_(model=tiny_ppo),
               base.with_(policy="tests.test_batched_decisions:_first_obs_sum", sample=True,
                          delta=0.5)]
    stateful = str(resources.files("scps.examples") / "stateful.toml")  # norms with memory
    configs += [base.with_(profile=stateful), base.with_(profile=stateful, sample=True,
                                                         method="fixed")]
    agents: dict[RunConfig, Any] = {c: load_agent(c.model) for c in configs}
    agents[configs[3]] = FunctionAgent(_first_obs_sum)
    jobs = [(Task(c, k, Path(f"{n}-{k}.mcap")), e) for n, c in enumerate(configs)
            for k in range(2) for e in range(2)]
    overrides = resolve_env(str(short_env))[1]
    fast = _records(overrides, jobs, agents, batched=True, batch=batch)
    slow = _records(overrides, jobs, agents, batched=False, batch=batch)
    _same(fast, slow)
    assert len({r.columns["action"].tobytes() for r in fast}) > 1


def test_records_stream_as_episodes_end(tiny_model: Path, short_env: Path) -> None:
    """Each record comes out as soon as its episode ends: the positions are every job's once,
    and simulate_batch puts them back in job order."""
    config = RunConfig(env=str(short_env), model=tiny_model, episodes=6)
    jobs = [(Task(config, 0, Path("a.mcap")), e) for e in range(6)]
    agent, supervisor = load_agent(tiny_model), supervisor_for(config)
    sim = BatchHighway(resolve_env(str(short_env))[1], 4, env_id=ENV_ID)
    positions = [i for i, _ in simulate_batch_finished(sim, jobs, lambda t: agent,
                                                       lambda t: supervisor)]
    assert sorted(positions) == list(range(6))


def test_supervised_policy_decide_batch_equals_decide(tiny_model: Path, short_env: Path) -> None:
    envs = [make_env(resolve_env(str(short_env))[1]) for _ in range(3)]
    obs = np.stack([env.reset(seed=seed)[0] for seed, env in enumerate(envs)])
    policy = SupervisedPolicy(tiny_model, Supervisor("cautious", delta=0.05))
    batch = policy.decide_batch(obs, scene_batch_from_envs(envs))
    rngs = [np.random.default_rng(k) for k in range(3)]
    drawn = policy.decide_batch(obs, scene_batch_from_envs(envs),
                                rng=[np.random.default_rng(k) for k in range(3)])
    for i, env in enumerate(envs):
        one = policy.decide(obs[i], scene_from_env(env))
        sampled = policy.decide(obs[i], scene_from_env(env), rng=rngs[i])
        for name in ("base", "filtered", "probs", "cost", "violation", "q_values"):
            assert getattr(batch[i], name).tobytes() == getattr(one, name).tobytes(), name
            assert getattr(drawn[i], name).tobytes() == getattr(one, name).tobytes(), name
        assert batch[i].action == one.action and drawn[i].action == sampled.action
        assert batch[i].kl == one.kl and batch[i].branch == one.branch
    actions, decision = policy.act_batch(obs, envs)
    assert actions.tolist() == [int(a) for a in batch.action] and len(decision) == 3
    with pytest.raises(ValueError, match="2 generators for 3 states"):
        policy.decide_batch(obs, scene_batch_from_envs(envs), rng=rngs[:2])
    for env in envs:
        env.close()
