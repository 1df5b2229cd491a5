"""Shared helpers for the harness tests: tiny, fast configurations of real runs."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from fgsf.rl.config import TrainConfig
from fgsf.rl.replay import Batch

# Every test process trains on one core, like each worker of a study.
torch.set_num_threads(1)

TINY = {
    "task": "cartpole-balance",
    "steps": 900,
    "learning_starts": 300,
    "eval_every": 300,
    "eval_episodes": 1,
    "log_every": 150,
    "checkpoint_every": 300,
    "hidden": (32, 32),
    "batch_size": 32,
    "buffer_size": 10_000,
    "probe_size": 64,
    "torch_threads": 1,
    "reset_every": 500,
    "tensorboard": False,
}


@pytest.fixture
def tiny_config(tmp_path: Path):
    """A factory of small real configs writing under the test's own directory."""

    def make(**overrides: object) -> TrainConfig:
        return TrainConfig(**{**TINY, "out": str(tmp_path / "runs"), **overrides})

    return make


def run_cli(
    *args: str, timeout: float = 300, cwd: Path | None = None
) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "RAYON_NUM_THREADS": "1"}
    return subprocess.run(
        [sys.executable, "-m", "fgsf.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        cwd=cwd,
    )


def start_training(cfg: TrainConfig) -> subprocess.Popen[bytes]:
    """``fgsf train`` for ``cfg`` in the background, on one core, output discarded."""
    from fgsf.rl.config import to_flags

    env = {**os.environ, "RAYON_NUM_THREADS": "1"}
    return subprocess.Popen(
        [sys.executable, "-m", "fgsf.cli", "train", *to_flags(cfg)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=env,
    )


def wait_for_checkpoint(
    cfg: TrainConfig, proc: subprocess.Popen[bytes], timeout: float = 120
) -> None:
    """Until the run has written its first checkpoint (or exited, or ``timeout`` passed)."""
    index = cfg.run_dir() / "checkpoints" / "LATEST.json"
    deadline = time.monotonic() + timeout
    while not index.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)


def random_batch(g: torch.Generator, n: int, obs_dim: int, act_dim: int) -> Batch:
    """A replay batch of standard normal states and rewards, actions in [-1, 1], no ends."""
    return Batch(
        torch.randn(n, obs_dim, generator=g),
        torch.rand(n, act_dim, generator=g) * 2 - 1,
        torch.randn(n, generator=g),
        torch.randn(n, obs_dim, generator=g),
        torch.zeros(n),
    )
