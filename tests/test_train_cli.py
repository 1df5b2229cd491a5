"""`fgsf train` end to end on real dm-control tasks, with tiny budgets."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import run_cli, start_training, wait_for_checkpoint
from fgsf.cli import main
from fgsf.rl.config import to_flags
from fgsf.rl.metrics import COLUMNS, SCRUB_COLUMNS, TIME_COLUMNS, read_metrics
from fgsf.rl.train import Trainer


def metrics_of(run_dir: Path) -> dict[str, np.ndarray]:
    return read_metrics(run_dir / "metrics.csv")


def assert_same_metrics(a: Path, b: Path) -> None:
    """Equal row for row in every column but the wall-clock ones."""
    ma, mb = metrics_of(a), metrics_of(b)
    assert len(ma["step"]) == len(mb["step"]) > 0 and list(ma) == list(mb)
    for c in ma:
        if c not in TIME_COLUMNS:
            assert np.array_equal(ma[c], mb[c], equal_nan=True), c


@pytest.mark.slow
@pytest.mark.parametrize(
    "method", ["sac", "reset", "fgsf", "gaussian", "gaussian-matched", "shrink-perturb", "redo"]
)
def test_each_method_runs_end_to_end(tiny_config, method):
    matched = method == "gaussian-matched"
    method = "gaussian" if matched else method
    cfg = tiny_config(
        method=method,
        tensorboard=True,
        noise_match="fgsf" if matched else "none",
        sp_every=100,
        redo_every=100,
    )
    result = run_cli("train", *to_flags(cfg))
    assert result.returncode == 0, result.stderr
    run_dir = cfg.run_dir()
    assert run_dir == Path(cfg.out) / "cartpole-balance" / method / "seed0"
    assert json.loads((run_dir / "config.json").read_text())["method"] == method
    m = metrics_of(run_dir)
    own = {
        "fgsf": {"lam", *SCRUB_COLUMNS},
        "gaussian": set(SCRUB_COLUMNS),
        "shrink-perturb": {"sp_applied"},
        "redo": {"redo_recycled", "redo_fraction"},
    }.get(method, set())
    assert list(m)[: len(COLUMNS)] == list(COLUMNS) and set(list(m)[len(COLUMNS) :]) == own
    assert m["step"].tolist() == [150, 300, 450, 600, 750, 900]
    assert np.all(np.isfinite(m["trace_critic"])) and np.all(m["trace_critic"] > 0)
    assert np.all(np.isfinite(m["eval_return"][1:]))
    assert m["resets"][-1] == (1 if method == "reset" else 0)
    learning = m["step"] > cfg.learning_starts
    if method in ("fgsf", "gaussian"):
        assert m["time_scrub"][-1] > 0
        for net in ("critic", "actor"):
            capped, energy = m[f"scrub_capped_{net}"][learning], m[f"scrub_energy_{net}"][learning]
            p10, p50, p90 = (m[f"scrub_std_p{q}_{net}"][learning] for q in (10, 50, 90))
            assert np.all((capped >= 0) & (capped <= 1)) and np.all(energy > 0)
            assert np.all((0 < p10) & (p10 <= p50) & (p50 <= p90))
            if method == "gaussian":  # isotropic: one std, every weight at it
                assert np.all(capped == 1) and np.all(p10 == p90)
            else:  # the Fisher spreads the std: the relative law's default
                assert np.all(capped < 0.5) and np.all(p90 / p10 >= 2)
    else:  # a method without noise records no scrub figures at all
        assert not any(c.startswith("scrub_") for c in m)
    if method == "shrink-perturb":  # 600 updates after learning starts, one every 100
        assert m["sp_applied"][-1] == 6
    if method == "redo":
        assert m["redo_fraction"][-1] >= 0 and m["redo_recycled"][-1] >= 0
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["final_eval_return"] == pytest.approx(m["eval_return"][-1])
    assert set(summary["phases"]) == {"critic", "actor"}
    # One segment after learning starts, two with the reset at step 500.
    segments = summary["phases"]["critic"]
    assert len(segments) == (2 if method == "reset" else 1) and "window" in segments[0]
    assert segments[0]["first_step"] == 450  # the first row after learning starts (300)
    assert list((run_dir / "tensorboard").glob("events.out.tfevents.*"))
    assert f"{run_dir}: 900 steps" in result.stdout


def test_help_lists_every_flag():
    out = run_cli("train", "--help").stdout
    for flag in (
        "--task",
        "--method",
        "--replay-ratio",
        "--lam",
        "--scrub-every",
        "--scrub",
        "--fisher",
        "--reset-every",
        "--checkpoint-every",
        "--device",
        "--torch-threads",
        "--max-std",
        "--damping",
        "--resume",
    ):
        assert flag in out


@pytest.mark.parametrize("command", ["train", "ensemble", "study", "report", "plot", None])
def test_help_prints_each_percent_sign_as_one(command, capsys):
    """argparse %-formats help strings but not descriptions: neither may show a ``%%``."""
    with pytest.raises(SystemExit) as stop:
        main([command, "--help"] if command else ["--help"])
    out = capsys.readouterr().out
    assert stop.value.code == 0 and "%%" not in out
    if command == "report":
        assert "steps to 90%," in out


@pytest.mark.parametrize(
    "flags,message",
    [
        (["--task", "cheetah-fly"], "--task must be a dm-control suite task"),
        (["--method", "fisher-sp", "--sp-power", "nan"], "--sp-power must be in [-1.0, 1.0]"),
        (["--method", "fisher-sp", "--sp-power", "400"], "--sp-power must be in [-1.0, 1.0]"),
        (["--method", "fisher-sp", "--sp-floor", "0"], "--sp-floor must be in [1e-12, 1.0]"),
        (["--method", "fgsf", "--law", "absolute", "--floor", "inf"], "--floor must be finite"),
        (["--steps", "0"], "--steps must be >= 1"),
        (["--replay-ratio", "-1"], "--replay-ratio must be > 0"),
        (["--method", "fgsf", "--lam", "-1"], "lam must be finite and >= 0"),
        (["--method", "fgsf", "--max-std", "0"], "max_std must be > 0"),
        (["--gamma", "1.5"], "--gamma must be in [0, 1)"),
        (["--hidden", "0"], "--hidden must be one or more widths"),
    ],
)
def test_invalid_values_are_refused_before_any_work(tmp_path, flags, message):
    result = run_cli("train", "--out", str(tmp_path / "runs"), *flags)
    assert result.returncode == 2
    assert message in result.stderr
    assert not (tmp_path / "runs").exists()


@pytest.mark.slow
def test_existing_run_is_not_overwritten(tiny_config):
    cfg = tiny_config(steps=150)
    assert run_cli("train", *to_flags(cfg)).returncode == 0
    again = run_cli("train", *to_flags(cfg))
    assert again.returncode == 2 and "already holds a run" in again.stderr


@pytest.mark.slow
@pytest.mark.parametrize(
    "extra",
    [
        {},
        {"fisher_structure": "kfac", "kfac_every": 3, "lam_schedule": "adaptive", "scrub_every": 2},
    ],
    ids=["diag", "kfac-adaptive"],
)
def test_sigkill_at_any_moment_then_resume_equals_an_uninterrupted_run(
    tiny_config, tmp_path, extra
):
    straight = tiny_config(method="fgsf", steps=1200, checkpoint_every=200, log_every=100, **extra)
    assert run_cli("train", *to_flags(straight)).returncode == 0
    killed = tiny_config(
        method="fgsf",
        steps=1200,
        checkpoint_every=200,
        log_every=100,
        out=str(tmp_path / "killed"),
        **extra,
    )
    proc = start_training(killed)
    wait_for_checkpoint(killed, proc)
    time.sleep(random.Random(7).uniform(0.0, 1.5))  # a fixed but arbitrary moment after it
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert metrics_of(killed.run_dir())["step"].size < metrics_of(straight.run_dir())["step"].size
    resumed = run_cli("train", "--resume", str(killed.run_dir()))
    assert resumed.returncode == 0, resumed.stderr
    assert_same_metrics(straight.run_dir(), killed.run_dir())


@pytest.mark.slow
def test_sigterm_checkpoints_the_current_step(tiny_config):
    cfg = tiny_config(steps=100_000, checkpoint_every=100_000)
    env = {**os.environ, "RAYON_NUM_THREADS": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "fgsf.cli", "train", *to_flags(cfg)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    metrics = cfg.run_dir() / "metrics.csv"
    deadline = time.monotonic() + 120
    while (
        not metrics.exists() or len(metrics.read_text().splitlines()) < 3
    ) and time.monotonic() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signal.SIGTERM
    assert "stopped by SIGTERM at step" in err and f"fgsf train --resume {cfg.run_dir()}" in err
    step = int(err.split("at step ")[1].split(";")[0])
    index = json.loads((cfg.run_dir() / "checkpoints" / "LATEST.json").read_text())
    assert index[0]["step"] == step  # the step it stopped at, not the last periodic one


@pytest.mark.slow
def test_resume_extends_a_finished_run_and_refuses_other_flags(tiny_config):
    cfg = tiny_config(steps=300)
    assert run_cli("train", *to_flags(cfg)).returncode == 0
    refused = run_cli("train", "--resume", str(cfg.run_dir()), "--lam", "1e-3")
    assert refused.returncode == 2 and "only --steps may be given, not --lam" in refused.stderr
    extended = run_cli("train", "--resume", str(cfg.run_dir()), "--steps", "450")
    assert extended.returncode == 0, extended.stderr
    assert metrics_of(cfg.run_dir())["step"].tolist() == [150, 300, 450]


@pytest.mark.slow
def test_a_corrupted_newest_checkpoint_falls_back_to_the_previous_one(tiny_config, tmp_path):
    """The resume says which file is damaged and goes on from the intact previous checkpoint,
    to the metrics of an uninterrupted run; with none intact it is a clear error."""
    straight = tiny_config(steps=900, checkpoint_every=300, out=str(tmp_path / "straight"))
    assert run_cli("train", *to_flags(straight)).returncode == 0
    cfg = tiny_config(steps=600, checkpoint_every=300)
    assert run_cli("train", *to_flags(cfg)).returncode == 0
    newest = cfg.run_dir() / "checkpoints" / "step_000000600.pt"
    newest.write_bytes(newest.read_bytes()[:1000])
    result = run_cli("train", "--resume", str(cfg.run_dir()), "--steps", "900")
    assert result.returncode == 0, result.stderr
    assert f"checkpoint {newest} is corrupted" in result.stderr
    assert "step_000000300.pt (step 300) is intact" in result.stderr
    assert "resuming from step 300 instead" in result.stderr
    assert_same_metrics(straight.run_dir(), cfg.run_dir())
    for path in (cfg.run_dir() / "checkpoints").glob("*.pt"):
        path.write_bytes(path.read_bytes()[:1000])
    broken = run_cli("train", "--resume", str(cfg.run_dir()), "--steps", "1200")
    assert broken.returncode == 2 and "is corrupted or truncated" in broken.stderr


@pytest.mark.slow
def test_divergence_stops_with_the_step_and_network(tiny_config):
    # Noise of std 1e30 from the first injection (update 10, step 310) makes the next critic
    # loss infinite; the run stops there, keeping the step-300 checkpoint.
    cfg = tiny_config(method="gaussian", noise_std=1e30, scrub="critic", steps=600)
    result = run_cli("train", *to_flags(cfg))
    assert result.returncode == 1
    assert "step 311: loss of the critic is not finite" in result.stderr
    assert "the last good checkpoint" in result.stderr
    index = json.loads((cfg.run_dir() / "checkpoints" / "LATEST.json").read_text())
    assert index[0]["step"] == 300


@pytest.mark.slow
def test_trainer_in_process_matches_the_cli(tiny_config, tmp_path):
    """The library entry point and the CLI produce the same run."""
    cfg = tiny_config(steps=450)
    Trainer(cfg, progress=False).run()
    other = tiny_config(steps=450, out=str(tmp_path / "cli"))
    assert run_cli("train", *to_flags(other)).returncode == 0
    assert_same_metrics(cfg.run_dir(), other.run_dir())


@pytest.mark.slow
def test_a_run_shorter_than_one_log_interval_still_summarises(tiny_config):
    cfg = tiny_config(steps=100)
    summary = Trainer(cfg, progress=False).run()[cfg.run_dir()]
    assert summary["steps"] == 100 and summary["phases"]["critic"] == []
    assert read_metrics(cfg.run_dir() / "metrics.csv")["step"].size == 0


@pytest.mark.slow
def test_the_probe_is_drawn_afresh_from_the_buffer_at_every_row(tiny_config):
    cfg = tiny_config(steps=600)
    trainer = Trainer(cfg, progress=False)
    run = trainer.runs[0]
    drawn = []
    sample = run.buffer.sample

    def recording(size, rng, device, first=None):  # type: ignore[no-untyped-def]
        batch = sample(size, rng, device, first)
        if rng is run.diagnostics.rng and size == cfg.probe_size:
            drawn.append(batch.obs.clone())
        return batch

    run.buffer.sample = recording  # type: ignore[method-assign]
    trainer.run()
    rows = read_metrics(cfg.run_dir() / "metrics.csv")
    assert len(drawn) == rows["step"].size == 4  # one probe per row, none reused
    assert all(not torch.equal(a, b) for a, b in zip(drawn, drawn[1:]))
    # The policy KL compares consecutive rows' actors; the first row has none to compare with.
    assert np.isnan(rows["policy_kl"][0]) and np.all(rows["policy_kl"][1:] >= 0)
    learning = rows["step"] > cfg.learning_starts
    assert np.all(rows["kl_critic"][learning] > 0) and np.all(
        np.isnan(rows["kl_critic"][~learning])
    )
