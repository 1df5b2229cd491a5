"""Scores over seeds, their uncertainty, and what a few seeds can say about two arms.

**Summaries** (:func:`seed_interval`), as Agarwal et al. (2021, rliable) advise for few-run
deep RL: from :data:`MIN_BOOTSTRAP` seeds the interquartile mean (IQM, the mean of the middle
50%, ``scipy.stats.trim_mean(x, 0.25)``) and its percentile bootstrap interval over seeds. Up
to :data:`EXACT_BOOTSTRAP_SEEDS` seeds the bootstrap distribution is computed exactly, over
every multiset of the seeds with its multinomial weight (126 of them at 5 seeds), so its ends
depend on no generator; beyond, from ``REPS`` resamples. A few seeds' bootstrap distribution is
a handful of atoms, and a sampled quantile of it jumps between them: at 5 seeds and 10,000
resamples the upper end of an interval moved by 10% of its width from one generator seed to
the next.
Below that, the mean and the seeds' range, called what they are: with 3 seeds the bootstrap's
"95% interval" *is* the range (a resample of one seed three times has probability 1/27 > 2.5%).

**Comparisons.** :func:`permutation_test` gives the one-sided p that one arm's mean exceeds
another's, exact over every split of the pooled seeds (Monte Carlo beyond
:data:`EXACT_SPLITS`); at 3 seeds against 3 the smallest p is 1/20 = 0.05, at 5 against 5
1/252. :func:`probability_of_improvement` is rliable's P(X > Y), its interval bootstrapped the
same way (a report prints it only from :data:`MIN_BOOTSTRAP` seeds an arm). :func:`verdict` is the
project's one rule for what a comparison says (docs/harness.md, "Verdicts"):

- *differs* (above or below) only where p ≤ :data:`ALPHA`, p one-sided in the direction of
  the observed difference (so a two-sided test at 2 · ALPHA);
- *cannot be told at n seeds* otherwise, with the smallest p those seeds allow;
- *cannot be told at this scale* where the reference arm has not learned (its final return
  below its first evaluation): no method can be read against a baseline that is not learning;
- where a claim names its own difference d (arm − reference), *the claimed difference does not
  hold* where the test that the reference exceeds (arm − d) gives p ≤ ALPHA: a null result can
  refute a large claim even at 3 seeds.
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "ALPHA",
    "CONFIDENCE",
    "EXACT_BOOTSTRAP_SEEDS",
    "EXACT_SPLITS",
    "MIN_BOOTSTRAP",
    "REPS",
    "SEED",
    "Verdict",
    "bootstrap_interval",
    "iqm",
    "permutation_test",
    "probability_of_improvement",
    "seed_interval",
    "smallest_p",
    "verdict",
]

# Bootstraps over at most this many seeds are exact: C(2n - 1, n) multisets, 92,378 at 10.
EXACT_BOOTSTRAP_SEEDS = 10
# Beyond: resamples, whose interval ends move by under 1% of its width between generator seeds
# (tested at 11 and 20 seeds; at 9, 10^5 resamples moved them by 1.2%).
REPS = 200_000
CONFIDENCE = 0.95
SEED = 0
MIN_BOOTSTRAP = 5  # seeds from which a summary is the IQM and its bootstrap interval
ALPHA = 0.05
# Splits enumerated exactly: C(16, 8) = 12,870, so 8 seeds against 8; beyond, Monte Carlo with
# MC_RESAMPLES draws, whose p has a standard error below 0.0007 at p = 0.05.
EXACT_SPLITS = 20_000
MC_RESAMPLES = 100_000
Values = Sequence[float] | np.ndarray  # one score per seed


def iqm(values: np.ndarray, axis: int | None = None) -> np.ndarray | float:
    """The interquartile mean of ``values`` (along ``axis``)."""
    from scipy.stats import trim_mean

    return trim_mean(values, 0.25, axis=axis)


def _resamples(n: int, reps: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Bootstrap resamples of ``n`` seeds as rows of indices, and each row's probability: every
    multiset with its multinomial weight up to :data:`EXACT_BOOTSTRAP_SEEDS` seeds, else
    ``reps`` uniform draws of equal weight."""
    if n > EXACT_BOOTSTRAP_SEEDS:
        return rng.integers(0, n, size=(reps, n)), np.full(reps, 1.0 / reps)
    return _multisets(n)


@functools.cache
def _multisets(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Every multiset of ``n`` of ``n`` indices, sorted, and its probability under resampling."""
    rows = np.array(list(itertools.combinations_with_replacement(range(n), n)))
    counts = np.stack([(rows == i).sum(axis=1) for i in range(n)], axis=1)
    factorials = np.array([math.factorial(c) for c in range(n + 1)], float)
    ways = math.factorial(n) / factorials[counts].prod(axis=1)
    rows.setflags(write=False)
    return rows, ways / n**n


def _quantiles(stats: np.ndarray, weights: np.ndarray, qs: Sequence[float]) -> list[float]:
    """The ``qs`` quantiles of the distribution of atoms ``stats`` with ``weights``: the least
    value whose cumulative weight reaches q (numpy's "inverted_cdf" where weights are equal)."""
    order = np.argsort(stats, kind="stable")
    cumulative = np.cumsum(weights[order])
    at = np.searchsorted(cumulative, np.asarray(qs) * cumulative[-1] * (1 - 1e-12))
    return [float(x) for x in stats[order][np.minimum(at, len(stats) - 1)]]


def _ends(confidence: float) -> tuple[float, float]:
    tail = (1 - confidence) / 2
    return tail, 1 - tail


def bootstrap_interval(
    values: list[float], *, reps: int = REPS, confidence: float = CONFIDENCE, seed: int = SEED
) -> dict[str, float]:
    """The IQM of the finite ``values`` and its percentile bootstrap interval over them:
    ``{"n", "iqm", "low", "high"}`` (NaN without values; one value gives a zero-width one);
    exact up to :data:`EXACT_BOOTSTRAP_SEEDS` values, else from ``reps`` resamples of generator
    ``seed``."""
    v = np.array([x for x in values if math.isfinite(x)], float)
    if not len(v):
        return {"n": 0, "iqm": math.nan, "low": math.nan, "high": math.nan}
    rows, weights = _resamples(len(v), reps, np.random.default_rng(seed))
    low, high = _quantiles(np.asarray(iqm(v[rows], axis=1)), weights, _ends(confidence))
    return {"n": int(len(v)), "iqm": float(iqm(v)), "low": low, "high": high}


def _finite(values: Values) -> np.ndarray:
    return np.array([x for x in values if math.isfinite(x)], float)


def seed_interval(values: Values) -> dict[str, float | int | str]:
    """A summary of the finite ``values`` over seeds: ``{"n", "centre", "low", "high",
    "interval"}``; from :data:`MIN_BOOTSTRAP` seeds the IQM and its 95% bootstrap interval
    (``interval`` "bootstrap"), below it the mean and the range (``interval`` "range")."""
    v = _finite(values)
    if len(v) >= MIN_BOOTSTRAP:
        b = bootstrap_interval(list(v))
        return {"n": b["n"], "centre": b["iqm"], "low": b["low"], "high": b["high"],
                "interval": "bootstrap"}  # fmt: skip
    if not len(v):
        return {"n": 0, "centre": math.nan, "low": math.nan, "high": math.nan, "interval": "range"}
    return {"n": len(v), "centre": float(v.mean()), "low": float(v.min()),
            "high": float(v.max()), "interval": "range"}  # fmt: skip


def smallest_p(n: int, m: int) -> float:
    """The smallest one-sided p an exact permutation test of ``n`` seeds against ``m`` allows."""
    return 1.0 / math.comb(n + m, n) if n and m else math.nan


def permutation_test(
    a: Values,
    b: Values,
    *,
    exact_splits: int = EXACT_SPLITS,
    resamples: int = MC_RESAMPLES,
    seed: int = SEED,
) -> float:
    """The one-sided p that ``a``'s mean exceeds ``b``'s: the share of the splits of the pooled
    finite values into groups of their sizes whose difference of means is at least the
    observed one (ties count), over every split when there are at most ``exact_splits``, else
    over ``resamples`` random ones from a fixed generator (the observed split counted once
    more, so p > 0). NaN when either group is empty."""
    x, y = _finite(a), _finite(b)
    n, m = len(x), len(y)
    if not n or not m:
        return math.nan
    pooled = np.concatenate([x, y])
    # For fixed sizes the difference of means grows with the first group's sum, so the sums
    # are compared; the tolerance makes ties of equal values count despite rounding.
    observed = x.sum()
    tolerance = 1e-12 * max(1.0, float(np.abs(pooled).sum()))
    if math.comb(n + m, n) <= exact_splits:
        chosen = np.array(list(itertools.combinations(range(n + m), n)))
        sums = pooled[chosen].sum(axis=1)
        return float(np.mean(sums >= observed - tolerance))
    rng = np.random.default_rng(seed)
    order = np.argsort(rng.random((resamples, n + m)), axis=1)[:, :n]
    sums = pooled[order].sum(axis=1)
    return float((1 + np.sum(sums >= observed - tolerance)) / (resamples + 1))


def _improvement(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """P(X > Y) + ½ P(X = Y) over the pairs of the last axes of ``x`` and ``y`` (any leading
    axes are resamples)."""
    pairs = (-2, -1)
    greater = (x[..., :, None] > y[..., None, :]).mean(axis=pairs)
    return greater + 0.5 * (x[..., :, None] == y[..., None, :]).mean(axis=pairs)


def probability_of_improvement(
    a: Values,
    b: Values,
    *,
    reps: int = REPS,
    confidence: float = CONFIDENCE,
    seed: int = SEED,
) -> dict[str, float]:
    """P(X > Y) over every pair of a run X of ``a`` and a run Y of ``b``, ties counting ½
    (Agarwal et al. 2021), with its percentile bootstrap interval (each arm's seeds resampled
    on their own, every pair of their multisets where both are exact): ``{"p", "low",
    "high"}``, NaN where an arm has no finite value."""
    x, y = _finite(a), _finite(b)
    if not len(x) or not len(y):
        return {"p": math.nan, "low": math.nan, "high": math.nan}
    rng = np.random.default_rng(seed)
    (rx, wx), (ry, wy) = _resamples(len(x), reps, rng), _resamples(len(y), reps, rng)
    if len(wx) == reps or len(wy) == reps:  # sampled: pair the draws one to one
        rx, ry = (r if len(r) == reps else r[rng.choice(len(r), reps, p=w)]
                  for r, w in ((rx, wx), (ry, wy)))  # fmt: skip
        weights = np.full(reps, 1.0 / reps)
    else:  # exact: every pair of multisets
        rx, ry = np.repeat(rx, len(ry), axis=0), np.tile(ry, (len(rx), 1))
        weights = np.outer(wx, wy).ravel()
    low, high = _quantiles(_improvement(x[rx], y[ry]), weights, _ends(confidence))
    return {"p": float(_improvement(x, y)), "low": low, "high": high}


@dataclass(frozen=True)
class Verdict:
    """What one comparison of an arm against a reference says, by :func:`verdict`'s rule."""

    kind: str  # "differs", "cannot be told" (at these seeds), or "scale" (not at this scale)
    n: int
    m: int
    difference: float  # the arm's mean minus the reference's
    p: float  # one-sided, in the direction of the difference
    smallest_p: float
    claimed: float | None = None  # the difference a claim names
    claim_p: float = math.nan  # the p that the reference exceeds (arm − claimed)

    @property
    def claim_refuted(self) -> bool:
        return self.claimed is not None and self.claim_p <= ALPHA

    @property
    def text(self) -> str:
        seeds = f"{self.n} against {self.m} seeds"
        if self.kind == "scale":
            text = "cannot be told at this scale: the reference has not learned"
        elif self.kind == "differs":
            way = "above" if self.difference > 0 else "below"
            text = f"differs ({way}, p = {self.p:.3g}, {seeds})"
        else:
            text = (
                f"cannot be told at {seeds} (p = {self.p:.3g}; the smallest p they allow is "
                f"{self.smallest_p:.3g})"
            )
        if self.claimed is not None and self.kind != "scale":
            held = "does not hold" if self.claim_refuted else "is not refuted"
            text += f"; the claimed difference {self.claimed:+g} {held} (p = {self.claim_p:.3g})"
        return text


def verdict(
    arm: Values,
    reference: Values,
    *,
    learned: bool = True,
    claimed: float | None = None,
) -> Verdict:
    """The project's one verdict rule (module docstring) for ``arm`` against ``reference``,
    each a value per seed; ``learned``: whether the reference arm learned at all;
    ``claimed``: a difference (arm − reference) that a claim names, tested too."""
    x, y = _finite(arm), _finite(reference)
    difference = float(x.mean() - y.mean()) if len(x) and len(y) else math.nan
    above = difference > 0
    p = permutation_test(x, y) if above else permutation_test(y, x)
    claim_p = math.nan if claimed is None else permutation_test(y, x - claimed)
    kind = "scale" if not learned else "differs" if p <= ALPHA else "cannot be told"
    return Verdict(kind, len(x), len(y), difference, p, smallest_p(len(x), len(y)), claimed,
                   claim_p)  # fmt: skip
