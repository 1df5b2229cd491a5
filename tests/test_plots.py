"""Where fgsf plot marks resets."""

from __future__ import annotations

import matplotlib
import numpy as np

from fgsf.rl.config import TrainConfig
from fgsf.study.plots import _markers
from fgsf.study.results import RunRecord


def test_a_reset_is_marked_at_its_own_step_not_at_the_next_row() -> None:
    """A reset at step s acts after row s is logged, so row s + log_every is the first to count
    it; the marker belongs at s. A reset right after priming, at learning start, is not
    marked twice."""
    cfg = TrainConfig(method="reset", learning_starts=100, reset_every=300, steps=700)
    steps = np.arange(100, 701, 100)
    resets = np.array([0, 1, 1, 2, 2, 2, 3])  # priming's reset after row 100; at 300 and 600
    record = RunRecord("default", cfg, {"step": steps, "resets": resets}, True)
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    _, ax = plt.subplots()
    _markers(ax, [record])
    assert sorted(line.get_xdata()[0] for line in ax.get_lines()) == [100, 300, 600]
    plt.close("all")
