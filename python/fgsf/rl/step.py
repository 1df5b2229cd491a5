"""What an environment step gives back, and what an environment raises, for every kind of task
(the suite's, :mod:`fgsf.rl.envs`, and Gymnasium's, :mod:`fgsf.rl.gym_env`)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["EnvError", "Step"]


class Step(NamedTuple):
    obs: np.ndarray
    reward: float
    terminated: bool  # the task ended: no bootstrapping (never in the suite's own tasks)
    truncated: bool  # the time limit ended the episode: bootstrap as usual


class EnvError(ValueError):
    """The environment returned what training cannot take (a non-finite observation)."""
