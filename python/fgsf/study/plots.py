"""``fgsf plot STUDY``: the thesis's figures from a study's finished runs, as PNG and PDF.

Each figure has one panel per task; each curve is one method (and variant) with its mean over
seeds and min–max shading, as in the thesis. A method keeps its colour in every figure (its
record's in :mod:`fgsf.rl.methods`, the thesis's: SAC gold, reset teal, FGSF red; Gaussian
purple; a fixed colour of a cycle for methods that name none); variants of a grid axis are
lighter shades of it, and dashed, lighter meaning a larger value (the thesis's convention for λ).
Methods are drawn widest first, so a curve that coincides with another still shows under it.
Traces are averaged in log space (a geometric mean), as they span orders of magnitude. Every
panel marks learning start (dotted grey) and every reset of its runs (dotted teal);
returns are on the tasks' 0–1000 scale with the random policy's return dashed. A figure whose
task panels would hold more than four groups comes again as small multiples, ``NAME_by_arm``:
a panel per task and variant beside SAC and the base variant's FGSF. One more figure,
``phase_analysis``, is the thesis's Fig. 4.1 per task: a run's log Tr(F) with its
Savitzky–Golay fit, ΔTr(F), and the detected peak.
"""

from __future__ import annotations

import json
import math
import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from fgsf.rl.methods import colour_of, width_of
from fgsf.study.results import (
    Group,
    RunRecord,
    as_float,
    curve_area,
    dose_per_application,
    eval_curve,
    group_runs,
    load_study_dir,
    reset_steps,
    variant_key,
)

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure as MplFigure

__all__ = ["FIGURES", "write_figures"]

STYLES = ("-", "--", ":", "-.")


@dataclass(frozen=True)
class Figure:
    name: str
    title: str
    ylabel: str
    curve: Callable[[RunRecord], tuple[np.ndarray, np.ndarray]]
    log: bool = False
    returns: bool = False  # on the 0–1000 scale, with the random policy's return


def _column(
    name: str, scale: float = 1.0, *, learning: bool = False
) -> Callable[[RunRecord], tuple[np.ndarray, np.ndarray]]:
    """A metrics column over steps (with ``learning``, the rows after learning starts only)."""

    def curve(r: RunRecord) -> tuple[np.ndarray, np.ndarray]:
        keep = r.metrics["step"] > (r.config.learning_starts if learning else -1)
        return r.metrics["step"][keep], r.metrics[name][keep] * scale

    return curve


FIGURES = (
    Figure(
        "learning_curves",
        "Evaluation return",
        "return (mean over evaluation episodes)",
        eval_curve,
        returns=True,
    ),
    Figure(
        "fisher_trace_actor",
        "Actor Fisher trace Tr(F)",
        "Tr(F) (log scale)",
        _column("trace_actor", learning=True),
        log=True,
    ),
    Figure(
        "fisher_trace_critic",
        "Critic Fisher trace Tr(F)",
        "Tr(F) (log scale)",
        _column("trace_critic"),
        log=True,
    ),
    Figure(
        "update_kl_critic",
        "Critic update magnitude",
        "KL of one optimiser step (nats, log)",
        _column("kl_critic"),
        log=True,
    ),
    Figure(
        "update_kl_actor",
        "Actor update magnitude",
        "KL of one optimiser step (nats, log)",
        _column("kl_actor"),
        log=True,
    ),
    Figure(
        "dormant_critic",
        "Dormant critic neurons (τ = 0.1)",
        "dormant neurons (%)",
        _column("dormant_critic", 100.0),
    ),
    Figure(
        "dormant_actor",
        "Dormant actor neurons (τ = 0.1)",
        "dormant neurons (%)",
        _column("dormant_actor", 100.0),
    ),
    Figure(
        "cumulative_time", "Cumulative wall time", "training-loop time (s)", _column("time_total")
    ),
)

# Which thesis figure each one corresponds to, per built-in study.
THESIS = {
    "baseline": {
        "learning_curves": "5.1",
        "fisher_trace_actor": "5.2",
        "fisher_trace_critic": "5.3",
        "update_kl_critic": "5.4",
        "update_kl_actor": "5.4",
        "dormant_critic": "5.5",
        "dormant_actor": "5.5",
        "cumulative_time": "5.15",
    },
    "components": {
        "learning_curves": "5.6",
        "fisher_trace_actor": "5.7",
        "fisher_trace_critic": "5.8",
    },
    "lambda": {"learning_curves": "5.9", "fisher_trace_critic": "5.10"},
    "replay-ratio": {"learning_curves": "5.11", "fisher_trace_critic": "5.11"},
    "noise": {
        "learning_curves": "5.12",
        "fisher_trace_actor": "5.13",
        "fisher_trace_critic": "5.14",
    },
}


def _style(group: Group, variants: list[str]) -> dict[str, Any]:
    from matplotlib.colors import to_rgb

    i = variants.index(group.variant)
    lighten = 0.55 * i / max(1, len(variants) - 1)
    rgb = tuple(c + (1.0 - c) * lighten for c in to_rgb(colour_of(group.method)))
    return {"color": rgb, "linestyle": STYLES[i % len(STYLES)]}


def _aggregate(
    runs: list[RunRecord], fig: Figure
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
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
        mean, low, high = 10**mean, 10**low, 10**high
    return steps, mean, low, high


def _random_return(runs: list[RunRecord]) -> float:
    """Mean return of the training episodes that ended during the random warm-up."""
    values = [
        r.metrics["episode_return"][(r.metrics["step"] <= r.config.learning_starts)] for r in runs
    ]
    flat = np.concatenate(values) if values else np.zeros(0)
    flat = flat[np.isfinite(flat)]
    return float(flat.mean()) if flat.size else math.nan


def _thousands(ax: Axes) -> None:
    from matplotlib.ticker import FuncFormatter

    ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: f"{x / 1000:g}"))
    ax.set_xlabel("environment steps (thousands)")


def _markers(ax: Axes, runs: list[RunRecord]) -> None:
    """Learning start, and every run's resets after it (:func:`reset_steps`)."""
    starts = {r.config.learning_starts for r in runs}
    for x in starts:
        ax.axvline(x, color="0.5", ls=":", lw=1.0, zorder=0)
    for x in sorted({s for r in runs for s in reset_steps(r)} - starts):
        ax.axvline(x, color=colour_of("reset"), ls=":", lw=1.0, zorder=0)


def _with_seeds(name: str, seeds: set[int]) -> str:
    """A curve's label: its name and how many seeds its mean is over (a range over panels)."""
    if not seeds:
        return name
    low, high = min(seeds), max(seeds)
    count = str(low) if low == high else f"{low}–{high}"
    return f"{name} ({count} seed{'' if high == 1 else 's'})"


def _split_seeds(label: str) -> tuple[str, set[int]]:
    """``_with_seeds``'s inverse for one panel's label."""
    match = re.fullmatch(r"(.*) \((\d+) seeds?\)", label)
    return (match[1], {int(match[2])}) if match else (label, set())


def _legend_and_title(figure: MplFigure, axes: np.ndarray, n_tasks: int, title: str) -> None:
    """A one-line title, and one legend for all panels beside them on the right: the figure
    grows by about the legend's width, so the panels keep theirs (constrained layout places
    the legend exactly)."""
    # One entry per curve name over all panels, with the seed counts the panels have for it
    # ("sac (1–3 seeds)" where a task has fewer runs so far).
    entries: dict[str, tuple[Any, set[int]]] = {}
    for ax in axes.flat[:n_tasks]:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            name, seeds = _split_seeds(lab)
            entries.setdefault(name, (h, set()))[1].update(seeds)
    handles = [h for h, _ in entries.values()]
    labels = [_with_seeds(name, seeds) for name, (_, seeds) in entries.items()]
    # At 8 pt about 19 characters an inch, plus the line sample before each label; a second
    # column once one would run past the panels' height.
    longest = max((len(lab) for lab in labels), default=0)
    ncol = 1 if len(labels) * 0.17 < figure.get_figheight() else 2
    if labels:
        figure.set_figwidth(figure.get_figwidth() + ncol * (longest + 6) / 19)
    figure.set_layout_engine("constrained")
    figure.suptitle(title, fontsize=10)
    if labels:
        figure.legend(
            handles, labels, loc="outside right center", ncol=ncol, frameon=False, fontsize=8
        )


def _save(figure: MplFigure, out: Path, name: str) -> list[Path]:
    import matplotlib.pyplot as plt

    paths = []
    for ext in ("png", "pdf"):
        path = out / f"{name}.{ext}"
        figure.savefig(path, dpi=130)
        paths.append(path)
    plt.close(figure)
    return paths


def _phase_figure(
    groups: dict[Group, list[RunRecord]], tasks: list[str], study: str, out: Path
) -> list[Path]:
    """Thesis Fig. 4.1 per task: the first SAC run's (else the first run's) critic log Tr(F)
    after learning starts with its Savitzky–Golay fit and peak, and ΔTr(F) below."""
    import matplotlib.pyplot as plt

    from fgsf.rl.metrics import phase_analysis, savgol_fit

    figure, axes = plt.subplots(
        2, len(tasks), figsize=(4.2 * len(tasks), 5.6), squeeze=False, sharex="col"
    )
    for col, task in enumerate(tasks):
        candidates = [runs for g, runs in groups.items() if g.task == task]
        sac = [runs for g, runs in groups.items() if g.task == task and g.method == "sac"]
        run = (sac or candidates)[0][0]
        m = run.metrics
        keep = m["step"] > run.config.learning_starts
        fit = savgol_fit(m["step"][keep], m["trace_critic"][keep])
        top, bottom = axes[0, col], axes[1, col]
        title = f"{task} ({run.config.method}, seed {run.config.seed})"
        if fit is not None:
            steps, log_trace, smooth, slope, w = fit
            top.plot(steps, log_trace, ".", ms=3, color="0.55", label="log10 Tr(F) critic")
            top.plot(
                steps,
                smooth,
                color=colour_of(run.config.method),
                lw=1.6,
                label=f"Savitzky–Golay fit ({w} points, order 2)",
            )
            bottom.plot(steps, slope * 1000, color=colour_of(run.config.method), lw=1.4)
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
        bottom.axhline(0, color="0.5", lw=0.8)
        top.set_ylabel("log10 Tr(F)")
        bottom.set_ylabel("ΔTr(F) (decades / 1k steps)")
        for ax in (top, bottom):
            ax.grid(alpha=0.3)
        _thousands(bottom)
    _legend_and_title(
        figure,
        axes,
        len(tasks),
        f"The critic's Fisher trace and its phases: study {study} (thesis Fig. 4.1)",
    )
    return _save(figure, out, "phase_analysis")


# The plasticity diagnostics (fgsf.rl.metrics), one panel each per network.
PLASTICITY = (
    ("erank", "effective rank of the features", False),
    ("srank", "stable rank of the features", False),
    ("weight_norm", "weight norm ‖θ‖", False),
    ("init_distance", "distance from the weights built ‖θ − θ₀‖", False),
    ("grad_norm", "gradient norm ‖∇θ‖ (log)", True),
)


def _plasticity_figure(
    groups: dict[Group, list[RunRecord]], variants: list[str], task: str, study: str, out: Path
) -> list[Path]:
    """One task's plasticity diagnostics over steps: a row per network, a panel per measure;
    nothing for runs from before these columns."""
    import matplotlib.pyplot as plt

    groups = {g: runs for g, runs in groups.items() if "erank_critic" in runs[0].metrics}
    if not groups:
        return []
    figure, axes = plt.subplots(2, len(PLASTICITY), figsize=(3.3 * len(PLASTICITY), 5.4))
    for row, net in enumerate(("critic", "actor")):
        for col, (name, label, log) in enumerate(PLASTICITY):
            ax = axes[row, col]
            fig = Figure(name, label, label, _column(f"{name}_{net}", learning=True), log=log)
            for g, runs in sorted(groups.items(), key=lambda kv: -width_of(kv[0].method)):
                steps, mean, low, high = _aggregate(runs, fig)
                style = _style(g, variants)
                ax.plot(steps, mean, label=g.label(len(variants)), lw=width_of(g.method), **style)
                ax.fill_between(steps, low, high, color=style["color"], alpha=0.15, lw=0)
            ax.set_title(f"{net}: {label}", fontsize=9)
            _thousands(ax)
            if log:
                ax.set_yscale("log")
            ax.grid(alpha=0.3)
    _legend_and_title(figure, axes, 1, f"Plasticity diagnostics: study {study}, {task}")
    return _save(figure, out, f"plasticity_{task}")


# Settings that give a method's points a line of their own, and what each adds to the line's
# label where it is not the method's default: FGSF with the shrink; fisher-sp's controls (a
# selection other than by the Fisher is another method, not another dose of it).
LINE_SETTINGS: dict[str, Callable[[object], str | None]] = {
    "scrub_shrink": lambda on: "shrink" if on else None,
    "sp_select": lambda select: None if select in (None, "fisher") else str(select),
}


def _line_of(g: Group, runs: list[RunRecord]) -> tuple[str, str]:
    """(method, line label) of a group's point in the dose figure."""
    options = runs[0].config.options
    on = [label(options.get(s)) for s, label in LINE_SETTINGS.items()]
    return g.method, ", ".join([g.method, *(o for o in on if o)])


def _dose_figure(
    groups: dict[Group, list[RunRecord]], tasks: list[str], study: str, out: Path
) -> list[Path]:
    """Curve-area IQM with its 95% interval against the critic's mean dose per application, a
    line per method through its variants in the order of their knob (a method that inflates
    the weights can move less per application at a larger knob); methods that act at most once
    a run (none, a reset when priming ends) are bands across. A method's points with a setting
    of :data:`LINE_SETTINGS` (``scrub_shrink``, ``sp_select``) make a line of their own,
    dashed or dotted; where one method has several bands (SAC unprimed and primed, at replay
    ratio 1 and 10), that of its smallest knob is dashed. Nothing unless some method acts
    more often."""
    import matplotlib.pyplot as plt

    from fgsf.study.intervals import bootstrap_interval

    def dose(runs: list[RunRecord]) -> tuple[float, float]:
        per_run = [dose_per_application(r, "critic") for r in runs]
        return float(np.mean([d for d, _ in per_run])), float(np.mean([n for _, n in per_run]))

    doses = {g: dose(runs) for g, runs in groups.items()}
    if not any(n > 1 for _, n in doses.values()):
        return []
    figure, axes = plt.subplots(1, len(tasks), figsize=(6.0 * len(tasks), 4.2), squeeze=False)
    for ax, task in zip(axes.flat, tasks):
        lines: dict[tuple[str, str], list[tuple[float, dict[str, float], str]]] = {}
        banded = [g for g in groups if g.task == task and doses[g][1] <= 1]
        dashed = {
            (m, min((b.variant for b in banded if b.method == m), key=variant_key))
            for m in {b.method for b in banded}
            if sum(b.method == m for b in banded) > 1
        }
        for g, runs in groups.items():
            if g.task != task:
                continue
            x, applications = doses[g]
            area = bootstrap_interval([curve_area(r) for r in runs])
            if applications <= 1:
                colour = colour_of(g.method)
                shade = 0.12 if (g.method, g.variant) in dashed else 0.25
                name = (
                    g.method if g.variant in (g.method, "default") else f"{g.method}, {g.variant}"
                )
                acted = f", dose {x:.2g}" if math.isfinite(x) else ""
                ax.axhspan(area["low"], area["high"], color=colour, alpha=shade, lw=0)
                ax.axhline(
                    area["iqm"],
                    color=colour,
                    lw=1.2,
                    ls="--" if shade < 0.2 else "-",
                    label=f"{name} (band: 95% CI{acted})",
                )
            elif x > 0:
                lines.setdefault(_line_of(g, runs), []).append((x, area, g.variant))
        ranks: dict[str, int] = {}  # a method's lines so far: its plain one first (sorted)
        for (method, line), points in sorted(lines.items()):
            rank = ranks[method] = ranks.get(method, -1) + 1
            points.sort(key=lambda p: variant_key(p[2]))  # by the knob: dose need not follow it
            xs = [p[0] for p in points]
            ys = [p[1]["iqm"] for p in points]
            err = [
                [p[1]["iqm"] - p[1]["low"] for p in points],
                [p[1]["high"] - p[1]["iqm"] for p in points],
            ]
            ax.errorbar(
                xs,
                ys,
                yerr=err,
                color=colour_of(method),
                marker="o",
                ms=4,
                lw=1.4,
                capsize=3,
                ls=STYLES[rank % len(STYLES)],
                label=line,
            )
            for x, area, variant in points:
                ax.annotate(
                    variant.split(",", 1)[0] if method in ("fgsf", "gaussian") else variant,
                    (x, area["iqm"]),
                    fontsize=6,
                    xytext=(3, 3),
                    textcoords="offset points",
                    color=colour_of(method),
                )
        ax.set_xscale("log")
        ax.set_xlabel("critic's dose per application, Σ‖Δθ‖² / ‖θ‖² (mean over seeds)")
        ax.set_ylabel("curve area (IQM over seeds, 95% CI)")
        ax.set_title(task, fontsize=10)
        ax.grid(alpha=0.3)
    _legend_and_title(figure, axes, len(tasks), f"Return against dose: study {study}")
    return _save(figure, out, "dose_response")


def _draw(
    ax: Axes, g: Group, runs: list[RunRecord], fig: Figure, style: dict[str, Any], label: str
) -> None:
    """A group's mean over seeds with its min–max band."""
    steps, mean, low, high = _aggregate(runs, fig)
    ax.plot(steps, mean, label=_with_seeds(label, {len(runs)}), lw=width_of(g.method), **style)
    ax.fill_between(steps, low, high, color=style["color"], alpha=0.15, lw=0)


def _decorate(ax: Axes, here: dict[Group, list[RunRecord]], fig: Figure, title: str) -> None:
    """A panel's markers, axes, title and (for returns) the random policy's return."""
    _markers(ax, [r for runs in here.values() for r in runs])
    if fig.returns:
        ax.set_ylim(0, 1000)
        rnd = _random_return([r for runs in here.values() for r in runs])
        if math.isfinite(rnd):
            ax.axhline(rnd, color="0.3", ls="--", lw=1.0, label="random policy")
    ax.set_title(title, fontsize=10)
    ax.set_ylabel(fig.ylabel, fontsize=9)
    _thousands(ax)
    if fig.log:
        ax.set_yscale("log")
    ax.grid(alpha=0.3)


# A task panel with more groups than this also gets the figure as small multiples.
MAX_LINES = 4


# What every arm's panel of a ``NAME_by_arm`` figure is read against: each of SAC's variants
# (primed, unprimed, another head: every claim's reference) and the base variant's FGSF (the
# method whose controls and settings the other arms are).
REFERENCE = "fgsf"


def _base_variant(variants: list[str]) -> str:
    return "default" if "default" in variants else variants[0]


def _is_base_fgsf(g: Group, base: str) -> bool:
    """Whether ``g`` is the base variant's FGSF, the reference beside every arm."""
    return g.variant == base and g.method == REFERENCE


def _panel_groups(
    groups: dict[Group, list[RunRecord]], task: str, variant: str, base: str
) -> dict[Group, list[RunRecord]]:
    """One panel of a ``NAME_by_arm`` figure: the arm's own groups on ``task``, each SAC
    group there, and the base variant's FGSF there."""
    return {
        g: runs
        for g, runs in groups.items()
        if g.task == task and (g.variant == variant or g.method == "sac" or _is_base_fgsf(g, base))
    }


def _by_arm_figure(
    groups: dict[Group, list[RunRecord]],
    tasks: list[str],
    variants: list[str],
    fig: Figure,
    title: str,
    out: Path,
) -> list[Path]:
    """``fig`` as small multiples, ``NAME_by_arm``: a panel per task and variant, its groups
    beside the task's SAC groups and the base variant's FGSF (dotted), so that each panel holds
    one arm's lines and what its claim is read against. Nothing when every task's panel of the
    main figure holds at most :data:`MAX_LINES` groups."""
    import matplotlib.pyplot as plt

    if max(sum(g.task == t for g in groups) for t in tasks) <= MAX_LINES:
        return []
    base = _base_variant(variants)
    panels = [  # SAC's own variants are in every panel already
        (task, variant)
        for task in tasks
        for variant in variants
        if any(g.task == task and g.variant == variant and g.method != "sac" for g in groups)
    ]
    cols = min(4, len(panels))
    rows = math.ceil(len(panels) / cols)
    figure, axes = plt.subplots(
        rows, cols, figsize=(4.2 * cols, 3.0 * rows + 0.4), squeeze=False, sharey=True
    )
    for ax, (task, variant) in zip(axes.flat, panels):
        here = _panel_groups(groups, task, variant, base)
        for g, runs in sorted(here.items(), key=lambda kv: -width_of(kv[0].method)):
            style = _style(g, variants)
            # The references dotted, an arm's own lines solid (whatever dash its variant has
            # in the main figure), so that the arm stands out.
            if g.variant != variant:
                style["linestyle"] = ":"
            elif variant != base:
                style["linestyle"] = "-"
            _draw(ax, g, runs, fig, style, g.label(len(variants)))
        _decorate(ax, here, fig, f"{task}: {variant}")
        ax.legend(fontsize=7, frameon=False)
    for ax in axes.flat[len(panels) :]:
        ax.set_visible(False)
    fgsf = any(_is_base_fgsf(g, base) for g in groups)
    figure.suptitle(f"{title}, arm by arm beside SAC" + (" and FGSF" if fgsf else ""), fontsize=10)
    figure.set_layout_engine("constrained")
    return _save(figure, out, f"{fig.name}_by_arm")


def write_figures(root: Path, out: Path) -> list[Path]:
    """Every figure of :data:`FIGURES` and the phase figure for the study in ``root``, into
    ``out``; their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = group_runs(load_study_dir(root))
    if not groups:
        raise ValueError(f"{root}: no finished runs yet; nothing to plot")
    study_path = root / "study.json"
    study = (
        json.loads(study_path.read_text()).get("name", root.name)
        if study_path.exists()
        else root.name
    )
    tasks = sorted({g.task for g in groups})
    variants = sorted({g.variant for g in groups}, key=variant_key)
    cols = min(4, len(tasks))
    rows = math.ceil(len(tasks) / cols)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for fig in FIGURES:
        figure, axes = plt.subplots(
            rows, cols, figsize=(max(5.5, 4.2 * cols), 3.2 * rows + 0.4), squeeze=False
        )
        for ax, task in zip(axes.flat, tasks):
            here = {g: runs for g, runs in groups.items() if g.task == task}
            for g, runs in sorted(here.items(), key=lambda kv: -width_of(kv[0].method)):
                _draw(ax, g, runs, fig, _style(g, variants), g.label(len(variants)))
            _decorate(ax, here, fig, task)
        for ax in axes.flat[len(tasks) :]:
            ax.set_visible(False)
        thesis = THESIS.get(study, {}).get(fig.name)
        title = f"{fig.title}: study {study}" + (f" (cf. thesis Fig. {thesis})" if thesis else "")
        _legend_and_title(figure, axes, len(tasks), title)
        written += _save(figure, out, fig.name)
        written += _by_arm_figure(groups, tasks, variants, fig, title, out)
    written += _phase_figure(groups, tasks, study, out)
    for task in tasks:
        here = {g: runs for g, runs in groups.items() if g.task == task}
        written += _plasticity_figure(here, variants, task, study, out)
    written += _dose_figure(groups, tasks, study, out)
    return written
