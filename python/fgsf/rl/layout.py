"""The run directory, in one place: where a run lives, how to read one back, when it is finished.

A run of ``--out OUT`` lives in ``OUT/TASK/METHOD/seedN`` (TASK: :func:`task_folder`) and
holds ``config.json`` (written first), ``provenance.json`` (:mod:`fgsf.rl.provenance`),
``metrics.csv``, ``tensorboard/``, ``checkpoints/`` and, once it reached its steps,
``summary.json``. No file holds the
directory's own path: a run directory can be moved or committed as it is. Nothing else
records a run, so everything that reads runs asks this module.
"""

from __future__ import annotations

import json
from pathlib import Path

__all__ = [
    "CONFIG",
    "METRICS",
    "PROVENANCE",
    "SUMMARY",
    "find_runs",
    "finished",
    "out_of",
    "run_dir",
    "summary_steps",
    "task_folder",
]

CONFIG, METRICS, SUMMARY = "config.json", "metrics.csv", "summary.json"
PROVENANCE = "provenance.json"


def run_dir(out: str | Path, task: str, method: str, seed: int) -> Path:
    return Path(out) / task_folder(task) / method / f"seed{seed}"


def task_folder(task: str) -> str:
    """The one path component of ``task``: a Gymnasium id's namespace (``gym:ns/Env-v0``)
    joined by ``+`` (``gym:ns+Env-v0``), since a run lives three folders below ``OUT``."""
    return task.replace("/", "+")


def out_of(directory: Path) -> Path:
    """The ``OUT`` a run directory lives under (wherever it has been moved to), relative where
    ``directory`` is and names it: a study's runs, resumed as ``runs/...`` from the study
    directory, then write no path of the machine in their messages."""
    if len(directory.parts) < 3 or ".." in directory.parts:
        directory = directory.resolve()
    return directory.parents[2]


def find_runs(out: Path) -> list[Path]:
    """Every run directory under ``out`` (those holding a ``config.json``), sorted."""
    return sorted(p.parent for p in out.glob(f"*/*/seed*/{CONFIG}"))


def summary_steps(directory: Path) -> int | None:
    """The steps ``summary.json`` records, or None where the run has not written one."""
    path = directory / SUMMARY
    return int(json.loads(path.read_text())["steps"]) if path.exists() else None


def finished(directory: Path, steps: int) -> bool:
    """A run is finished when its summary records at least ``steps`` (it may have been
    extended since: a summary of fewer steps is a run in progress)."""
    done = summary_steps(directory)
    return done is not None and done >= steps
