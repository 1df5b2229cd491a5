"""What the report reads off a run's metrics: the resets' steps and the drops at them."""

from __future__ import annotations

import math

import numpy as np

from fgsf.rl.config import TrainConfig
from fgsf.study.report import _mean
from fgsf.study.results import RunRecord, reset_drops, reset_steps


def _reset_run(returns: list[float]) -> RunRecord:
    """Rows every 100 steps from learning start (100); resets after priming (at 100) and at
    300 and 600, each counted from the next row on; an evaluation every 100 steps."""
    cfg = TrainConfig(method="reset", learning_starts=100, reset_every=300, eval_every=100)
    metrics = {
        "step": np.arange(100, 801, 100),
        "resets": np.array([0, 1, 1, 2, 2, 2, 3, 3]),
        "eval_return": np.array(returns, float),
    }
    return RunRecord("default", cfg, metrics, True)


def test_the_drop_at_a_reset_is_the_return_before_it_minus_the_first_after_it() -> None:
    run = _reset_run([10, 20, 500, 100, 300, 450, 50, 400])
    assert reset_steps(run) == [300, 600]  # priming's reset, at learning start, is not one
    assert reset_drops(run) == [500 - 100, 450 - 50]
    # A reset whose next evaluation did not happen yet has no drop.
    late = _reset_run([10, 20, 500, 100, 300, 450, math.nan, math.nan])
    assert reset_steps(late) == [300, 600] and reset_drops(late) == [400]


def test_a_run_without_resets_has_no_drops() -> None:
    cfg = TrainConfig(method="sac", learning_starts=100, eval_every=100)
    metrics = {"step": np.arange(100, 401, 100), "resets": np.zeros(4), "eval_return": np.ones(4)}
    run = RunRecord("default", cfg, metrics, True)
    assert reset_steps(run) == [] and reset_drops(run) == []
    assert math.isnan(_mean(reset_drops(run)))
