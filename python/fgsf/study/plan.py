"""From a study and the command line's choices to the runs to execute: the axes it narrows, the
settings it fixes in every run, and the torch threads each run gets.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from fgsf.study.runner import usable_cpus
from fgsf.study.spec import RUN_AXES, Study, StudyRun

__all__ = ["narrow", "plan", "threads_per_run"]


def narrow(
    study: Study,
    *,
    tasks: list[str] | None = None,
    methods: list[str] | None = None,
    seeds: int | None = None,
    steps: int | None = None,
    overrides: dict[str, Any] | None = None,
) -> Study:
    """``study`` with its tasks, methods (arms keep theirs that remain), seeds 0..seeds-1 or
    steps replaced where given, and ``overrides`` set in every run; an override of a grid
    axis fixes that axis."""
    study = dataclasses.replace(study, overrides=dict(study.overrides), grid=dict(study.grid))
    if tasks:
        study.tasks = tuple(tasks)
        kept = []
        for arm in study.arms:  # an arm of chosen tasks keeps those that remain, if any
            left = tuple(t for t in arm.tasks if t in tasks)
            if left or not arm.tasks:
                kept.append(dataclasses.replace(arm, tasks=left))
        study.arms = tuple(kept)
    if methods:
        study.methods = tuple(methods)
        arms = [
            dataclasses.replace(a, methods=tuple(m for m in a.methods if m in methods))
            for a in study.arms
        ]
        study.arms = tuple(a for a in arms if a.methods)
    if seeds is not None:
        study.seeds = tuple(range(seeds))
    if steps is not None:
        study.steps = steps
    given = {k: v for k, v in (overrides or {}).items() if k not in RUN_AXES}
    study.overrides.update(given)
    for k in set(given) & set(study.grid):
        del study.grid[k]
    return study


def threads_per_run(
    backend: str,
    *,
    workers: int | None = None,
    cpus_per_run: float = 1.0,
    gpus_per_run: float = 0.0,
) -> int:
    """Local workers share the machine's cores evenly; a Ray task gets its CPUs."""
    if backend == "local":
        workers = workers or usable_cpus()
        if workers < 1:
            raise ValueError(f"--workers must be >= 1, got {workers}")
        return max(1, usable_cpus() // workers)
    if cpus_per_run <= 0 or gpus_per_run < 0:
        raise ValueError("--cpus-per-run must be > 0 and --gpus-per-run >= 0")
    return max(1, int(cpus_per_run))


def plan(study: Study, out: Path, threads: int | None) -> list[StudyRun]:
    """The study's runs under ``out`` (made absolute: Ray workers run elsewhere), each with
    ``threads`` torch threads (None: as the study sets them)."""
    runs = study.runs(out.resolve())
    if threads is None:
        return runs
    return [
        dataclasses.replace(r, config=dataclasses.replace(r.config, torch_threads=threads))
        for r in runs
    ]
