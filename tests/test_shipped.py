"""The shipped model and fixture log: safe loading, exact Q-values, replayable seed for seed."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mcap.reader import NonSeekingReader

from record.agents.policy import load_policy
from record.logs import schema
from record.logs.logread import read_columns, read_log
from record.logs.verify import verify_log
from record.runner.config import DEFAULT_MODEL, RunConfig, Task

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "in-distribution_adaptive_cautious_3ep.mcap"


def test_fixture_is_a_complete_verified_log() -> None:
    contents = read_log(FIXTURE)
    assert len(contents.episodes) == 3 and not contents.truncated
    assert contents.metadata["method"] == "adaptive" and contents.metadata["profile"] == "cautious"
    assert verify_log(FIXTURE).ok


def test_shipped_model_reproduces_the_logged_q_values() -> None:
    policy = load_policy(DEFAULT_MODEL)
    contents, columns = read_columns(FIXTURE)
    assert policy.sha256 == contents.metadata["model_sha256"]
    assert policy.obs_shape == (5, 5) and policy.n_actions == 5
    recomputed = np.array([policy.q_values(obs) for obs in columns["observation"]])
    np.testing.assert_array_equal(recomputed, columns["q_values"])


def _step_payloads(path: Path, episode: int) -> list[bytes]:
    with path.open("rb") as handle:
        return [m.data for _, c, m in NonSeekingReader(handle).iter_messages(log_time_order=False)
                if c.topic == schema.STEP_TOPIC
                and schema.Step.FromString(m.data).episode == episode]


@pytest.mark.usefixtures("portable_numerics")
def test_rerecording_an_episode_gives_identical_payloads(tmp_path: Path) -> None:
    """Same model, seed and configuration: byte-identical step messages (episode 0), on any
    x86-64 CPU (the fixture was recorded in portable numerics, as this session runs)."""
    from record.runner.run import run_tasks

    out = tmp_path / "again.mcap"
    run_tasks([Task(RunConfig(episodes=1), 0, out)], progress=False)
    assert _step_payloads(out, 0) == _step_payloads(FIXTURE, 0)
