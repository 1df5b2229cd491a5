"""The replay buffer."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fgsf.rl.replay import ReplayBuffer


def fill(buf: ReplayBuffer, n: int, start: int = 0) -> None:
    for i in range(start, start + n):
        buf.add(
            np.full(3, i, np.float32),
            np.full(2, -i, np.float32),
            float(i),
            np.full(3, i + 1, np.float32),
            i % 7 == 0,
        )


def test_sample_returns_consistent_transitions():
    buf = ReplayBuffer(100, 3, 2)
    fill(buf, 50)
    batch = buf.sample(256, np.random.default_rng(0), torch.device("cpu"))
    assert (
        batch.obs.shape == (256, 3)
        and batch.action.shape == (256, 2)
        and batch.reward.shape == (256,)
    )
    i = batch.reward
    assert torch.equal(batch.obs[:, 0], i) and torch.equal(batch.action[:, 0], -i)
    assert torch.equal(batch.next_obs[:, 0], i + 1)
    assert torch.equal(batch.terminated, (i % 7 == 0).float())
    assert int(i.max()) < 50  # never an unfilled slot


def test_fifo_wraps_and_state_dict_keeps_order():
    buf = ReplayBuffer(10, 3, 2)
    fill(buf, 25)
    assert buf.size == 10
    state = buf.state_dict()
    assert state["reward"].tolist() == list(map(float, range(15, 25)))  # oldest first
    other = ReplayBuffer(10, 3, 2)
    other.load_state_dict(state)
    fill(buf, 3, 25)
    fill(other, 3, 25)
    for k in ("obs", "reward"):
        assert torch.equal(buf.state_dict()[k], other.state_dict()[k])


def test_bytes_per_transition():
    assert ReplayBuffer.bytes_per_transition(67, 21) == 628  # humanoid: 628 MB at 1e6


def test_load_refuses_mismatched_state():
    buf = ReplayBuffer(10, 3, 2)
    fill(buf, 5)
    with pytest.raises(ValueError, match="holds 5 transitions but the buffer holds 4"):
        ReplayBuffer(4, 3, 2).load_state_dict(buf.state_dict())
    with pytest.raises(ValueError, match="'obs' has the wrong shape"):
        ReplayBuffer(10, 4, 2).load_state_dict(buf.state_dict())
