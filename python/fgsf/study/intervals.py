"""Aggregate scores over seeds with their uncertainty, as Agarwal et al. (2021, rliable) advise
for few-run deep RL: the interquartile mean and a percentile bootstrap interval over seeds.

The interquartile mean (IQM) is the mean of the middle 50% of the scores
(``scipy.stats.trim_mean(x, 0.25)``); it cuts ``floor(n/4)`` scores at each end, so below 4
seeds it is the plain mean. The interval resamples the seeds with replacement ``REPS`` times
from a fixed generator, so a report is the same every time it is built.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["CONFIDENCE", "REPS", "SEED", "bootstrap_interval", "iqm"]

REPS = 10_000  # the percentile interval's end points move by < 1% of its width between seeds
CONFIDENCE = 0.95
SEED = 0


def iqm(values: np.ndarray, axis: int | None = None) -> np.ndarray | float:
    """The interquartile mean of ``values`` (along ``axis``)."""
    from scipy.stats import trim_mean

    return trim_mean(values, 0.25, axis=axis)


def bootstrap_interval(
    values: list[float], *, reps: int = REPS, confidence: float = CONFIDENCE, seed: int = SEED
) -> dict[str, float]:
    """The IQM of the finite ``values`` and its percentile bootstrap interval over them:
    ``{"n", "iqm", "low", "high"}`` (NaN without values; one value gives a zero-width one)."""
    v = np.array([x for x in values if math.isfinite(x)], float)
    if not len(v):
        return {"n": 0, "iqm": math.nan, "low": math.nan, "high": math.nan}
    resamples = v[np.random.default_rng(seed).integers(0, len(v), size=(reps, len(v)))]
    stats = iqm(resamples, axis=1)
    tail = (1 - confidence) / 2
    low, high = np.quantile(stats, [tail, 1 - tail])
    return {"n": int(len(v)), "iqm": float(iqm(v)), "low": float(low), "high": float(high)}
