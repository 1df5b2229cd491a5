"""An ensemble's members learn like single runs: a K = 4 ensemble on cartpole-balance, with
the single-run learning check's settings (tests/test_learning.py), clears that check's
threshold with the mean of its members' best evaluations, as that check does (a member's last
evaluation alone swings more: 521–872 over these four, as measured on an AMD EPYC)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fgsf.rl.config import TrainConfig
from fgsf.rl.train import Trainer
from test_learning import THRESHOLD, best_return, learning_config

pytestmark = pytest.mark.slow  # every test here trains


def test_ensemble_members_learn_cartpole_balance(tmp_path):
    base: TrainConfig = learning_config(tmp_path)
    cfgs = [dataclasses.replace(base, seed=s) for s in range(4)]
    summaries = Trainer(cfgs, progress=False).run()
    finals = [s["final_eval_return"] for s in summaries.values()]
    best = [best_return(c) for c in cfgs]
    assert np.mean(best) >= THRESHOLD, (best, finals)
