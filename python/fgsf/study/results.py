"""A study's results, read from its run directories only (``STUDY/runs/VARIANT/TASK/METHOD/seedN``).

A run is *finished* when its ``summary.json`` records its configured steps; anything else is
in progress and kept apart, so a table or a curve never mixes partial runs with finished ones.
Read *at a horizon* (``load_study_dir(root, at=N)``, as the thesis reads its runs at 2×10⁵ and
5×10⁵ steps), every run is cut at step N and counts as finished there once it has reached it.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fgsf.rl import layout, methods, provenance
from fgsf.rl.config import TrainConfig
from fgsf.rl.metrics import read_metrics, training_rows
from fgsf.study.spec import LOST, RUNS

__all__ = [
    "LOST",
    "Group",
    "RunRecord",
    "area_per_step",
    "as_float",
    "curve_area",
    "dose_per_application",
    "eval_curve",
    "final_return",
    "first_above_first",
    "group_runs",
    "last_value",
    "load_study_dir",
    "moved_energy",
    "reset_drops",
    "reset_steps",
    "steps_to_fraction",
    "steps_to_return",
    "variant_key",
]


@dataclass
class RunRecord:
    variant: str
    config: TrainConfig
    metrics: dict[str, np.ndarray]
    finished: bool
    provenance: list[dict[str, Any]] = field(default_factory=list)  # fgsf.rl.provenance
    lost: Path | None = None  # the record under STUDY/lost it was read from, if it was

    @property
    def last_step(self) -> int:
        return int(self.metrics["step"][-1]) if len(self.metrics.get("step", ())) else 0


@dataclass(frozen=True, order=True)
class Group:
    """Runs that differ only by seed."""

    variant: str
    task: str
    method: str

    def label(self, variants: int) -> str:
        return self.method if variants <= 1 else f"{self.method}, {self.variant}"


def load_study_dir(root: Path, at: int | None = None, *, lost: bool = False) -> list[RunRecord]:
    """Every run directory under ``root/runs``, cut at step ``at`` when given (a run that has not
    reached it is in progress). With ``lost`` (only with ``at``), a run that has not reached
    ``at`` is read from the newest of its records under ``root/lost`` that has, and a run
    known only there is read too: a lost record is what its run logged before its checkpoints
    were left behind, so it holds that run's rows as far as they go. ``ValueError`` when there
    is no run, when ``at`` is not a step every run has (positive and at most its configured
    steps), or when ``lost`` comes without ``at``."""
    if lost and at is None:
        raise ValueError("a lost record is a run that did not finish: read it at a step (--at)")
    runs_dir = root / RUNS
    own = {
        d.relative_to(runs_dir): d
        for variant in sorted(runs_dir.glob("*"))
        for d in layout.find_runs(variant)
    }
    kept = _lost_records(root) if lost else {}
    if not own and not kept:
        raise ValueError(
            f"{root}: no run directories under {runs_dir} (is this a study directory?)"
        )
    records = []
    for name in sorted(own.keys() | kept.keys()):
        candidates = [_read_run(own[name], layout.out_of(own[name]))] if name in own else []
        candidates += [_read_run(d, runs_dir / name.parts[0], lost=d) for d in kept.get(name, [])]
        if at is None:
            records.append(candidates[0])
            continue
        cut = [_cut(r, at, r.lost or own[name]) for r in candidates]
        reached = [r for r in cut if r.finished]
        furthest = cut[0] if name in own else max(cut, key=lambda r: r.last_step)
        records.append(reached[0] if reached else furthest)
    return records


def _read_run(run_dir: Path, out: Path, lost: Path | None = None) -> RunRecord:
    cfg = TrainConfig.from_json((run_dir / layout.CONFIG).read_text())
    cfg = dataclasses.replace(cfg, out=str(out))
    metrics_path = run_dir / layout.METRICS
    metrics = read_metrics(metrics_path) if metrics_path.exists() else {}
    metrics = training_rows(metrics)  # the curves are over environment steps
    finished = layout.finished(run_dir, cfg.steps)
    return RunRecord(out.name, cfg, metrics, finished, provenance.read(run_dir), lost)


def _lost_records(root: Path) -> dict[Path, list[Path]]:
    """Each run's records under ``root/lost`` (``lost/RUN/N``), newest (largest N) first."""
    base = root / LOST
    records: dict[Path, list[Path]] = {}
    for config in base.glob(f"*/*/*/seed*/*/{layout.CONFIG}"):
        if config.parent.name.isdigit():
            records.setdefault(config.parent.parent.relative_to(base), []).append(config.parent)
    return {name: sorted(ds, key=lambda d: -int(d.name)) for name, ds in records.items()}


def _cut(r: RunRecord, at: int, run_dir: Path) -> RunRecord:
    """``r`` as it stood at step ``at``: its rows up to it, read as a run of ``at`` steps."""
    if not 0 < at <= r.config.steps:
        raise ValueError(f"--at {at} is not a step of {run_dir}, a run of {r.config.steps:,} steps")
    reached = r.last_step >= at
    steps = r.metrics.get("step")  # none in a run directory without a metrics row yet
    metrics = {} if steps is None else {k: v[steps <= at] for k, v in r.metrics.items()}
    return dataclasses.replace(
        r, config=dataclasses.replace(r.config, steps=at), metrics=metrics, finished=reached
    )


def group_runs(records: list[RunRecord]) -> dict[Group, list[RunRecord]]:
    """Finished runs by (variant, task, method), methods in registration order (the thesis's)."""
    groups: dict[Group, list[RunRecord]] = {}
    for r in records:
        if r.finished:
            groups.setdefault(Group(r.variant, r.config.task, r.config.method), []).append(r)
    order = {m: i for i, m in enumerate(methods.names())}  # others (compositions) after, by name
    return dict(
        sorted(
            groups.items(),
            key=lambda kv: (
                variant_key(kv[0].variant),
                kv[0].task,
                order.get(kv[0].method, len(order)),
                kv[0].method,
            ),
        )
    )


def as_float(value: object) -> float:
    """A number read from JSON (or a phase analysis) as a float; None and others are NaN."""
    return float(value) if isinstance(value, (int, float)) else math.nan


def variant_key(label: str) -> tuple[object, ...]:
    """Sorts ``lam=5e-09`` before ``lam=5e-06``: numeric values as numbers."""
    parts: list[object] = []
    for item in label.split(","):
        value = item.split("=", 1)[-1]
        try:
            parts.append((0, float(value), ""))
        except ValueError:
            parts.append((1, 0.0, value))
    return tuple(parts)


def eval_curve(r: RunRecord) -> tuple[np.ndarray, np.ndarray]:
    """(steps, return) at the run's evaluations: the rows at multiples of ``eval_every``."""
    steps, returns = r.metrics["step"], r.metrics["eval_return"]
    at = (steps % r.config.eval_every == 0) & np.isfinite(returns)
    return steps[at], returns[at]


def final_return(r: RunRecord) -> float:
    _, returns = eval_curve(r)
    return float(returns[-1]) if len(returns) else math.nan


def first_return(r: RunRecord) -> float:
    """The run's first evaluation return: where a run that has not learned ends below."""
    _, returns = eval_curve(r)
    return float(returns[0]) if len(returns) else math.nan


def first_above_first(r: RunRecord) -> float:
    """The first evaluation step whose return exceeds the run's first evaluation (a run in the
    collapse of an untrained quadruped never does: infinite); NaN without evaluations."""
    first = first_return(r)
    return steps_to_return(r, np.nextafter(first, math.inf)) if math.isfinite(first) else first


def curve_area(r: RunRecord) -> float:
    """The area under the evaluation curve over the steps it spans, divided by that span: the
    run's mean evaluation return over training (trapezoids between evaluations)."""
    return area_per_step(*eval_curve(r))


def area_per_step(steps: np.ndarray, returns: np.ndarray) -> float:
    """:func:`curve_area` of any evaluation curve, e.g. another implementation's."""
    if len(steps) < 2:
        return float(returns[0]) if len(returns) else math.nan
    area = np.sum(np.diff(steps) * (returns[1:] + returns[:-1]) / 2)
    return float(area / (steps[-1] - steps[0]))


def steps_to_return(r: RunRecord, target: float) -> float:
    """First evaluation step whose return reaches ``target``; infinite when none does (the
    run is censored at its horizon)."""
    steps, returns = eval_curve(r)
    reached = returns >= target
    return float(steps[np.argmax(reached)]) if reached.any() else math.inf


def steps_to_fraction(r: RunRecord, fraction: float = 0.9) -> float:
    """First evaluation step whose return reaches ``fraction`` of the run's final return."""
    final = final_return(r)
    return steps_to_return(r, fraction * final) if final > 0 else math.nan


def reset_steps(r: RunRecord) -> list[int]:
    """The steps of the run's resets after learning starts. A reset at step s acts after the
    row of step s is logged, so it shows in the next row's ``resets``: the step is that of the
    row before the count grew (s itself when reset_every is a multiple of log_every)."""
    count = r.metrics.get("resets")
    if count is None or not len(count):
        return []
    before = np.flatnonzero(np.diff(count) > 0)  # row i: the count grew by row i + 1
    return sorted({int(r.metrics["step"][i]) for i in before} - {r.config.learning_starts})


def reset_drops(r: RunRecord) -> list[float]:
    """Per reset after learning starts, how far the evaluation return fell (§5.1.1's "sharp
    drops"): the last evaluation at or before the reset minus the first one after it."""
    steps, returns = eval_curve(r)
    drops = []
    for s in reset_steps(r):
        before, after = returns[steps <= s], returns[steps > s]
        if len(before) and len(after):
            drops.append(float(before[-1] - after[0]))
    return drops


def dose_per_application(r: RunRecord, net: str) -> tuple[float, int]:
    """The run's mean dose per application on network ``net`` (:mod:`fgsf.rl.dose`) and how
    many applications it had; NaN and 0 without any (or in a run from before the dose axis)."""
    total, applied = r.metrics.get(f"dose_total_{net}"), r.metrics.get(f"applied_{net}")
    if total is None or applied is None or not len(applied) or not applied[-1] > 0:
        return math.nan, 0
    return float(total[-1] / applied[-1]), int(applied[-1])


def moved_energy(r: RunRecord, net: str) -> float:
    """Σ‖Δθ‖² over every application of the run's method to network ``net``: each metrics
    row's doses (relative to ‖θ‖², :mod:`fgsf.rl.dose`) times its ‖θ‖², the norm at the
    row's end standing in for those its applications started from. Close where ‖θ‖ moves
    little from row to row (FGSF's critic on quadruped-walk: up to 28% a row over the 7,000
    steps after learning starts, where the noise's share is small, then under 3%, and under
    1% after 10⁵ steps), not across a reset's jump; NaN without any application."""
    total, norm = r.metrics.get(f"dose_total_{net}"), r.metrics.get(f"weight_norm_{net}")
    if total is None or norm is None:
        return math.nan
    ok = np.isfinite(total) & np.isfinite(norm)
    total, norm = total[ok], norm[ok]
    if not total.size or not total[-1] > 0:
        return math.nan
    return float(np.sum(np.diff(total, prepend=0.0) * norm**2))


def last_value(r: RunRecord, column: str) -> float:
    """The column's last finite value in the run (NaN if none, or no such column)."""
    values = r.metrics.get(column, np.zeros(0))
    values = values[np.isfinite(values)]
    return float(values[-1]) if values.size else math.nan


def finite_after(r: RunRecord, values: np.ndarray, step: float) -> np.ndarray:
    """The finite values of one of the run's metrics columns at the rows after ``step``."""
    values = np.asarray(values)[r.metrics["step"] > step]
    return values[np.isfinite(values)]


def update_kl(r: RunRecord, net: str) -> tuple[float, float]:
    """The run's update KL of network ``net`` after learning starts (§5.1.3's local delta): its
    median over the rows, and its 95th percentile over that median, how far its spikes rise
    above its level (1 for a flat trace); NaN for both without any (or before the column)."""
    column = r.metrics.get(f"kl_{net}")
    kl = np.zeros(0) if column is None else finite_after(r, column, r.config.learning_starts)
    if not kl.size:
        return math.nan, math.nan
    median = float(np.median(kl))
    return median, float(np.percentile(kl, 95)) / median if median > 0 else math.nan
