"""Atomic, verifiable checkpoints that load without unpickling arbitrary objects.

A checkpoint is one ``torch.save`` file under ``RUN/checkpoints/``, written to a temporary name,
fsynced and renamed into place; then ``LATEST.json`` (the newest few files with their SHA-256,
written the same way) points at it. Loading checks the hash and uses
``torch.load(weights_only=True)``, which admits tensors and plain containers only, so a run
directory from someone else cannot run code. A damaged newest checkpoint is an error naming it;
the previous one is kept on disk, and a resume falls back to it
(:func:`fgsf.rl.train.load_checkpoints`).
"""

from __future__ import annotations

import hashlib
import json
import os
import random
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO, TypedDict

import numpy as np
import torch

import fgsf

__all__ = [
    "FORMAT",
    "CheckpointError",
    "CorruptedCheckpoint",
    "capture_rng",
    "has_checkpoint",
    "latest_step",
    "load",
    "restore_rng",
    "save",
    "steps",
    "write_atomically",
]

KEEP = 2
# The payload's "format" field. 2: scrub diagnostics and squared step norms in the loop state,
# a fresh probe per metrics row; 3: the priming count in the loop state and the ``priming``
# metrics column; 4: one learner for one run and for K (the critic one twin-critic row, one Adam
# with per-element ages, the agent's own update generator); 5: the method's own torch and
# scrub-kernel streams and the agent's Fisher generator (fgsf 0.2.0: a method no longer draws
# from the run's streams), and the diagnostics' weights as parameter vectors (format 4 saved
# them in the rows' padded shape, which changed within it); 6: the run's experience log and the
# episode in progress's start physics, digests and marks (fgsf.rl.portable). A checkpoint of
# another format is refused, not misread.
FORMAT = "fgsf-train-6"
_INDEX = "LATEST.json"


class CheckpointError(RuntimeError):
    """A checkpoint is missing, truncated, corrupted or not a fgsf checkpoint."""


class CorruptedCheckpoint(CheckpointError):
    """A checkpoint's file does not match its recorded hash, or cannot be read."""


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomically(path: Path, write: Callable[[BinaryIO], object]) -> None:
    """Writes ``path`` through ``write`` to a temporary name, fsyncs it and renames it into
    place: a stop at any moment leaves the old file or the new one whole."""
    tmp = path.with_name(f".{path.name}.tmp")
    with tmp.open("wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


class Entry(TypedDict):
    """One checkpoint in ``LATEST.json``."""

    file: str
    sha256: str
    step: int


def _index(folder: Path) -> list[Entry]:
    path = folder / _INDEX
    if not path.exists():
        return []
    try:
        entries = json.loads(path.read_text())
        assert isinstance(entries, list) and all(
            {"file", "sha256", "step"} <= set(e) for e in entries
        )
    except (ValueError, AssertionError) as e:
        raise CheckpointError(f"{path} is not a valid checkpoint index: {e}") from e
    return entries


def has_checkpoint(run_dir: Path) -> bool:
    return bool(_index(run_dir / "checkpoints"))


def latest_step(run_dir: Path) -> int:
    """The step of the newest indexed checkpoint (0 when there is none)."""
    entries = _index(run_dir / "checkpoints")
    return int(entries[0]["step"]) if entries else 0


def capture_rng(generators: dict[str, np.random.Generator]) -> dict[str, Any]:
    """Every random state a run draws from: python's, torch's, the scrub kernel's, and the
    run's own numpy ``generators`` by name."""
    py = random.getstate()
    return {
        "python": [py[0], list(py[1]), py[2]],
        "torch": torch.get_rng_state(),
        "fgsf": list(fgsf.get_rng_state()),
        **{name: g.bit_generator.state for name, g in generators.items()},
    }


def restore_rng(saved: dict[str, Any], generators: dict[str, np.random.Generator]) -> None:
    """Puts back what :func:`capture_rng` saved."""
    random.setstate((saved["python"][0], tuple(saved["python"][1]), saved["python"][2]))
    torch.set_rng_state(saved["torch"])
    fgsf.set_rng_state(tuple(saved["fgsf"]))
    for name, g in generators.items():
        g.bit_generator.state = saved[name]


def save(
    run_dir: Path, step: int, payload: dict[str, object], *, primed: int | None = None
) -> Path:
    """Writes ``payload`` as the checkpoint of ``step`` (``primed``: of that many priming
    updates, all at one step) and keeps the newest :data:`KEEP`."""
    folder = run_dir / "checkpoints"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / (
        f"step_{step:09d}.pt" if primed is None else f"step_{step:09d}_primed_{primed:09d}.pt"
    )
    write_atomically(path, lambda f: torch.save(payload, f))
    entry: Entry = {"file": path.name, "sha256": _sha256(path), "step": step}
    entries = [entry] + [e for e in _index(folder) if e["file"] != path.name]
    kept, dropped = entries[:KEEP], entries[KEEP:]
    write_atomically(folder / _INDEX, lambda f: f.write(json.dumps(kept, indent=1).encode()))
    for e in dropped:
        (folder / str(e["file"])).unlink(missing_ok=True)
    return path


def _existing(folder: Path) -> list[Entry]:
    """The indexed checkpoints whose files exist, newest first."""
    return [e for e in _index(folder) if (folder / str(e["file"])).exists()]


def steps(run_dir: Path) -> list[int]:
    """The steps of the indexed checkpoints whose files exist, newest first."""
    return [int(e["step"]) for e in _existing(run_dir / "checkpoints")]


def load(
    run_dir: Path,
    map_location: str | torch.device = "cpu",
    *,
    step: int | None = None,
    accept: tuple[str, ...] = (FORMAT,),
) -> dict[str, Any]:
    """The newest checkpoint whose file exists (of ``step``, if given), verified, of one of the
    formats ``accept``; raises :class:`CorruptedCheckpoint` for a damaged file,
    :class:`CheckpointError` otherwise."""
    folder = run_dir / "checkpoints"
    entries = _existing(folder)
    if step is not None:
        entries = [e for e in entries if int(e["step"]) == step]
    if not entries:
        raise CheckpointError(
            f"no checkpoint in {folder}" + ("" if step is None else f" of step {step}")
        )
    path = folder / str(entries[0]["file"])
    older = [e for e in _existing(folder) if int(e["step"]) < int(entries[0]["step"])]
    hint = (
        f"; the previous checkpoint {folder / str(older[0]['file'])} (step {older[0]['step']}) "
        "is intact, and a resume falls back to it"
        if older
        else ""
    )
    if _sha256(path) != entries[0]["sha256"]:
        raise CorruptedCheckpoint(
            f"checkpoint {path} is corrupted or truncated (SHA-256 mismatch){hint}"
        )
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:
        raise CorruptedCheckpoint(f"checkpoint {path} cannot be read: {e}{hint}") from e
    if not isinstance(payload, dict) or not str(payload.get("format", "")).startswith(
        "fgsf-train-"
    ):
        raise CheckpointError(f"{path} is not a fgsf training checkpoint")
    if payload["format"] not in accept:
        raise CheckpointError(
            f"{path} was written by another version of fgsf (checkpoint format "
            f"{payload['format']!r}; fgsf {fgsf.__version__} reads {FORMAT!r}); resume it "
            "with that version"
        )
    return payload
