"""The adaptive λ responds to synthetic Tr(F) curves as the thesis's reading says it should."""

from __future__ import annotations

import numpy as np
import pytest

from fgsf.rl.schedule import AdaptiveLambda, ConstantLambda, make_schedule

LAM = 5e-7


def _run(log_trace: np.ndarray) -> tuple[AdaptiveLambda, list[float]]:
    schedule, lams = AdaptiveLambda(LAM), []
    for y in log_trace:
        schedule.observe(10.0**y)
        lams.append(schedule.lam)
    return schedule, lams


def _noise(n: int, seed: int = 0) -> np.ndarray:
    # 0.02 decade (±5%) of batch-to-batch jitter: well below the 0.15-decade oscillation limit.
    return np.random.default_rng(seed).normal(0.0, 0.02, n)


def test_rapid_oscillation_lowers_lambda_to_its_floor() -> None:
    t = np.arange(600)
    schedule, lams = _run(3.0 + 0.4 * np.sin(t * 2.1) + _noise(600))
    assert schedule.last["oscillation"] > 0.15
    assert lams[-1] == pytest.approx(LAM / 100) and all(np.diff(lams) <= 0)


def test_a_clean_two_phase_curve_leaves_lambda_alone() -> None:
    rise = np.linspace(2.0, 4.0, 300)  # memorisation: two decades up
    fall = np.linspace(4.0, 3.0, 700)  # reorganisation: one decade down
    _, lams = _run(np.concatenate([rise, fall]) + _noise(1000))
    assert set(lams) == {LAM}


def test_no_decline_after_the_peak_raises_lambda() -> None:
    curve = np.concatenate([np.linspace(2.0, 4.0, 300), np.full(700, 4.0)]) + _noise(1000)
    schedule, lams = _run(curve)
    assert lams[300 + 2 * 51 - 1] == LAM  # nothing before the peak is two windows old
    assert lams[-1] == pytest.approx(LAM * 100) and all(np.diff(lams) >= 0)
    assert schedule.last["below_peak"] < 0.1


def test_still_rising_means_still_memorising() -> None:
    _, lams = _run(np.linspace(1.0, 5.0, 1000) + _noise(1000))
    assert set(lams) == {LAM}


def test_bad_traces_are_ignored_and_state_round_trips() -> None:
    a = AdaptiveLambda(LAM)
    for y in np.concatenate([np.linspace(2, 4, 200), np.full(100, 4.0)]):
        a.observe(10.0**y)
        a.observe(float("nan"))
        a.observe(0.0)
    assert a.seen == 300
    b = AdaptiveLambda(LAM)
    b.load_state_dict(a.state_dict())
    for y in np.full(200, 4.0):
        a.observe(10.0**y)
        b.observe(10.0**y)
    assert a.lam == b.lam > LAM


def test_make_schedule() -> None:
    assert type(make_schedule("constant", LAM)) is ConstantLambda
    assert isinstance(make_schedule("adaptive", LAM), AdaptiveLambda)
    with pytest.raises(ValueError, match="constant or adaptive"):
        make_schedule("cosine", LAM)
