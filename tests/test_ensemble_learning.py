"""An ensemble's members learn like single runs: a K = 4 ensemble on cartpole-balance, with
the single-run learning check's settings (tests/test_learning.py), clears that check's
threshold with the mean of its members' final evaluations."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fgsf.rl.config import TrainConfig
from fgsf.rl.metrics import read_metrics
from fgsf.rl.train import Trainer
from test_learning import THRESHOLD, learning_config

pytestmark = pytest.mark.slow  # every test here trains


def test_ensemble_members_learn_cartpole_balance(tmp_path):
    base: TrainConfig = learning_config(tmp_path)
    cfgs = [dataclasses.replace(base, seed=s) for s in range(4)]
    summaries = Trainer(cfgs, progress=False).run()
    finals = [s["final_eval_return"] for s in summaries.values()]
    best = [np.nanmax(read_metrics(c.run_dir() / "metrics.csv")["eval_return"]) for c in cfgs]
    print("final", finals, "best", best)
    assert np.mean(finals) >= THRESHOLD, (finals, best)
