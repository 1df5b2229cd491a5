"""``fgsf plot STUDY``: the thesis's figures from a study's finished runs, as PNG and PDF.

Each figure has one panel per task; each curve is one method (and variant) with its mean over
seeds and min–max shading, as in the thesis. A method keeps its colour in every figure (the
thesis's: SAC gold, reset teal, FGSF red; Gaussian purple); variants of a grid axis are
lighter shades of it, and dashed, lighter meaning a larger value (the thesis's convention for λ).
Traces are averaged in log space (a geometric mean), as they span orders of magnitude.
"""

from __future__ import annotations

import json
import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from fgsf.results import Group, RunRecord, eval_curve, group_runs, load_study_dir, variant_key

__all__ = ["COLOURS", "FIGURES", "write_figures"]

COLOURS = {"sac": "#c9a227", "reset": "#1b9e9e", "fgsf": "#d62728", "gaussian": "#6a3d9a"}
STYLES = ("-", "--", ":", "-.")


@dataclass(frozen=True)
class Figure:
    name: str
    title: str
    ylabel: str
    curve: Callable[[RunRecord], tuple[np.ndarray, np.ndarray]]
    log: bool = False


def _column(name: str, scale: float = 1.0) -> Callable[[RunRecord], tuple[np.ndarray, np.ndarray]]:
    def curve(r: RunRecord) -> tuple[np.ndarray, np.ndarray]:
        return r.metrics["step"], r.metrics[name] * scale

    return curve


FIGURES = (
    Figure("learning_curves", "Evaluation return", "return (mean over evaluation episodes)", eval_curve),
    Figure("fisher_trace_actor", "Actor Fisher trace Tr(F)", "Tr(F) (log scale)", _column("trace_actor"), log=True),
    Figure("fisher_trace_critic", "Critic Fisher trace Tr(F)", "Tr(F) (log scale)", _column("trace_critic"), log=True),
    Figure("update_kl_critic", "Critic update magnitude (local delta)", "KL between log steps (nats)",
           _column("kl_critic")),
    Figure("update_kl_actor", "Actor update magnitude (local delta)", "KL between log steps (nats)",
           _column("kl_actor")),
    Figure("dormant_critic", "Dormant critic neurons (τ = 0.1)", "dormant neurons (%)",
           _column("dormant_critic", 100.0)),
    Figure("dormant_actor", "Dormant actor neurons (τ = 0.1)", "dormant neurons (%)",
           _column("dormant_actor", 100.0)),
    Figure("cumulative_time", "Cumulative wall time", "training-loop time (s)", _column("time_total")),
)

# Which thesis figure each one corresponds to, per built-in study.
THESIS = {
    "baseline": {"learning_curves": "5.1", "fisher_trace_actor": "5.2", "fisher_trace_critic": "5.3",
                 "update_kl_critic": "5.4", "update_kl_actor": "5.4", "dormant_critic": "5.5",
                 "dormant_actor": "5.5", "cumulative_time": "5.15"},
    "components": {"learning_curves": "5.6", "fisher_trace_actor": "5.7", "fisher_trace_critic": "5.8"},
    "lambda": {"learning_curves": "5.9", "fisher_trace_critic": "5.10"},
    "replay-ratio": {"learning_curves": "5.11", "fisher_trace_critic": "5.11"},
    "noise": {"learning_curves": "5.12", "fisher_trace_actor": "5.13", "fisher_trace_critic": "5.14"},
}


def _style(group: Group, variants: list[str]) -> dict[str, object]:
    from matplotlib.colors import to_rgb

    i = variants.index(group.variant)
    lighten = 0.55 * i / max(1, len(variants) - 1)
    rgb = tuple(c + (1.0 - c) * lighten for c in to_rgb(COLOURS[group.method]))
    return {"color": rgb, "linestyle": STYLES[i % len(STYLES)]}


def _aggregate(runs: list[RunRecord], fig: Figure) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Steps common to every seed, and the mean, min and max over seeds there."""
    curves = [fig.curve(r) for r in runs]
    steps = curves[0][0]
    for s, _ in curves[1:]:
        steps = np.intersect1d(steps, s)
    ys = np.stack([y[np.searchsorted(s, steps)] for s, y in curves])
    if fig.log:
        ys = np.log10(np.where(ys > 0, ys, np.nan))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns: before the first trace
        mean, low, high = np.nanmean(ys, 0), np.nanmin(ys, 0), np.nanmax(ys, 0)
    if fig.log:
        mean, low, high = 10 ** mean, 10 ** low, 10 ** high
    return steps, mean, low, high


def write_figures(root: Path, out: Path) -> list[Path]:
    """Every figure of :data:`FIGURES` for the study in ``root``, into ``out``; their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = group_runs(load_study_dir(root))
    if not groups:
        raise ValueError(f"{root}: no finished runs yet; nothing to plot")
    study_path = root / "study.json"
    study = json.loads(study_path.read_text()).get("name", root.name) if study_path.exists() else root.name
    tasks = sorted({g.task for g in groups})
    variants = sorted({g.variant for g in groups}, key=variant_key)
    cols = min(4, len(tasks))
    rows = math.ceil(len(tasks) / cols)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for fig in FIGURES:
        figure, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows + 0.9), squeeze=False)
        for ax, task in zip(axes.flat, tasks):
            for g, runs in groups.items():
                if g.task != task:
                    continue
                steps, mean, low, high = _aggregate(runs, fig)
                style = _style(g, variants)
                ax.plot(steps, mean, label=f"{g.label(len(variants))} ({len(runs)} seeds)", lw=1.4, **style)
                ax.fill_between(steps, low, high, color=style["color"], alpha=0.18, lw=0)
            ax.set_title(task)
            ax.set_xlabel("environment steps")
            ax.set_ylabel(fig.ylabel)
            ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 3))
            if fig.log:
                ax.set_yscale("log")
            ax.grid(alpha=0.3)
        for ax in axes.flat[len(tasks):]:
            ax.set_visible(False)
        handles, labels = axes.flat[0].get_legend_handles_labels()
        for ax in axes.flat[1 : len(tasks)]:
            for h, lab in zip(*ax.get_legend_handles_labels()):
                if lab not in labels:
                    handles.append(h)
                    labels.append(lab)
        thesis = THESIS.get(study, {}).get(fig.name)
        title = f"{fig.title}: study {study}" + (f" (cf. thesis Fig. {thesis})" if thesis else "")
        figure.suptitle(title + "; mean over seeds, shaded min–max")
        figure.legend(handles, labels, loc="lower center", ncol=min(len(labels), 4), frameon=False)
        figure.tight_layout(rect=(0, 0.07 + 0.02 * math.ceil(len(labels) / 4), 1, 1))
        for ext in ("png", "pdf"):
            path = out / f"{fig.name}.{ext}"
            figure.savefig(path, dpi=130)
            written.append(path)
        plt.close(figure)
    return written
