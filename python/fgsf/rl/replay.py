"""A replay buffer in preallocated arrays, and the typed batch it samples."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

__all__ = ["Batch", "ReplayBuffer"]


class Batch(NamedTuple):
    obs: torch.Tensor  # [B, obs_dim]
    action: torch.Tensor  # [B, act_dim]
    reward: torch.Tensor  # [B]
    next_obs: torch.Tensor  # [B, obs_dim]
    terminated: torch.Tensor  # [B], 1.0 where the episode truly ended (no bootstrap)


_FIELDS = ("obs", "action", "reward", "next_obs", "terminated")


class ReplayBuffer:
    """Fixed-capacity FIFO of transitions in float32 numpy arrays.

    Memory is ``bytes_per_transition = 4 * (2 * obs_dim + act_dim + 2)`` per slot, allocated up
    front but touched (and so resident) only as it fills: 628 bytes for humanoid (obs 67,
    action 21), 628 MB at the default capacity of 1e6.
    """

    def __init__(self, capacity: int, obs_dim: int, act_dim: int) -> None:
        self.capacity = capacity
        shapes = {
            "obs": (obs_dim,),
            "action": (act_dim,),
            "reward": (),
            "next_obs": (obs_dim,),
            "terminated": (),
        }
        self._data = {k: np.empty((capacity, *shapes[k]), dtype=np.float32) for k in _FIELDS}
        self._next = 0
        self.size = 0

    @staticmethod
    def bytes_per_transition(obs_dim: int, act_dim: int) -> int:
        return 4 * (2 * obs_dim + act_dim + 2)

    def add(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: float,
        next_obs: np.ndarray,
        terminated: bool,
    ) -> None:
        i = self._next
        d = self._data
        d["obs"][i], d["action"][i], d["reward"][i] = obs, action, reward
        d["next_obs"][i], d["terminated"][i] = next_obs, float(terminated)
        self._next = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(
        self,
        batch_size: int,
        rng: np.random.Generator,
        device: torch.device,
        first: int | None = None,
    ) -> Batch:
        """A uniform minibatch (with replacement), as tensors on ``device``; with ``first``,
        from the oldest ``first`` transitions held only (priming's "first transitions")."""
        if first is None:
            idx = rng.integers(0, self.size, size=batch_size)
        else:
            if not 1 <= first <= self.size:
                raise ValueError(
                    f"cannot sample the first {first} transitions of a buffer holding {self.size}"
                )
            oldest = (self._next - self.size) % self.capacity
            idx = (oldest + rng.integers(0, first, size=batch_size)) % self.capacity
        return Batch(*(torch.from_numpy(self._data[k][idx]).to(device) for k in _FIELDS))

    def state_dict(self) -> dict[str, object]:
        """The filled rows only, oldest first, as tensors (safe for
        ``torch.load(weights_only=True)``)."""
        order = np.arange(self._next - self.size, self._next) % self.capacity
        return {"size": self.size, **{k: torch.from_numpy(self._data[k][order]) for k in _FIELDS}}

    def load_state_dict(self, state: dict[str, object]) -> None:
        size = state["size"]
        assert isinstance(size, int), "replay state without an integer size"
        if size > self.capacity:
            raise ValueError(
                f"checkpoint holds {size} transitions but the buffer holds {self.capacity}"
            )
        for k in _FIELDS:
            rows = state[k]
            if not isinstance(rows, torch.Tensor) or rows.shape != (size, *self._data[k].shape[1:]):
                raise ValueError(f"replay field {k!r} has the wrong shape in the checkpoint")
            self._data[k][:size] = rows.numpy()
        self.size = size
        self._next = size % self.capacity
