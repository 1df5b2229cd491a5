"""One writer per directory, and entry points that say what is missing."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import run_cli, start_training, wait_for_checkpoint
from fgsf.rl.config import to_flags
from fgsf.rl.process import DirectoryLock, DirectoryLocked


def test_a_second_lock_is_refused_with_the_holders_pid(tmp_path: Path) -> None:
    first = DirectoryLock(tmp_path / "d", "run directory")
    with pytest.raises(DirectoryLocked, match=rf"run directory is in use by process {os.getpid()}"):
        DirectoryLock(tmp_path / "d", "run directory")
    first.release()
    DirectoryLock(tmp_path / "d", "run directory").release()  # free again


def test_a_killed_holder_leaves_no_stale_lock(tmp_path: Path) -> None:
    code = (
        "import sys, time; from pathlib import Path; from fgsf.rl.process import DirectoryLock; "
        "lock = DirectoryLock(Path(sys.argv[1]), 'run directory'); print('held', flush=True); "
        "time.sleep(60)"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code, str(tmp_path)], stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout is not None and proc.stdout.readline().strip() == "held"
    with pytest.raises(DirectoryLocked, match=f"process {proc.pid}"):
        DirectoryLock(tmp_path, "run directory")
    proc.send_signal(signal.SIGKILL)
    proc.communicate()
    DirectoryLock(tmp_path, "run directory").release()


@pytest.mark.slow
def test_resume_while_the_run_is_training_is_refused(tiny_config) -> None:
    cfg = tiny_config(steps=100_000, checkpoint_every=150)
    proc = start_training(cfg)
    wait_for_checkpoint(cfg, proc)
    try:
        second = run_cli("train", "--resume", str(cfg.run_dir()))
        assert second.returncode == 2
        assert f"run directory is in use by process {proc.pid}" in second.stderr
        assert proc.poll() is None, "the first run must go on"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    resumed = run_cli("train", "--resume", str(cfg.run_dir()), "--steps", "450")
    assert resumed.returncode == 0, resumed.stderr  # SIGKILL left no stale lock


def test_a_second_study_on_one_directory_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "study"
    with DirectoryLock(out, "study directory"):
        second = run_cli("study", "priming", "--out", str(out), "--seeds", "1", "--steps", "100")
    assert second.returncode == 2
    assert f"study directory is in use by process {os.getpid()}" in second.stderr
    assert not (out / "runs").exists(), "the refused study must start nothing"


def without(module: str, *argv: str) -> subprocess.CompletedProcess[str]:
    """``fgsf ARGV`` in a process where ``module`` cannot be imported."""
    code = (
        f"import sys; sys.modules[{module!r}] = None; from fgsf.cli import main; sys.exit(main())"
    )
    return subprocess.run(
        [sys.executable, "-c", code, *argv], capture_output=True, text=True, timeout=120
    )


def test_study_on_ray_without_ray_says_what_to_install(tmp_path: Path) -> None:
    out = without("ray", "study", "priming", "--out", str(tmp_path / "s"), "--backend", "ray")
    assert out.returncode == 2, out.stderr
    assert "needs Ray, which is not installed: pip install 'fgsf[ray]'" in out.stderr
    assert "Traceback" not in out.stderr


def test_train_without_dm_control_says_what_to_install(tiny_config) -> None:
    out = without("dm_control", "train", *to_flags(tiny_config(steps=150)))
    assert out.returncode == 2, out.stderr
    assert "dm_control is not installed; this command needs pip install 'fgsf[rl]'" in out.stderr
    assert "Traceback" not in out.stderr
