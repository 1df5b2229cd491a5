"""``fgsf plot STUDY``: the thesis's figures from a study's finished runs, as PNG and PDF.

Every figure keeps to the same rules, so that it reads at a glance:

- **One task per row of panels.** A task whose panels do not fit one row takes several; no
  row and no legend holds two tasks.
- **At most** :data:`MAX_ARMS` **arms a panel**, each panel with its own legend (below it)
  and its own y-axis, never shared: an arm that diverges (the absolute law's Tr(F) and
  weights on quadruped-walk) never flattens another panel's arms, and an arm whose curve
  rises a hundredfold (on a log axis, a thousandfold) above the references' gets a panel of
  its own (a linear panel whose curves' peaks are still a hundredfold apart goes log). A
  task's panels are filled in the study's order of arms, the base variant's first: up to
  :data:`MAX_REFERENCES` SAC arms in every panel as the references (dotted, dash-dotted,
  without markers), then the other arms, each beside the controls read against it (the
  Gaussian matched to FGSF's noise, a fisher-sp that selects otherwise), solid, dashed and
  dash-dotted with a marker each. Arms of one panel so differ by line style, and by marker,
  as well as by colour (a method's, from :mod:`fgsf.rl.methods`: SAC gold, reset teal, FGSF
  red, Gaussian purple; a grid axis's larger values lighter).
  A task whose curves swap order at a third of their evaluations or more (:data:`TANGLED`:
  quadruped-walk at 10⁵ steps, where no arm has learned) gets one arm a panel beside the
  references, since lines that cross at every other point cannot be followed.
- **Every y label says what its line and band are**: over fewer than
  :data:`~fgsf.study.intervals.MIN_BOOTSTRAP` seeds the mean and the seeds' min–max, from
  there the IQM and its 95% bootstrap interval (:func:`fgsf.study.intervals.seed_interval`).
  Traces are summarised in log space (a geometric mean), as they span orders of magnitude.
- **Learning start and resets** are dashed vertical lines (grey, teal) named in the legend.
  Returns are on the tasks' 0–1000 scale (every panel of a task up to the same top, that of
  its highest band) with the random policy's return a thin dashed line across.

The figures: each of :data:`FIGURES`; for a study whose task has more than
:data:`MAX_ARMS` arms also ``NAME_by_arm``, a panel per task and variant, the arm's own
groups beside SAC and the base variant's FGSF; ``phase_analysis``, the thesis's Fig. 4.1 per
task (a run's log Tr(F) with its Savitzky–Golay fit, ΔTr(F), the detected peak);
``plasticity_TASK``, the plasticity diagnostics; ``dose_response``, curve area against the
critic's dose per application, a line per method and knob.
"""

from __future__ import annotations

import json
from pathlib import Path

from fgsf.study.plots.by_arm import _by_arm_figure
from fgsf.study.plots.diagnostics import _phase_figure, _plasticity_figure
from fgsf.study.plots.dose import _dose_figure
from fgsf.study.plots.drawing import _curve_plot, _curves, _save
from fgsf.study.plots.panels import FIGURES, MAX_ARMS, THESIS
from fgsf.study.results import group_runs, load_study_dir, variant_key

__all__ = ["FIGURES", "MAX_ARMS", "write_figures"]


def write_figures(
    root: Path, out: Path, at: int | None = None, *, lost: bool = False
) -> list[Path]:
    """Every figure of :data:`FIGURES` (and its ``_by_arm`` small multiples where a task has
    more than :data:`MAX_ARMS` arms), the phase figure, the plasticity figures and the dose
    figure for the study in ``root``, into ``out``; their paths. ``at`` and ``lost`` read the
    runs as :func:`fgsf.study.results.load_study_dir` does."""
    import matplotlib

    matplotlib.use("Agg")

    groups = group_runs(load_study_dir(root, at, lost=lost))
    if not groups:
        where = "" if at is None else f" at step {at:,}"
        raise ValueError(f"{root}: no finished runs{where} yet; nothing to plot")
    study_path = root / "study.json"
    study = (
        json.loads(study_path.read_text()).get("name", root.name)
        if study_path.exists()
        else root.name
    )
    tasks = sorted({g.task for g in groups})
    variants = sorted({g.variant for g in groups}, key=variant_key)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for fig in FIGURES:
        thesis = THESIS.get(study, {}).get(fig.name)
        title = f"{fig.title}: study {study}" + (f" (cf. thesis Fig. {thesis})" if thesis else "")
        title += "" if at is None else f", at step {at:,}"
        curves = _curves(groups, fig)
        written += _save(_curve_plot(groups, tasks, variants, fig, title, curves), out, fig.name)
        written += _by_arm_figure(groups, tasks, variants, fig, title, out, curves)
    written += _phase_figure(groups, tasks, study, out)
    for task in tasks:
        here = {g: runs for g, runs in groups.items() if g.task == task}
        written += _plasticity_figure(here, variants, task, study, out)
    written += _dose_figure(groups, tasks, study, out)
    return written
