"""Each diagnostic against a direct computation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

from fgsf.rl.metrics import (
    COLUMNS,
    MetricsLog,
    dormant_fraction,
    layer_gaussians,
    phase_analysis,
    phase_window,
    policy_kl,
    read_metrics,
    relu_outputs,
    segment_phases,
    training_segments,
    weight_kl,
)


def test_dormant_fraction_by_hand():
    # Layer 1: mean |h| per neuron = [1, 1, 1, 0.05] → scores [1.29, 1.29, 1.29, 0.065]:
    # one dormant.
    h1 = torch.tensor([[1.0, -1.0, 1.0, 0.05], [1.0, 1.0, -1.0, -0.05]])
    # Layer 2: all equal → none dormant.
    h2 = torch.ones(2, 6)
    assert dormant_fraction([h1, h2], 0.1) == pytest.approx(1 / 10)
    assert dormant_fraction([h1, h2], 0.025) == 0.0
    assert dormant_fraction([torch.zeros(3, 4)], 0.1) == 1.0  # a dead layer is all dormant


def test_relu_outputs_are_the_hidden_activations():
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(3, 5), nn.ReLU(), nn.Linear(5, 4), nn.ReLU(), nn.Linear(4, 1))
    x = torch.randn(7, 3)
    h = relu_outputs(net, x)
    assert [t.shape for t in h] == [(7, 5), (7, 4)]
    torch.testing.assert_close(h[0], torch.relu(net[0](x)))


def test_weight_kl_against_the_closed_form():
    torch.manual_seed(1)
    net = nn.Sequential(nn.Linear(4, 8), nn.ReLU(), nn.Linear(8, 2))
    before = layer_gaussians(net)
    with torch.no_grad():
        for p in net.parameters():
            p.mul_(1.3).add_(0.1)
    after = layer_gaussians(net)
    want = 0.0
    for i, m in enumerate(m for m in net if isinstance(m, nn.Linear)):
        w1 = torch.cat([m.weight.reshape(-1), m.bias]).detach().double()
        w0 = (w1 - 0.1) / 1.3
        m0, v0, m1, v1 = w0.mean(), w0.var(unbiased=False), w1.mean(), w1.var(unbiased=False)
        want += float(0.5 * (math.log(v1 / v0) + (v0 + (m0 - m1) ** 2) / v1 - 1))
        assert torch.allclose(before[i], torch.stack([m0, v0]))
    assert weight_kl(before, after) == pytest.approx(want, rel=1e-6)  # w0 rebuilt from float32 w1
    assert weight_kl(after, after) == 0.0


def test_policy_kl_against_the_closed_form():
    m0, s0 = torch.tensor([[0.0, 1.0]]), torch.tensor([[0.0, math.log(2.0)]])
    m1, s1 = torch.tensor([[1.0, 1.0]]), torch.tensor([[0.0, 0.0]])
    # dim 1: KL(N(0,1)||N(1,1)) = 0.5; dim 2: KL(N(1,4)||N(1,1)) = 0.5 (ln 1/4 + 4 - 1) = 0.8069
    want = 0.5 + 0.5 * (math.log(0.25) + 4 - 1)
    assert policy_kl((m0, s0), (m1, s1)) == pytest.approx(want)


def synthetic(kind: str) -> tuple[np.ndarray, np.ndarray]:
    steps = np.arange(1, 201) * 1000.0
    x = steps / steps[-1]
    rng = np.random.default_rng(0)
    noise = 10 ** rng.normal(0, 0.03, len(x))
    if kind == "rise-fall":  # memorisation to a peak at 30% of training, then reorganisation
        log_tr = 5 + 1.5 * np.exp(-(((x - 0.3) / 0.12) ** 2)) - 0.5 * x
    elif kind == "rising":
        log_tr = 5 + 1.5 * x
    else:  # flat
        log_tr = np.full_like(x, 5.0)
    return steps, 10**log_tr * noise


def test_phase_analysis_finds_the_primacy_bias_peak():
    steps, trace = synthetic("rise-fall")
    result = phase_analysis(steps, trace)
    assert result["present"] is True
    assert abs(result["peak_step"] - 0.3 * 200_000) < 10_000
    assert result["window"] == phase_window(200) == 21 and result["order"] == 2
    assert result["max_slope_per_step"] > 0 > result["min_slope_per_step"]
    for kind in ("rising", "flat"):
        assert phase_analysis(*synthetic(kind))["present"] is False, kind


def test_a_rapid_rise_early_in_the_run_is_found():
    """SAC's critic on cheetah-run at 10^5 steps: up two decades in the first 7 of 95 rows,
    down 0.4 by 40,000 steps, back up 0.15 by the end. A window of half the run fits one
    parabola through the rise: it puts the peak at 31,000 and misses the pattern; the
    default window, a tenth of the points, finds both."""
    steps = np.arange(6, 101) * 1000.0
    rise = np.minimum(steps - 5000.0, 7000.0) / 7000.0
    fall = np.clip((steps - 12000.0) / 28000.0, 0.0, 1.0)
    back = np.clip((steps - 40000.0) / 60000.0, 0.0, 1.0)
    noise = np.random.default_rng(0).normal(0, 0.04, len(steps))
    trace = 10 ** (2.2 + 2.0 * rise - 0.4 * fall + 0.15 * back + noise)
    result = phase_analysis(steps, trace)
    assert result["present"] is True and result["window"] == 11
    assert 9_000 <= result["peak_step"] <= 16_000 and result["rise_decades"] > 1.5
    wide = phase_analysis(steps, trace, window=51)
    assert wide["present"] is False and wide["peak_step"] > 25_000


def test_the_default_window_is_a_tenth_of_the_points_odd_and_bounded():
    assert [phase_window(n) for n in (10, 95, 200, 1000)] == [5, 11, 21, 51]
    assert all(phase_window(n) % 2 == 1 for n in range(1, 600))


def test_training_segments_skip_the_warm_up_and_split_at_resets():
    steps = np.arange(1, 13) * 100.0
    data = {"step": steps, "resets": np.array([0] * 6 + [1] * 4 + [2] * 2, float)}
    segments = training_segments(data, learning_starts=300)
    assert [steps[m].tolist() for m in segments] == [
        [400, 500, 600],
        [700, 800, 900, 1000],
        [1100, 1200],
    ]
    # A rise-and-fall after learning starts is found; the warm-up's rows do not make the peak.
    trace = np.concatenate([[1e6, 1e6, 1e6], 10 ** np.sin(np.linspace(0, np.pi, 60))])
    data = {
        "step": np.arange(1, 64) * 100.0,
        "resets": np.zeros(63),
        "trace_critic": trace,
        "trace_actor": trace,
    }
    phases = segment_phases(data, learning_starts=300)
    assert len(phases["critic"]) == 1 and phases["critic"][0]["present"]
    assert phases["critic"][0]["first_step"] == 400 and phases["critic"][0]["peak_step"] > 2500
    assert phase_analysis(data["step"], trace)["peak_step"] == 100  # what all rows would say


def test_phase_analysis_with_few_points():
    result = phase_analysis(np.array([1.0, 2.0, 3.0]), np.array([1.0, 2.0, np.nan]))
    assert result["present"] is False and result["points"] == 2


def row(step: int) -> dict[str, float]:
    return {**{c: float(step) for c in COLUMNS}, "step": step, "updates": step, "resets": 0}


def test_metrics_log_truncates_to_the_checkpointed_position(tmp_path):
    log = MetricsLog(tmp_path, tensorboard=False)
    for s in (1, 2, 3, 4):
        log.write(row(s))
    log.close()
    again = MetricsLog(tmp_path, rows=2, tensorboard=False)
    again.write(row(30))
    again.close()
    lines = (tmp_path / "metrics.csv").read_text().splitlines()
    assert lines[0] == ",".join(COLUMNS) and [ln.split(",")[0] for ln in lines[1:]] == [
        "1",
        "2",
        "30",
    ]
    with pytest.raises(ValueError, match="has 3 rows but the checkpoint expects 5"):
        MetricsLog(tmp_path, rows=5, tensorboard=False)
    log = MetricsLog(tmp_path, tensorboard=False)
    with pytest.raises(KeyError, match="lacks"):
        log.write({"step": 1})
    log.close()


def test_the_metrics_schema_is_what_was_recorded_and_survives_a_change(tmp_path):
    """A name first recorded after two rows rewrites the file with that column, NaN before;
    a row without it is NaN there; a resume whose writer records other names keeps the file
    readable; TensorBoard gets the same names."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    log = MetricsLog(tmp_path, tensorboard=True)
    log.write(row(1))
    log.write(row(2))
    log.write({**row(3), "shrinks": 1.0})
    log.write(row(4))
    log.close()
    m = read_metrics(tmp_path / "metrics.csv")
    assert list(m) == [*COLUMNS, "shrinks"]
    assert np.isnan(m["shrinks"][[0, 1, 3]]).all() and m["shrinks"][2] == 1.0
    resumed = MetricsLog(tmp_path, rows=3, tensorboard=False)  # a writer of another schema
    resumed.write({**row(40), "recycled": 7.0})
    resumed.close()
    m = read_metrics(tmp_path / "metrics.csv")
    assert list(m) == [*COLUMNS, "shrinks", "recycled"] and m["step"].tolist() == [1, 2, 3, 40]
    assert np.isnan(m["shrinks"][3]) and m["recycled"].tolist()[3] == 7.0
    assert not list(tmp_path.glob(".metrics.csv.tmp"))  # the rewrite left no temporary file
    events = EventAccumulator(str(tmp_path / "tensorboard"))
    events.Reload()
    assert {"train/shrinks", "fisher/trace_critic", "time/env"} <= set(events.Tags()["scalars"])


def test_metrics_csv_ends_every_line_with_lf_and_still_reads_crlf(tmp_path):
    """One line ending (csv's default ends rows with CRLF, the header LF), after a new column
    and a resume too; a file of CRLF rows (the committed results') reads the same, and a
    resume from it writes LF throughout."""
    path = tmp_path / "metrics.csv"
    log = MetricsLog(tmp_path, tensorboard=False)
    for r in (row(1), {**row(2), "shrinks": 1.0}, row(3)):
        log.write(r)
    log.close()
    assert b"\r" not in path.read_bytes()
    resumed = MetricsLog(tmp_path, rows=2, tensorboard=False)
    resumed.write(row(30))
    resumed.close()
    assert b"\r" not in path.read_bytes()
    lf = read_metrics(path)
    path.write_bytes(path.read_bytes().replace(b"\n", b"\r\n"))
    crlf = read_metrics(path)
    assert list(crlf) == list(lf)
    assert all(np.array_equal(lf[c], crlf[c], equal_nan=True) for c in lf)
    resumed = MetricsLog(tmp_path, rows=3, tensorboard=False)
    resumed.write(row(40))
    resumed.close()
    assert b"\r" not in path.read_bytes()
    assert read_metrics(path)["step"].tolist() == [1, 2, 30, 40]


@pytest.mark.slow
def test_a_run_and_its_resume_write_metrics_csv_without_cr(tiny_config):
    from fgsf.rl.train import Trainer

    cfg = tiny_config(steps=300)
    Trainer(cfg, progress=False).run()
    path = cfg.run_dir() / "metrics.csv"
    assert b"\r" not in path.read_bytes()
    Trainer(tiny_config(steps=450), resume=True, progress=False).run()
    assert b"\r" not in path.read_bytes() and read_metrics(path)["step"].tolist() == [150, 300, 450]
