"""SAC learns: real runs on cartpole-balance clear a return threshold in a CI-sized budget.
Threshold: uniformly random actions score 343 on cartpole-balance (274–396 over 5 episodes),
a balancing policy close to 1000. In the pilot for this test (seeds 0 and 1, these settings,
an Intel CPU), SAC's best evaluation by 20k steps was 935 and 829, and it passed 700 from 17.5k
steps on; 700 is twice the random score and above every random episode. One seed alone is too
fragile a witness: a change that moves a few roundings (the 64-byte padding of the rows did,
from about step 1,500) sends a run down another path, and seed 0's best on an AMD EPYC went
from 752 to 620 with it, while seeds 1–3 reached 977, 872 and 826. So the check is the mean of
the pilot's two seeds' best evaluations. The budget, 2 × 19k updates of 64-unit networks,
takes about four minutes on two cores.
"""

from __future__ import annotations

import dataclasses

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


def best_return(cfg: TrainConfig) -> float:
    """A finished run's best evaluation return."""
    return float(np.nanmax(read_metrics(cfg.run_dir() / "metrics.csv")["eval_return"]))


def test_sac_learns_cartpole_balance(tmp_path):
    best = []
    for seed in (0, 1):
        cfg = dataclasses.replace(learning_config(tmp_path), seed=seed)
        Trainer(cfg, progress=False).run()
        best.append(best_return(cfg))
    assert np.mean(best) >= THRESHOLD, best
