"""The interquartile mean and its bootstrap interval (fgsf.study.intervals)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fgsf.study.intervals import bootstrap_interval, iqm


def test_iqm_is_the_mean_of_the_middle_half():
    values = np.array([100.0, -50.0, 3.0, 1.0, 2.0, 4.0, 7.0, 9.0])
    assert iqm(values) == pytest.approx(np.mean([2.0, 3.0, 4.0, 7.0]))
    assert iqm(np.array([1.0, 2.0, 9.0])) == pytest.approx(4.0)  # below 4 seeds: the mean


def test_interval_brackets_the_iqm_and_is_reproducible():
    values = [412.0, 388.5, 530.25, 301.0, 455.0]
    a, b = bootstrap_interval(values), bootstrap_interval(values)
    assert a == b and a["n"] == 5
    assert min(values) <= a["low"] <= a["iqm"] <= a["high"] <= max(values)
    assert bootstrap_interval([7.0]) == {"n": 1, "iqm": 7.0, "low": 7.0, "high": 7.0}
    empty = bootstrap_interval([math.nan])
    assert empty["n"] == 0 and math.isnan(empty["iqm"])


def test_interval_covers_the_centre_about_as_often_as_it_claims():
    # 400 samples of 10 standard normals (seeded): the percentile bootstrap of a trimmed mean
    # under-covers a little at n = 10 (measured: 89.8% here for a nominal 95%); the binomial
    # standard error over 400 trials is 1.5%, so [0.85, 0.99] fails only if the interval is wrong.
    rng = np.random.default_rng(11)
    covered = [
        bootstrap_interval(list(rng.standard_normal(10)), reps=2000, seed=i) for i in range(400)
    ]
    rate = np.mean([c["low"] <= 0.0 <= c["high"] for c in covered])
    assert 0.85 <= rate <= 0.99, rate
