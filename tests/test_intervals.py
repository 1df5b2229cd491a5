"""The interquartile mean and its bootstrap interval (fgsf.study.intervals)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from fgsf.study.intervals import (
    bootstrap_interval,
    iqm,
    permutation_test,
    probability_of_improvement,
    seed_interval,
    smallest_p,
    verdict,
)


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
    # 400 samples of 10 standard normals (seeded), each bootstrapped exactly: the percentile
    # bootstrap of a trimmed mean under-covers a little at n = 10 (measured: 89.8% here for a
    # nominal 95%); the binomial standard error over 400 trials is 1.5%, so [0.85, 0.99] fails
    # only if the interval is wrong.
    rng = np.random.default_rng(11)
    covered = [bootstrap_interval(list(rng.standard_normal(10))) for _ in range(400)]
    rate = np.mean([c["low"] <= 0.0 <= c["high"] for c in covered])
    assert 0.85 <= rate <= 0.99, rate


def test_the_exact_bootstrap_is_every_ordered_resample_and_needs_no_generator():
    values = [412.0, 388.5, 530.25, 301.0]
    rows = np.array(list(itertools.product(range(4), repeat=4)))  # all 256, equally likely
    stats = np.sort(iqm(np.array(values)[rows], axis=1))
    low, high = (stats[math.ceil(q * 256) - 1] for q in (0.025, 0.975))
    got = [bootstrap_interval(values, seed=s) for s in range(5)]
    assert all(g == {"n": 4, "iqm": iqm(np.array(values)), "low": low, "high": high} for g in got)
    poi = [probability_of_improvement([1.0, 2.0, 4.0], [1.5, 0.0, 3.0], seed=s) for s in range(5)]
    assert all(p == poi[0] for p in poi)


@pytest.mark.parametrize("n", [11, 20])
def test_a_sampled_bootstrap_holds_still_to_one_percent_of_its_width(n):
    """Beyond the exact sizes, five generator seeds move neither end by 1% of the width (at 11
    and 20 seeds measured 0.44% and 0.57% at most)."""
    values = list(np.random.default_rng(1).standard_normal(n))
    got = [bootstrap_interval(values, seed=s) for s in range(5)]
    width = np.mean([g["high"] - g["low"] for g in got])
    for end in ("low", "high"):
        assert np.ptp([g[end] for g in got]) < 0.01 * width


# --- what a few seeds can say ---------------------------------------------------------------


def _scipy_p(a, b, **kw) -> float:
    from scipy.stats import permutation_test as scipy_test

    def diff(x, y, axis):
        return np.mean(x, axis=axis) - np.mean(y, axis=axis)

    return scipy_test(
        (a, b), diff, permutation_type="independent", alternative="greater", vectorized=True,
        **kw,
    ).pvalue  # fmt: skip


@pytest.mark.parametrize(
    ("a", "b"),
    [
        ([3.0, 4.0, 5.0], [0.0, 1.0, 2.0]),  # all above: the smallest p, 1/20
        ([1.0, 4.0, 5.0], [0.0, 3.0, 2.0]),
        ([49.0, 11.0, 113.0], [45.0, 11.0, 96.0]),  # a tie across the arms
        ([412.0, 388.5, 530.25, 301.0, 455.0], [300.0, 310.0, 295.5, 420.0, 280.0]),
        ([1.0, 2.0], [5.0, 6.0, 7.0, 8.0]),  # unequal sizes, all below
    ],
)
def test_the_exact_permutation_test_is_scipys(a, b) -> None:
    assert permutation_test(a, b) == pytest.approx(_scipy_p(a, b, n_resamples=np.inf), abs=1e-12)


def test_the_permutation_test_by_hand() -> None:
    assert permutation_test([3.0, 4.0, 5.0], [0.0, 1.0, 2.0]) == pytest.approx(1 / 20)
    assert permutation_test([0.0, 1.0, 2.0], [3.0, 4.0, 5.0]) == 1.0
    # 2 against 2: of the 6 splits, {1, 3} vs {0, 2} is the observed one (sum 4); sums of
    # the first group over the splits are 1, 2, 3, 3, 4, 5: two reach 4.
    assert permutation_test([1.0, 3.0], [0.0, 2.0]) == pytest.approx(2 / 6)
    assert smallest_p(3, 3) == pytest.approx(0.05) and smallest_p(5, 5) == pytest.approx(1 / 252)
    assert math.isnan(permutation_test([], [1.0]))


def test_beyond_the_exact_limit_the_test_is_monte_carlo_and_close_to_exact() -> None:
    # 10 against 10 has C(20, 10) = 184,756 splits: above EXACT_SPLITS, so 100,000 random
    # ones; the standard error of p near 0.05 is sqrt(0.05 · 0.95 / 1e5) = 0.0007, and the
    # 0.004 allowed is over five of them.
    rng = np.random.default_rng(3)
    a, b = list(rng.normal(0.8, 1.0, 10)), list(rng.normal(0.0, 1.0, 10))
    exact = _scipy_p(a, b, n_resamples=np.inf)
    assert 0.001 < exact < 0.2  # a case where the tail matters
    assert permutation_test(a, b) == pytest.approx(exact, abs=0.004)
    assert permutation_test(a, b) == permutation_test(a, b)  # a fixed generator


def test_probability_of_improvement_counts_pairs_and_half_the_ties() -> None:
    assert probability_of_improvement([3.0, 4.0, 5.0], [0.0, 1.0, 2.0])["p"] == 1.0
    assert probability_of_improvement([1.0, 1.0], [1.0, 1.0])["p"] == 0.5
    # pairs (1, 1.5) (1, 0) (2, 1.5) (2, 0): three of four above
    poi = probability_of_improvement([1.0, 2.0], [1.5, 0.0])
    assert poi["p"] == 0.75 and 0.0 <= poi["low"] <= poi["p"] <= poi["high"] <= 1.0


def test_summaries_are_the_range_below_five_seeds_and_the_bootstrap_from_five() -> None:
    three = seed_interval([1.0, 2.0, 9.0])
    assert three == {"n": 3, "centre": 4.0, "low": 1.0, "high": 9.0, "interval": "range"}
    five = seed_interval([412.0, 388.5, 530.25, 301.0, 455.0])
    assert five["interval"] == "bootstrap" and five["centre"] == pytest.approx(
        iqm(np.array([412.0, 388.5, 530.25, 301.0, 455.0]))
    )


def test_one_verdict_rule() -> None:
    up = verdict([3.0, 4.0, 5.0], [0.0, 1.0, 2.0])
    assert (up.kind, up.p, up.difference) == ("differs", pytest.approx(0.05), 3.0)
    assert "differs (above, p = 0.05, 3 against 3 seeds)" == up.text
    down = verdict([0.0, 1.0, 2.0], [3.0, 4.0, 5.0])
    assert down.kind == "differs" and "below" in down.text
    mixed = verdict([1.0, 4.0, 5.0], [0.0, 3.0, 2.0])
    assert mixed.kind == "cannot be told" and "the smallest p they allow is 0.05" in mixed.text
    # The thesis's FGSF 850 against SAC 650: a null result refutes +200 at 3 seeds.
    null = verdict([49.0, 11.0, 113.0], [45.0, 11.0, 96.0], claimed=200.0)
    assert null.kind == "cannot be told" and null.claim_refuted
    assert "the claimed difference +200 does not hold (p = 0.05)" in null.text
    near = verdict([849.0, 851.0, 860.0], [650.0, 655.0, 640.0], claimed=200.0)
    assert near.kind == "differs" and not near.claim_refuted
    flat = verdict([49.0, 11.0, 113.0], [45.0, 11.0, 96.0], learned=False, claimed=200.0)
    assert flat.kind == "scale" and flat.text.startswith("cannot be told at this scale")
