"""The Q-network forward pass: one fixed summation order, close to SB3's own torch forward."""

from __future__ import annotations

import numpy as np
import pytest

from record.agents import policy as policy_module
from record.agents.policy import linear, load_policy
from record.runner.config import DEFAULT_MODEL


def sequential_linear(x: np.ndarray, weight_t: np.ndarray, bias: np.ndarray) -> np.ndarray:
    """Plain-Python reference: bias, then each input's product added in input order."""
    out = np.empty((x.shape[0], weight_t.shape[1]))
    for b in range(x.shape[0]):
        for o in range(weight_t.shape[1]):
            total = float(bias[o])
            for i in range(weight_t.shape[0]):
                total += float(x[b, i]) * float(weight_t[i, o])
            out[b, o] = total
    return out


def test_linear_sums_in_input_order_bit_for_bit() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(7, 40)).astype(np.float32).astype(np.float64)
    weight_t = rng.normal(size=(40, 9)).astype(np.float32).astype(np.float64)
    bias = rng.normal(size=9).astype(np.float32).astype(np.float64)
    np.testing.assert_array_equal(linear(x, weight_t, bias), sequential_linear(x, weight_t, bias))


@pytest.mark.parametrize(("rows", "inputs", "outputs", "block_values"), [
    (1, 25, 16, 1 << 19),  # one state, one block
    (5, 30, 1, 1 << 19),  # one output: the input-by-input loop
    (9, 12, 4, 100),  # blocks of 1 row (12 + 1) * 4 > 100 / 2
    (11, 6, 3, 60),  # blocks of 2 rows, the last one partial
    (0, 4, 3, 1 << 19),  # no rows
])
def test_linear_blocks_sum_in_input_order_bit_for_bit(
        rows: int, inputs: int, outputs: int, block_values: int,
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(policy_module, "LINEAR_BLOCK_VALUES", block_values)
    rng = np.random.default_rng(rows * 100 + inputs)
    x = rng.normal(size=(rows, inputs)).astype(np.float32).astype(np.float64)
    weight_t = rng.normal(size=(inputs, outputs)).astype(np.float32).astype(np.float64)
    bias = rng.normal(size=outputs).astype(np.float32).astype(np.float64)
    np.testing.assert_array_equal(linear(x, weight_t, bias), sequential_linear(x, weight_t, bias))


def test_batched_q_values_equal_one_at_a_time() -> None:
    policy = load_policy(DEFAULT_MODEL)
    obs = np.random.default_rng(1).uniform(-1, 1, size=(16, *policy.obs_shape))
    batch = policy.q_values(obs)
    np.testing.assert_array_equal(batch, np.array([policy.q_values(o) for o in obs]))


def test_q_values_agree_with_torch_float32() -> None:
    import torch

    policy = load_policy(DEFAULT_MODEL)
    obs = np.random.default_rng(2).uniform(-1, 1, size=(64, *policy.obs_shape)).astype(np.float32)
    x = torch.tensor(obs.reshape(len(obs), -1))
    for position, (weight_t, bias) in enumerate(policy.layers):
        x = x @ torch.tensor(weight_t, dtype=torch.float32) + torch.tensor(bias, dtype=torch.float32)
        if position < len(policy.layers) - 1:
            x = torch.relu(x)
    ours = policy.q_values(obs)
    assert not np.array_equal(ours, x.numpy())  # float64 here, float32 there
    np.testing.assert_allclose(ours, x.numpy(), rtol=1e-5, atol=1e-5)
