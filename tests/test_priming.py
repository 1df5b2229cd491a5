"""Priming (Nikishin et al. 2022): updates on the first transitions only, right after learning
starts, logged, checkpointed and resumable like the rest of a run."""

from __future__ import annotations

import signal

import numpy as np
import pytest
import torch

from conftest import run_cli
from fgsf.rl.metrics import COLUMNS, TIME_COLUMNS, read_metrics, scrub_summary
from fgsf.rl.replay import ReplayBuffer
from fgsf.rl.train import RunInterrupted, Trainer
from fgsf.study.results import load_study_dir

PRIMING = {"prime_updates": 400, "prime_transitions": 50, "log_every": 150}


def test_the_buffer_samples_the_oldest_transitions_it_holds():
    buffer = ReplayBuffer(8, 1, 1)
    for i in range(11):  # wraps: it holds transitions 3..10
        buffer.add(
            np.array([i], np.float32), np.zeros(1, np.float32), 0.0, np.zeros(1, np.float32), False
        )
    batch = buffer.sample(500, np.random.default_rng(0), torch.device("cpu"), first=3)
    assert set(batch.obs[:, 0].tolist()) == {3.0, 4.0, 5.0}
    with pytest.raises(
        ValueError, match="cannot sample the first 9 transitions of a buffer holding 8"
    ):
        buffer.sample(1, np.random.default_rng(0), torch.device("cpu"), first=9)


@pytest.mark.slow
def test_priming_updates_on_the_first_transitions_only(tiny_config):
    cfg = tiny_config(method="reset", **PRIMING)
    trainer = Trainer(cfg, progress=False)
    run = trainer.runs[0]
    sample, calls = run.buffer.sample, []

    def recording(size, rng, device, first=None):  # type: ignore[no-untyped-def]
        batch = sample(size, rng, device, first)
        if rng is run.rng:
            calls.append((run.state.step, first, batch.obs))
        return batch

    run.buffer.sample = recording  # type: ignore[method-assign]
    trainer.run()
    primed = [c for c in calls if c[1] is not None]
    assert len(primed) == 400 and all(
        step == cfg.learning_starts and first == 50 for step, first, _ in primed
    )
    first_obs = torch.from_numpy(run.buffer._data["obs"][:50])
    for _, _, obs in primed:  # every sampled state is one of the first 50
        assert bool((obs[:, None, :] == first_obs[None]).all(-1).any(-1).all())
    assert all(
        first is None and step > cfg.learning_starts for step, first, _ in calls if first is None
    )
    m = read_metrics(cfg.run_dir() / "metrics.csv")
    rows = m["priming"] == 1
    assert m["step"][rows].tolist() == [300] * 3 and m["updates"][rows].tolist() == [150, 300, 400]
    # The reset method's reply: one reset when priming ends (the periodic one at step 500 follows).
    assert (
        m["resets"][rows].tolist() == [0, 0, 0] and m["resets"][~rows & (m["step"] > 300)][0] == 1
    )
    assert m["updates"][-1] == 400 + cfg.steps - cfg.learning_starts


@pytest.mark.slow
def test_a_run_stopped_in_the_middle_of_priming_resumes_exactly(tiny_config, tmp_path):
    straight = tiny_config(method="fgsf", **PRIMING)
    Trainer(straight, progress=False).run()
    stopped = tiny_config(method="fgsf", out=str(tmp_path / "stopped"), **PRIMING)
    trainer = Trainer(stopped, progress=False)
    run = trainer.runs[0]
    after_update = run.after_update

    def signal_at_250(*args, **kw):  # type: ignore[no-untyped-def]
        after_update(*args, **kw)
        if run.state.primed == 250:
            trainer.stop(signal.SIGTERM)

    run.after_update = signal_at_250  # type: ignore[method-assign]
    with pytest.raises(RunInterrupted):
        trainer.run()
    files = sorted(p.name for p in (stopped.run_dir() / "checkpoints").glob("*.pt"))
    assert files[-1] == "step_000000300_primed_000000250.pt"
    Trainer(stopped, resume=True, progress=False).run()
    a, b = (
        read_metrics(straight.run_dir() / "metrics.csv"),
        read_metrics(stopped.run_dir() / "metrics.csv"),
    )
    assert a["step"].size == b["step"].size and (a["priming"] == 1).sum() == 3
    for c in COLUMNS:
        if c not in TIME_COLUMNS:
            assert np.array_equal(a[c], b[c], equal_nan=True), c


@pytest.mark.slow
def test_study_records_leave_the_priming_rows_out_of_the_curves(tiny_config, tmp_path):
    cfg = tiny_config(
        method="fgsf", scrub_every=5, out=str(tmp_path / "study" / "runs" / "primed"), **PRIMING
    )
    summary = Trainer(cfg, progress=False).run()[cfg.run_dir()]
    (record,) = load_study_dir(tmp_path / "study")
    assert record.finished and np.all(np.diff(record.metrics["step"]) > 0)
    assert np.all(record.metrics["priming"] == 0)
    # summary.json's scrub figures are the report's: over the training rows only.
    assert summary["scrub"] == scrub_summary(record.metrics)
    everything = scrub_summary(read_metrics(cfg.run_dir() / "metrics.csv"))
    assert everything["critic"]["energy"] != summary["scrub"]["critic"]["energy"]


@pytest.mark.parametrize(
    "flags,message",
    [
        (
            ["--learning-starts", "100", "--prime-transitions", "200"],
            "--prime-transitions must be in [0, --learning-starts = 100]",
        ),
        (
            ["--learning-starts", "0", "--prime-updates", "10"],
            "--prime-updates needs 1 <= --learning-starts",
        ),
        (["--prime-updates", "-1"], "--prime-updates must be >= 0"),
    ],
)
def test_bad_priming_settings_are_refused(tmp_path, flags, message):
    result = run_cli("train", "--out", str(tmp_path / "runs"), *flags)
    assert result.returncode == 2 and message in result.stderr
