"""Atomic checkpoints: round trip, the newest two kept, damage reported, nothing unpickled."""

from __future__ import annotations

import pickle
import shutil
from pathlib import Path

import pytest
import torch

from conftest import run_cli
from fgsf.rl import checkpoint

FIXTURES = Path(__file__).parent / "fixtures"


def payload(step: int) -> dict[str, object]:
    return {
        "format": checkpoint.FORMAT,
        "step": step,
        "weights": torch.full((100,), float(step)),
        "nested": {"list": [1, 2.5, None], "big": 2**70},
    }


def test_round_trip_and_only_the_newest_two_kept(tmp_path):
    for step in (10, 20, 30):
        checkpoint.save(tmp_path, step, payload(step))
    files = sorted(p.name for p in (tmp_path / "checkpoints").glob("step_*.pt"))
    assert files == ["step_000000020.pt", "step_000000030.pt"]
    loaded = checkpoint.load(tmp_path)
    assert loaded["step"] == 30 and torch.equal(loaded["weights"], torch.full((100,), 30.0))
    assert loaded["nested"] == {"list": [1, 2.5, None], "big": 2**70}
    assert not list((tmp_path / "checkpoints").glob(".*tmp"))


@pytest.mark.parametrize("damage", ["truncate", "flip"])
def test_damaged_checkpoint_is_named_and_the_previous_one_survives(tmp_path, damage):
    checkpoint.save(tmp_path, 10, payload(10))
    newest = checkpoint.save(tmp_path, 20, payload(20))
    data = bytearray(newest.read_bytes())
    if damage == "truncate":
        data = data[: len(data) // 2]
    else:
        data[len(data) // 2] ^= 0xFF
    newest.write_bytes(bytes(data))
    with pytest.raises(
        checkpoint.CorruptedCheckpoint,
        match=rf"{newest.name} is corrupted.*step_000000010.pt \(step 10\) is intact",
    ):
        checkpoint.load(tmp_path)
    assert checkpoint.load(tmp_path, step=10)["step"] == 10  # what a resume falls back to
    newest.unlink()
    assert checkpoint.load(tmp_path)["step"] == 10


class Evil:
    def __reduce__(self):
        return (print, ("this must never run",))


def test_pickled_objects_are_refused(tmp_path):
    path = checkpoint.save(tmp_path, 5, payload(5))
    torch.save({"format": checkpoint.FORMAT, "evil": Evil()}, path)
    # Re-register the file's hash, as a tampered run directory would carry it.
    index = tmp_path / "checkpoints" / "LATEST.json"
    index.write_text(
        index.read_text().replace(
            index.read_text().split('"sha256": "')[1].split('"')[0], checkpoint._sha256(path)
        )
    )
    with pytest.raises(checkpoint.CheckpointError, match="cannot be read"):
        checkpoint.load(tmp_path)
    assert pickle.loads(pickle.dumps(1)) == 1


def test_missing_and_foreign_checkpoints(tmp_path):
    with pytest.raises(checkpoint.CheckpointError, match="no checkpoint"):
        checkpoint.load(tmp_path)
    checkpoint.save(tmp_path, 1, {"something": "else"})
    with pytest.raises(checkpoint.CheckpointError, match="not a fgsf training checkpoint"):
        checkpoint.load(tmp_path)
    checkpoint.save(tmp_path, 2, {"format": "fgsf-train-1"})
    with pytest.raises(checkpoint.CheckpointError, match="written by another version of fgsf"):
        checkpoint.load(tmp_path)
    (tmp_path / "checkpoints" / "LATEST.json").write_text("{nonsense")
    with pytest.raises(checkpoint.CheckpointError, match="not a valid checkpoint index"):
        checkpoint.load(tmp_path)


def test_a_format_4_run_is_refused_by_name_and_left_as_it_was(tmp_path):
    """A run written by fgsf 0.1.0 (tests/fixtures/format4: its diagnostics' critic weights in
    the padded [2, P/2] shape, its method on the run's streams) is refused before anything is
    touched, naming its format, not resumed into a crash or a mix of two versions' streams."""
    run = tmp_path / "cartpole-balance" / "fgsf" / "seed0"
    shutil.copytree(FIXTURES / "format4" / "cartpole-balance" / "fgsf" / "seed0", run)

    def files() -> dict[Path, bytes]:
        return {p: p.read_bytes() for p in run.rglob("*") if p.is_file() and p.name != ".lock"}

    before = files()
    result = run_cli("train", "--resume", str(run), "--steps", "500")
    assert result.returncode != 0
    assert "checkpoint format 'fgsf-train-4'" in result.stderr
    assert f"reads {checkpoint.FORMAT!r}" in result.stderr
    assert "Traceback" not in result.stderr
    assert files() == before
