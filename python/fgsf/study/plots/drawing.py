"""Drawing a figure's panels: colours, line styles, markers, legends, a task's grid of panels
and the learning-curve figure itself, and saving as PNG and PDF."""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from fgsf.rl.methods import colour_of, width_of
from fgsf.study.results import (
    Group,
    RunRecord,
    reset_steps,
)

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure as MplFigure


from fgsf.study.plots.panels import (
    ARM_STYLES,
    LEARNING_STARTS,
    LEGEND_SIZE,
    LEGEND_WRAP,
    MARKER_LABELS,
    MARKERS,
    MAX_COLUMNS,
    RANDOM,
    REFERENCE_STYLES,
    RESET,
    SECOND_REFERENCE,
    Curve,
    Figure,
    _aggregate,
    _arm_name,
    _base_variant,
    _diverging,
    _note,
    _random_return,
    _references,
    _tangled,
    _task_panels,
)


def _colour(group: Group, variants: list[str]) -> tuple[float, float, float]:
    """The method's colour, lighter for a later variant of a grid axis."""
    from matplotlib.colors import to_rgb

    i = variants.index(group.variant) if group.variant in variants else 0
    lighten = 0.5 * i / max(1, len(variants) - 1)
    r, g, b = (c + (1.0 - c) * lighten for c in to_rgb(colour_of(group.method)))
    return (r, g, b)


def _panel_styles(arms: int, references: int) -> tuple[list[str], list[str]]:
    """The line styles of a panel's arms and of its references, all different: references
    dotted and dash-dotted, arms solid, dashed, then what is left."""
    refs = list(REFERENCE_STYLES[:references])
    free = [s for s in ARM_STYLES if s not in refs]
    refs += free[arms:][: references - len(refs)]
    return free[:arms], refs


def _thousands(ax: Axes) -> None:
    from matplotlib.ticker import FuncFormatter

    ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: f"{x / 1000:g}"))
    ax.set_xlabel("environment steps (thousands)", fontsize=8)


def _markers(ax: Axes, runs: list[RunRecord]) -> None:
    """Learning start (grey) and every run's resets after it (teal, :func:`reset_steps`),
    dashed, each named once in the legend."""
    starts = sorted({r.config.learning_starts for r in runs})
    for i, x in enumerate(starts):
        label = LEARNING_STARTS if i == 0 else "_nolegend_"
        ax.axvline(x, color="0.45", ls=(0, (5, 3)), lw=1.0, zorder=0.5, label=label)
    resets = sorted({s for r in runs for s in reset_steps(r)} - set(starts))
    for i, x in enumerate(resets):
        label = RESET if i == 0 else "_nolegend_"
        ax.axvline(x, color=colour_of("reset"), ls=(0, (2, 2)), lw=1.0, zorder=0.5, label=label)


def _with_seeds(name: str, seeds: set[int]) -> str:
    """A curve's label: its name and how many seeds its summary is over (a range over
    points)."""
    if not seeds:
        return name
    low, high = min(seeds), max(seeds)
    count = str(low) if low == high else f"{low}–{high}"
    return f"{name} ({count} seed{'' if high == 1 else 's'})"


def _wrap(label: str, width: int = LEGEND_WRAP) -> str:
    """A legend label over lines of at most ``width`` characters where it can break (after a
    comma or at a space)."""
    lines: list[str] = []
    for token in re.split(r"(?<=,)|(?= \()", label):
        if lines and len(lines[-1]) + len(token) <= width:
            lines[-1] += token
        else:
            lines.append(token.lstrip() if lines else token)
    return "\n".join(lines)


def _panel_legend(ax: Axes) -> None:
    """The panel's own legend, below its x label, its arms first and the markers last."""
    from matplotlib.transforms import ScaledTranslation

    handles, labels = ax.get_legend_handles_labels()
    if not labels:
        return
    order = sorted(range(len(labels)), key=lambda i: labels[i] in MARKER_LABELS)
    handles, labels = [handles[i] for i in order], [_wrap(labels[i]) for i in order]
    longest = max(len(line) for lab in labels for line in lab.split("\n"))
    ncol = 2 if longest <= LEGEND_WRAP * 0.75 and len(labels) > 2 else 1
    figure = ax.get_figure()
    assert figure is not None
    below = ScaledTranslation(0, -0.42, figure.dpi_scale_trans)  # under the ticks and x label
    ax.legend(
        handles,
        labels,
        loc="upper center",
        bbox_to_anchor=(0.5, 0.0),
        bbox_transform=ax.transAxes + below,
        ncol=ncol,
        frameon=False,
        fontsize=LEGEND_SIZE,
        handlelength=3.2,
    )


def _row_legend(ax: Axes, axes: Sequence[Axes], anchor: tuple[float, float] = (1.03, 0.5)) -> None:
    """One legend for a row of panels that show the same arms, right of ``ax``."""
    entries: dict[str, Any] = {}
    for a in axes:
        for h, lab in zip(*a.get_legend_handles_labels()):
            entries.setdefault(lab, h)
    if entries:
        labels = sorted(entries, key=lambda lab: lab in MARKER_LABELS)
        ax.legend(
            [entries[lab] for lab in labels],
            [_wrap(lab) for lab in labels],
            loc="upper left" if anchor[1] >= 1 else "center left",
            bbox_to_anchor=anchor,
            frameon=False,
            fontsize=LEGEND_SIZE + 1,
            handlelength=3.2,
        )


def _log_if_apart(ax: Axes, curves: Iterable[Curve], fig: Figure) -> bool:
    """A linear panel whose positive curves' peaks are over a hundredfold apart goes log."""
    if fig.log or fig.returns:
        return False
    cs = list(curves)
    finite = [c.centre[np.isfinite(c.centre)] for c in cs]
    if not finite or any(not f.size or f.min() <= 0 for f in finite):
        return False
    peaks = [float(f.max()) for f in finite]
    if max(peaks) > 100 * min(peaks):
        ax.set_yscale("log")
        return True
    return False


def _draw(
    ax: Axes, g: Group, c: Curve, colour: Any, ls: str, marker: str | None, label: str, i: int
) -> None:
    """A group's summary over seeds: its line (with sparse markers) and band."""
    every = max(1, len(c.steps) // 8)
    lw = width_of(g.method)
    ax.plot(
        c.steps,
        c.centre,
        color=colour,
        ls=ls,
        lw=lw,
        marker=marker,
        ms=5,
        markevery=(min(len(c.steps) - 1, i * every // 4), every) if len(c.steps) else None,
        label=_with_seeds(label, {c.runs}),
        zorder=2 + 1 / lw,
    )
    ax.fill_between(c.steps, c.low, c.high, color=colour, alpha=0.14, lw=0, zorder=1)


def _curve_panel(
    ax: Axes,
    arms: list[Group],
    references: list[Group],
    runs: dict[Group, list[RunRecord]],
    curves: dict[Group, Curve],
    fig: Figure,
    variants: list[str],
    title: str,
    *,
    legend: bool = True,
    top: float = 1000.0,
) -> None:
    """One panel: ``arms`` (solid, dashed, …, a marker each) beside ``references`` (dotted,
    dash-dotted), the markers, the axes (returns from 0 to ``top``) and (with ``legend``)
    the panel's own legend."""
    arm_styles, ref_styles = _panel_styles(len(arms), len(references))
    drawn: list[tuple[Group, str, str | None]] = [
        (g, ls, MARKERS[i]) for i, (g, ls) in enumerate(zip(arms, arm_styles))
    ]
    drawn += [(g, ls, None) for g, ls in zip(references, ref_styles)]
    for i, (g, ls, marker) in enumerate(drawn):
        colour = SECOND_REFERENCE if g in references[1:2] else _colour(g, variants)
        _draw(ax, g, curves[g], colour, ls, marker, _arm_name(g, len(variants)), i)
    here = [g for g, _, _ in drawn]
    everyone = [r for g in here for r in runs[g]]
    _markers(ax, everyone)
    if fig.returns:
        ax.set_ylim(0, top)
        rnd = _random_return(everyone)
        if math.isfinite(rnd):
            ax.axhline(rnd, color="0.2", ls="--", lw=0.9, label=RANDOM, zorder=0.5)
    went_log = _log_if_apart(ax, (curves[g] for g in here), fig)
    ylabel = fig.ylabel + (" (log scale)" if went_log else "")
    kinds = {k for g in here for k in curves[g].kinds}
    ax.set_ylabel(f"{ylabel}\n{_note(kinds, log=fig.log)}", fontsize=7.5)
    ax.set_title(title, fontsize=9)
    _thousands(ax)
    if fig.log:
        ax.set_yscale("log")
    ax.grid(alpha=0.3)
    if legend:
        _panel_legend(ax)


def _grid(
    counts: list[int], cols: int, width: float, height: float
) -> tuple[MplFigure, list[list[Axes]]]:
    """A figure with a row (or rows) of panels per task, ``counts[i]`` panels for task i; the
    axes of each task's panels."""
    import matplotlib.pyplot as plt

    cols = max(1, min(cols, max(counts, default=1)))
    rows = [max(1, math.ceil(n / cols)) for n in counts]
    figure, axes = plt.subplots(
        sum(rows),
        cols,
        figsize=(width * cols, height * sum(rows) + 0.5),
        squeeze=False,
        layout="constrained",
    )
    per_task, top = [], 0
    for n, k in zip(counts, rows):
        cells = list(axes[top : top + k].flat)
        per_task.append(cells[:n])
        for ax in cells[n:]:
            ax.set_visible(False)
        top += k
    return figure, per_task


def _panel_title(task: str, arms: list[Group], i: int, n: int) -> str:
    if n == 1:
        return task
    methods = list(dict.fromkeys(g.method for g in arms))
    return f"{task} ({i + 1}/{n}): {', '.join(methods)}"


def _curves(groups: dict[Group, list[RunRecord]], fig: Figure) -> dict[Group, Curve]:
    return {g: _aggregate(runs, fig) for g, runs in groups.items()}


def _returns_top(curves: Iterable[Curve]) -> float:
    """The top of a task's return axes: its highest band, rounded up to 100, at most 1000
    (the same in every panel of the task, so that they read against each other)."""
    highs = [float(np.nanmax(c.high)) for c in curves if np.isfinite(c.high).any()]
    return float(min(1000, max(100, 100 * math.ceil(1.04 * max(highs, default=1000) / 100))))


def _curve_plot(
    groups: dict[Group, list[RunRecord]],
    tasks: list[str],
    variants: list[str],
    fig: Figure,
    title: str,
    curves: dict[Group, Curve] | None = None,
) -> MplFigure:
    """``fig`` over every task: a row of panels per task, at most :data:`MAX_ARMS` arms
    each (:func:`_task_panels`), one where the task's curves tangle (:func:`_tangled`), an
    arm that diverges alone beside the references."""
    curves = curves if curves is not None else _curves(groups, fig)
    base = _base_variant(variants)
    layout = []
    for task in tasks:
        here = {g: runs for g, runs in groups.items() if g.task == task}
        references = _references(here, base)
        alone = (
            set() if fig.returns else _diverging({g: curves[g] for g in here}, references, fig.log)
        )
        one_each = _tangled([curves[g] for g in here])
        layout.append((task, here, _task_panels(here, alone, base, one_each=one_each)))
    figure, axes = _grid([len(p) for _, _, p in layout], MAX_COLUMNS, 4.4, 4.3)
    for (task, here, panels), row in zip(layout, axes):
        top = _returns_top(curves[g] for g in here)
        for i, (ax, (arms, references)) in enumerate(zip(row, panels)):
            title_ = _panel_title(task, arms, i, len(panels))
            _curve_panel(ax, arms, references, here, curves, fig, variants, title_, top=top)
    figure.suptitle(title, fontsize=10)
    return figure


def _save(figure: MplFigure, out: Path, name: str, *, tight: bool = False) -> list[Path]:
    """Writes ``figure`` as PNG and PDF; ``tight``: cropped to what is drawn (a figure whose
    layout was fixed before its legends grew)."""
    import matplotlib.pyplot as plt

    paths = []
    for ext in ("png", "pdf"):
        path = out / f"{name}.{ext}"
        # No creation date in a PDF: the same runs give the same file.
        metadata = {"CreationDate": None} if ext == "pdf" else None
        figure.savefig(path, dpi=130, metadata=metadata, bbox_inches="tight" if tight else None)
        paths.append(path)
    plt.close(figure)
    return paths
