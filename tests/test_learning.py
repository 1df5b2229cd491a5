"""SAC learns: a real run on cartpole-balance clears a return threshold in a CI-sized budget.

Threshold: uniformly random actions score 343 on cartpole-balance (274–396 over 5 episodes),
a balancing policy close to 1000. In the pilot for this test (seeds 0 and 1, these settings),
SAC's best evaluation by 20k steps was 935 and 829, and it passed 700 from 17.5k steps on;
700 is twice the random score and above every random episode, with margin below what SAC
reached. The budget, 19k updates of 64-unit networks, takes about two minutes on two cores.
"""

from __future__ import annotations

import numpy as np
import pytest

from fgsf.rl.config import TrainConfig
from fgsf.rl.metrics import read_metrics
from fgsf.rl.train import Trainer

pytestmark = pytest.mark.slow  # every test here trains

THRESHOLD = 700.0


def learning_config(out) -> TrainConfig:
    """The learning check's run (the ensemble check uses it too)."""
    return TrainConfig(
        task="cartpole-balance",
        method="sac",
        steps=20_000,
        learning_starts=1000,
        hidden=(64, 64),
        batch_size=256,
        eval_every=2500,
        eval_episodes=5,
        log_every=2500,
        checkpoint_every=100_000,
        torch_threads=1,
        tensorboard=False,
        out=str(out),
    )


def test_sac_learns_cartpole_balance(tmp_path):
    cfg = learning_config(tmp_path)
    Trainer(cfg, progress=False).run()
    evals = read_metrics(cfg.run_dir() / "metrics.csv")["eval_return"]
    assert np.nanmax(evals) >= THRESHOLD, evals
