"""The phase analysis (the thesis's Fig. 4.1) and the plasticity diagnostics."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from fgsf.rl import layout
from fgsf.rl.methods import colour_of
from fgsf.study.results import (
    Group,
    RunRecord,
    as_float,
)

if TYPE_CHECKING:
    from matplotlib.figure import Figure as MplFigure


from fgsf.study.plots.drawing import _curve_panel, _curves, _grid, _row_legend, _save, _thousands
from fgsf.study.plots.panels import (
    Figure,
    _base_variant,
    _column,
    _diverging,
    _references,
    _task_panels,
)


def _phase_plot(groups: dict[Group, list[RunRecord]], tasks: list[str], study: str) -> MplFigure:
    """Thesis Fig. 4.1, a row per task: the first SAC run's (else the first run's) critic
    log Tr(F) after learning starts with its Savitzky–Golay fit and peak, and ΔTr(F)."""
    from fgsf.rl.metrics import phase_analysis, savgol_fit

    figure, axes = _grid([2] * len(tasks), 2, 5.0, 3.1)
    for (top, bottom), task in zip(axes, tasks):
        candidates = [runs for g, runs in groups.items() if g.task == task]
        sac = [runs for g, runs in groups.items() if g.task == task and g.method == "sac"]
        run = (sac or candidates)[0][0]
        m = run.metrics
        keep = m["step"] > run.config.learning_starts
        fit = savgol_fit(m["step"][keep], m["trace_critic"][keep])
        title = f"{task} ({run.config.method}, seed {run.config.seed})"
        colour = colour_of(run.config.method)
        if fit is not None:
            steps, log_trace, smooth, slope, w = fit
            top.plot(steps, log_trace, ".", ms=3, color="0.55", label="log10 Tr(F), each row")
            fit_label = f"Savitzky–Golay fit ({w} points, order 2)"
            top.plot(steps, smooth, color=colour, lw=1.6, label=fit_label)
            bottom.plot(steps, slope * 1000, color=colour, lw=1.4)
            result = phase_analysis(m["step"][keep], m["trace_critic"][keep])
            title += ": rise and fall " + ("present" if result["present"] else "absent")
            for key, style, label in (
                ("peak_step", "--", "peak of the fit"),
                ("boundary_step", ":", "phase boundary (ΔTr(F) < 0 from here)"),
            ):
                if result.get(key) is not None:
                    for ax in (top, bottom):
                        ax.axvline(
                            as_float(result[key]),
                            color="k",
                            ls=style,
                            lw=1.0,
                            label=label if ax is top else None,
                        )
        top.set_title(title, fontsize=9)
        bottom.set_title(f"{task}: the fit's slope", fontsize=9)
        bottom.axhline(0, color="0.5", lw=0.8)
        top.set_ylabel(
            "log10 Tr(F) of the critic\npoints: one run; line: its fit (no band)", fontsize=8
        )
        bottom.set_ylabel(
            "ΔTr(F) (decades / 1k steps)\nline: the fit's slope (no band)", fontsize=8
        )
        for ax in (top, bottom):
            ax.grid(alpha=0.3)
            _thousands(ax)
        _row_legend(bottom, [top, bottom])
    figure.suptitle(
        f"The critic's Fisher trace and its phases: study {study} (thesis Fig. 4.1)", fontsize=10
    )
    return figure


def _phase_figure(
    groups: dict[Group, list[RunRecord]], tasks: list[str], study: str, out: Path
) -> list[Path]:
    return _save(_phase_plot(groups, tasks, study), out, "phase_analysis")


# The plasticity diagnostics (fgsf.rl.metrics), one panel each per network.
PLASTICITY = (
    ("erank", "effective rank of the features", False),
    ("srank", "stable rank of the features", False),
    ("weight_norm", "weight norm ‖θ‖", False),
    ("init_distance", "distance from the weights built ‖θ − θ₀‖", False),
    ("grad_norm", "gradient norm ‖∇θ‖ (log scale)", True),
)
SHORT = {
    "erank": "effective rank",
    "srank": "stable rank",
    "weight_norm": "weight norm",
    "init_distance": "distance from init",
    "grad_norm": "gradient norm",
}
NETWORKS = ("critic", "actor")


def _plasticity_plot(
    groups: dict[Group, list[RunRecord]], variants: list[str], task: str, study: str
) -> MplFigure | None:
    """One task's plasticity diagnostics over steps: a panel per measure, a row per network
    and set of at most :data:`MAX_ARMS` arms (an arm that diverges on any measure in a set of
    its own), a legend per set; None for runs from before these columns."""
    groups = {g: runs for g, runs in groups.items() if "erank_critic" in runs[0].metrics}
    if not groups:
        return None
    figs = {
        (net, name): Figure(name, label, label, _column(f"{name}_{net}", learning=True), log=log)
        for net in NETWORKS
        for name, label, log in PLASTICITY
    }
    curves = {key: _curves(groups, f) for key, f in figs.items()}
    base = _base_variant(variants)
    references = _references(groups, base)
    alone = set().union(*(_diverging(curves[key], references, f.log) for key, f in figs.items()))
    sets = _task_panels(groups, alone, base)
    figure, rows = _grid([len(PLASTICITY)] * (len(NETWORKS) * len(sets)), len(PLASTICITY), 3.4, 3.2)
    for s, (arms, refs) in enumerate(sets):
        for n, net in enumerate(NETWORKS):
            row = rows[s * len(NETWORKS) + n]
            for ax, (name, _, _) in zip(row, PLASTICITY):
                what = f"{net}: {SHORT[name]}"
                what = f"({s + 1}/{len(sets)}) {what}" if len(sets) > 1 else what
                key = (net, name)
                _curve_panel(
                    ax, arms, refs, groups, curves[key], figs[key], variants, what, legend=False
                )
            if n == 0:
                _row_legend(row[-1], row, anchor=(1.04, 1.0))
    figure.suptitle(f"Plasticity diagnostics: study {study}, {task}", fontsize=10)
    return figure


def _plasticity_figure(
    groups: dict[Group, list[RunRecord]], variants: list[str], task: str, study: str, out: Path
) -> list[Path]:
    figure = _plasticity_plot(groups, variants, task, study)
    return [] if figure is None else _save(figure, out, f"plasticity_{layout.task_folder(task)}")
