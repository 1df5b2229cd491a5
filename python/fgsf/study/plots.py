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
import math
import re
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, TypeVar

import numpy as np

from fgsf.rl import layout, methods
from fgsf.rl.methods import colour_of, width_of
from fgsf.study.controls import control_target, default_options, is_control, top_level
from fgsf.study.intervals import MIN_BOOTSTRAP, seed_interval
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
    from matplotlib.text import Annotation

__all__ = ["FIGURES", "MAX_ARMS", "write_figures"]

T = TypeVar("T")

MAX_ARMS = 4  # arms (lines, bands, a dose figure's lines) in one panel
MAX_REFERENCES = 2  # SAC arms drawn in every panel of their task
MAX_COLUMNS = 4
ARM_STYLES = ("-", "--", "-.", ":")
REFERENCE_STYLES = (":", "-.")
# A panel's second reference (primed beside unprimed SAC, say) in a colour of its own, not a
# shade of the first's: slate, which no method has.
SECOND_REFERENCE = "#4d5d6b"
MARKERS = ("o", "s", "^", "D", "v", "P")
LEARNING_STARTS, RESET, RANDOM = "learning starts", "reset", "random policy"
MARKER_LABELS = (LEARNING_STARTS, RESET, RANDOM)
# How far above the references an arm's curve rises before it gets a panel of its own.
DIVERGES_LINEAR, DIVERGES_LOG = 100.0, 1000.0
# Curves whose order flips at this share of their evaluations or more (independent noise
# around one mean flips at half) cannot be followed through one another: such a task's
# figure gets one arm a panel beside its references.
TANGLED = 1 / 3
# The panel legends' font size, and how many characters of it a line holds.
LEGEND_SIZE, LEGEND_WRAP = 7, 34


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


# ---------------------------------------------------------------------------------------------
# Summaries over seeds


@dataclass(frozen=True)
class Curve:
    """A group's summary over seeds at the steps common to every seed (seed_interval's)."""

    steps: np.ndarray
    centre: np.ndarray
    low: np.ndarray
    high: np.ndarray
    kinds: frozenset[str]  # seed_interval's "range" and/or "bootstrap", over the steps
    runs: int

    def peak(self) -> float:
        finite = self.centre[np.isfinite(self.centre)]
        return float(finite.max()) if finite.size else math.nan


def _summarise(columns: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, set[str]]:
    """seed_interval of every column of ``columns`` (seeds × steps): centre, low, high, and
    which intervals they are."""
    out = np.full((3, columns.shape[1]), np.nan)
    kinds: set[str] = set()
    for j in range(columns.shape[1]):
        s = seed_interval(columns[:, j])
        if s["n"]:
            kinds.add(str(s["interval"]))
            out[:, j] = float(s["centre"]), float(s["low"]), float(s["high"])
    return out[0], out[1], out[2], kinds


def _aggregate(runs: list[RunRecord], fig: Figure) -> Curve:
    """The steps common to every seed and the summary over seeds there (of log10 for a log
    figure: a geometric mean)."""
    curves = [fig.curve(r) for r in runs]
    steps = curves[0][0]
    for s, _ in curves[1:]:
        steps = np.intersect1d(steps, s)
    ys = np.stack([y[np.searchsorted(s, steps)] for s, y in curves]).astype(float)
    if fig.log:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            ys = np.log10(np.where(ys > 0, ys, np.nan))
    centre, low, high, kinds = _summarise(ys)
    if fig.log:
        centre, low, high = 10**centre, 10**low, 10**high
    return Curve(steps, centre, low, high, frozenset(kinds), len(runs))


def _note(
    kinds: Iterable[str], *, log: bool = False, line: str = "line", band: str = "band"
) -> str:
    """What a panel's lines and bands are, by the intervals of seed_interval they show."""
    kinds = set(kinds) or {"range"}
    of = " of log10" if log else ""
    if kinds == {"range"}:
        return f"{line}: {'geometric mean' if log else 'mean'} of seeds; {band}: min–max"
    if kinds == {"bootstrap"}:
        return f"{line}: IQM{of} of seeds; {band}: 95% bootstrap CI"
    return (
        f"{line}: mean{of} of seeds (IQM from {MIN_BOOTSTRAP}); "
        f"{band}: min–max (95% CI from {MIN_BOOTSTRAP})"
    )


def _random_return(runs: list[RunRecord]) -> float:
    """Mean return of the training episodes that ended during the random warm-up."""
    values = [
        r.metrics["episode_return"][(r.metrics["step"] <= r.config.learning_starts)] for r in runs
    ]
    flat = np.concatenate(values) if values else np.zeros(0)
    flat = flat[np.isfinite(flat)]
    return float(flat.mean()) if flat.size else math.nan


# ---------------------------------------------------------------------------------------------
# Which arms share a panel


def _setting(method: str, cfg: Any, options: dict[str, Any], drop: Sequence[str] = ()) -> str:
    """A comparable key of a method at a configuration's settings (less the ``drop`` options)."""
    opts = {k: v for k, v in options.items() if k not in drop}
    return json.dumps([method, top_level(cfg), opts], sort_keys=True, default=str)


def _units(arms: list[T], is_control: Callable[[T, T], bool]) -> list[list[T]]:
    """``arms`` as units drawn together: an arm and the controls read against it, in the order
    of the arms (a control whose arm is not among them is a unit of its own)."""
    partner = [
        next((j for j, b in enumerate(arms) if j != i and is_control(a, b)), None)
        for i, a in enumerate(arms)
    ]
    heads: dict[int, list[T]] = {}
    for i, a in enumerate(arms):
        j = partner[i]
        if j is not None and partner[j] is None:
            heads.setdefault(j, [arms[j]]).append(a)
        else:
            heads.setdefault(i, [a])
    return [heads[i] for i in sorted(heads)]


def _pack(
    units: list[list[T]],
    capacity: int,
    alone: set[T] | None = None,
    weight: Callable[[T], float] = lambda _: 1.0,
) -> list[list[T]]:
    """Units into panels of at most ``capacity`` arms (each of ``weight``), each unit whole
    where it fits (first fit, in order); a unit too large for one panel goes over several,
    its first arm in each; an arm of ``alone`` gets a panel of its own."""
    alone = alone or set()
    capacity = max(1, capacity)

    def size(arms: list[T]) -> float:
        return sum(map(weight, arms))

    pieces: list[tuple[list[T], bool]] = []
    for unit in units:
        solo = [a for a in unit if a in alone]
        rest = [a for a in unit if a not in alone]
        pieces += [([a], True) for a in solo]
        if size(rest) <= capacity:
            pieces += [(rest, False)] if rest else []
        elif capacity == 1:
            pieces += [([a], False) for a in rest]
        else:
            head, tail = rest[0], rest[1:]
            pieces += [
                ([head, *tail[i : i + capacity - 1]], False)
                for i in range(0, len(tail), capacity - 1)
            ]
    panels: list[list[T]] = []
    closed: list[bool] = []
    for piece, lone in pieces:
        if lone:
            panels.append(piece)
            closed.append(True)
            continue
        for i, panel in enumerate(panels):
            if not closed[i] and size(panel) + size(piece) <= capacity:
                panel.extend(piece)
                break
        else:
            panels.append(list(piece))
            closed.append(False)
    return panels


def _references(here: Iterable[Group], base: str | None = None) -> list[Group]:
    """A task's references, in every panel of it: its first SAC arms, the base variant's
    first."""
    sac = sorted((g for g in here if g.method == "sac"), key=lambda g: g.variant != base)
    return sac[:MAX_REFERENCES]


def _diverging(curves: dict[Group, Curve], references: list[Group], log: bool) -> set[Group]:
    """The arms whose curve peaks far above the references' (above the arms' median peak
    where there are none): :data:`DIVERGES_LOG` times on a log axis, else
    :data:`DIVERGES_LINEAR` times."""
    peaks = {g: c.peak() for g, c in curves.items()}
    base = [peaks[g] for g in references if math.isfinite(peaks[g])]
    if not base:
        others = [p for g, p in peaks.items() if math.isfinite(p)]
        base = [float(np.median(others))] if others else []
    if not base or not max(base) > 0:
        return set()
    limit = max(base) * (DIVERGES_LOG if log else DIVERGES_LINEAR)
    return {g for g, p in peaks.items() if g not in references and p > limit}


def _crossing_rate(a: Curve, b: Curve) -> float:
    """The share of consecutive common evaluations between which ``a`` and ``b`` swap order
    (NaN under three common points)."""
    _, ia, ib = np.intersect1d(a.steps, b.steps, return_indices=True)
    gap = a.centre[ia] - b.centre[ib]
    sign = np.sign(gap[np.isfinite(gap) & (gap != 0)])
    return float(np.mean(sign[1:] != sign[:-1])) if sign.size >= 3 else math.nan


def _tangled(curves: list[Curve]) -> bool:
    """Whether the median pair of ``curves`` swaps order at :data:`TANGLED` of its
    evaluations or more."""
    rates = [_crossing_rate(a, b) for i, a in enumerate(curves) for b in curves[i + 1 :]]
    finite = [r for r in rates if math.isfinite(r)]
    return bool(finite) and float(np.median(finite)) >= TANGLED


def _task_panels(
    here: dict[Group, list[RunRecord]],
    alone: set[Group] | None = None,
    base: str | None = None,
    *,
    one_each: bool = False,
) -> list[tuple[list[Group], list[Group]]]:
    """(arms, references) of each panel of one task: the base variant's arms first; with
    ``one_each``, one arm a panel."""
    references = _references(here, base)
    arms = sorted((g for g in here if g not in references), key=lambda g: g.variant != base)
    if not arms:
        return [(references, [])]
    units = _units(arms, lambda a, b: is_control(here[a][0].config, here[b][0].config))
    capacity = 1 if one_each else MAX_ARMS - len(references)
    return [(p, references) for p in _pack(units, capacity, alone)]


# ---------------------------------------------------------------------------------------------
# Drawing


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


# ---------------------------------------------------------------------------------------------
# The small multiples, arm by arm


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


def _arm_panels(
    here: Iterable[Group], variant: str, base: str
) -> list[tuple[list[Group], list[Group]]]:
    """(own, references) of the panels of one arm of ``NAME_by_arm``: its own groups (but a
    SAC of another variant) and, in every panel, as many references as fit: SAC's, then the
    base variant's FGSF."""
    here = list(here)
    own = [g for g in here if g.variant == variant and (g.method != "sac" or variant != base)]
    references = [g for g in _references(here, base) if g not in own]
    references += [g for g in here if g not in own and g not in references and g.method == "sac"]
    references += [g for g in here if g not in own and _is_base_fgsf(g, base)]
    if len(own) >= MAX_ARMS:
        return [(chunk, references[:1]) for chunk in _pack([[g] for g in own], MAX_ARMS - 1)]
    return [(own, references[: MAX_ARMS - len(own)])]


def _by_arm_plot(
    groups: dict[Group, list[RunRecord]],
    tasks: list[str],
    variants: list[str],
    fig: Figure,
    title: str,
    curves: dict[Group, Curve] | None = None,
) -> MplFigure | None:
    """``fig`` as small multiples: a row per task, a panel per variant, its groups (solid,
    dashed) beside the task's SAC groups and the base variant's FGSF (dotted, dash-dotted).
    None when no task has more than :data:`MAX_ARMS` groups."""
    if max(sum(g.task == t for g in groups) for t in tasks) <= MAX_ARMS:
        return None
    curves = curves if curves is not None else _curves(groups, fig)
    base = _base_variant(variants)
    layout = []
    for task in tasks:
        panels = []
        # The base variant first; SAC's own variants are in every panel already.
        for variant in sorted(variants, key=lambda v: v != base):
            if any(g.task == task and g.variant == variant and g.method != "sac" for g in groups):
                here = _panel_groups(groups, task, variant, base)
                panels += [(variant, own, refs) for own, refs in _arm_panels(here, variant, base)]
        layout.append((task, panels))
    figure, axes = _grid([len(p) for _, p in layout], MAX_COLUMNS, 4.4, 4.3)
    for (task, panels), row in zip(layout, axes):
        here = {g: runs for g, runs in groups.items() if g.task == task}
        top = _returns_top(curves[g] for g in here)
        for ax, (variant, own, refs) in zip(row, panels):
            title_ = f"{task}: {variant}"
            _curve_panel(ax, own, refs, here, curves, fig, variants, title_, top=top)
    fgsf = any(_is_base_fgsf(g, base) for g in groups)
    figure.suptitle(f"{title}, arm by arm beside SAC" + (" and FGSF" if fgsf else ""), fontsize=10)
    return figure


def _by_arm_figure(
    groups: dict[Group, list[RunRecord]],
    tasks: list[str],
    variants: list[str],
    fig: Figure,
    title: str,
    out: Path,
    curves: dict[Group, Curve] | None = None,
) -> list[Path]:
    """:func:`_by_arm_plot` saved as ``NAME_by_arm``; nothing when it draws nothing."""
    figure = _by_arm_plot(groups, tasks, variants, fig, title, curves)
    return [] if figure is None else _save(figure, out, f"{fig.name}_by_arm")


# ---------------------------------------------------------------------------------------------
# The phase analysis and the plasticity diagnostics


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


# ---------------------------------------------------------------------------------------------
# The dose figure


def _method(name: str) -> methods.Method | None:
    """The registered record of ``name``; None for a composition (``reset+fgsf``)."""
    return methods.get(name) if name in methods.names() else None


def _knobs(method: str) -> dict[str, str]:
    """The method's dose knobs (:attr:`~fgsf.rl.methods.Method.knobs`): its points at other
    values of these settings make one line; by setting, the symbol its labels use."""
    record = _method(method)
    return dict(record.knobs) if record else {}


def _line_names(method: str) -> dict[str, Callable[[Any], str | None]]:
    record = _method(method)
    return dict(record.line_names) if record else {}


def _line_of(g: Group, runs: list[RunRecord]) -> tuple[str, str]:
    """(method, line label) of a group's point in the dose figure: the method and the
    settings its record's ``line_names`` name (FGSF with the shrink; fisher-sp selecting
    otherwise, which is another control, not another dose; the Gaussian matched to FGSF).
    The figure adds any other setting that differs between the method's lines."""
    options, names = runs[0].config.options, _line_names(g.method)
    named = [names[k](v) for k, v in options.items() if k in names]
    return g.method, ", ".join([g.method, *(n for n in named if n)])


def _arm_name(g: Group, variants: int) -> str:
    """A group's name: its method, and its variant where the study has several and it is not
    the method's name (the dose study's ``reset``)."""
    return g.method if g.variant == g.method else g.label(variants)


def _knob_text(method: str, options: dict[str, Any]) -> str:
    return ", ".join(f"{symbol}={options.get(k)}" for k, symbol in _knobs(method).items())


@dataclass
class DosePoint:
    x: float
    summary: dict[str, float | int | str]  # seed_interval of the runs' curve areas
    knob: str  # the knob's value(s), as its annotation
    order: tuple[float, ...]


@dataclass(eq=False)
class DoseItem:
    """One arm of a dose panel: a method's line over its knob, a point of a method that acts
    once, or a band across for one that does not act (SAC)."""

    kind: str  # "line", "once" or "band"
    method: str
    label: str
    setting: str
    config: Any  # a run's, for which arm it is a control of
    group: Group
    points: list[DosePoint] = field(default_factory=list)
    seeds: set[int] = field(default_factory=set)
    control: str = ""  # what makes it a control of another arm ("inverse", "matched to fgsf")


def _control_text(cfg: Any) -> str:
    """The settings that make a run of ``cfg`` a control (:func:`control_target`), as its
    line labels name them; empty for any other run."""
    record = _method(cfg.method)
    if control_target(cfg) is None or record is None:
        return ""
    named = (record.line_names[k](cfg.options.get(k)) for k in record.controls)
    return ", ".join(t for t in named if t)


def _dose_items(
    groups: dict[Group, list[RunRecord]], task: str
) -> tuple[list[DoseItem], list[DoseItem]] | None:
    """(references, arms) of a task's dose panels; None when no method acts more than once."""

    def dose(runs: list[RunRecord]) -> tuple[float, float]:
        per_run = [dose_per_application(r, "critic") for r in runs]
        return float(np.mean([d for d, _ in per_run])), float(np.mean([n for _, n in per_run]))

    here = {g: runs for g, runs in groups.items() if g.task == task}
    doses = {g: dose(runs) for g, runs in here.items()}
    if not any(n > 1 for _, n in doses.values()):
        return None
    lines: dict[str, DoseItem] = {}
    once: list[DoseItem] = []
    bands: list[DoseItem] = []
    variants = len({g.variant for g in groups})
    for g, runs in here.items():
        x, applications = doses[g]
        cfg = runs[0].config
        summary = seed_interval([curve_area(r) for r in runs])
        knob = tuple(_knobs(g.method))
        point = DosePoint(
            x,
            summary,
            _knob_text(g.method, cfg.options),
            tuple(as_float(cfg.options.get(k)) for k in knob),
        )
        setting = _setting(g.method, cfg, cfg.options, knob)
        if applications > 1 and x > 0:
            item = lines.setdefault(
                setting,
                DoseItem(
                    "line",
                    g.method,
                    _line_of(g, runs)[1],
                    setting,
                    cfg,
                    g,
                    control=_control_text(cfg),
                ),  # fmt: skip
            )
            item.points.append(point)
            item.seeds.add(len(runs))
        else:
            name = _arm_name(g, variants)
            kind = "once" if math.isfinite(x) and x > 0 else "band"
            item = DoseItem(
                kind, g.method, name, setting, cfg, g, [point], {len(runs)}, _control_text(cfg)
            )
            (bands if kind == "band" else once).append(item)

    # Settings beside the knob that differ between the task's lines (of one method, for its
    # options; where not the method's default) name them.
    def varying(settings: list[dict[str, Any]]) -> list[str]:
        named = {k for m in methods.names() for k in _line_names(m)}
        keys = sorted({k for s in settings for k in s} - named)
        return [k for k in keys if len({str(s.get(k)) for s in settings}) > 1]

    parsed = {key: json.loads(key) for key in lines}
    tops = varying([p[1] for p in parsed.values()])
    for key, item in lines.items():
        mine = [p[2] for p in parsed.values() if p[0] == item.method]
        top, opts = parsed[key][1], parsed[key][2]
        defaults = default_options(item.method)
        named = [f"{k}={top[k]}" for k in tops] + [
            f"{k}={opts.get(k)}"
            for k in varying(mine)
            if k not in defaults or json.dumps(defaults[k], default=str) != json.dumps(opts.get(k))
        ]
        item.label = ", ".join([item.label, *named])
        item.points.sort(key=lambda p: p.order)  # by the knob: dose need not follow it
        if len(item.points) == 1:  # no line: the arm's own name says its knob
            item.label = _arm_name(item.group, variants)
            item.points[0].knob = ""
    order = {m: i for i, m in enumerate(m for m in methods.names() if _knobs(m))}
    ordered = sorted(
        lines.values(), key=lambda i: (order.get(i.method, len(order)), -len(i.points), i.label)
    )
    references = [b for b in bands if b.method == "sac"][:MAX_REFERENCES]
    arms = ordered + [b for b in bands if b not in references] + once
    return references, arms


def _labels_apart(ax: Axes, labels: list[tuple[float, float, str, Any]]) -> list[Annotation]:
    """Annotate each (x, y, text, colour) where its text overlaps no other label, no point and
    no error bar of the panel (the first of offsets growing around the point that is free;
    else the one that overlaps least). The figure's layout must be final."""
    from matplotlib.transforms import Bbox

    figure = ax.get_figure()
    assert figure is not None
    renderer = figure.canvas.get_renderer()  # type: ignore[attr-defined]
    frame = ax.get_window_extent(renderer)
    pad = 2.0
    scale = figure.dpi / 72.0
    m = 5.0 * scale  # half a marker's or an error bar's cap's width
    obstacles: list[Bbox] = []
    for line in ax.get_lines():
        xy = line.get_transform().transform(np.asarray(line.get_xydata(), float))
        xy = xy[np.isfinite(xy).all(axis=1)]
        if line.get_marker() not in (None, "None", "", " "):  # type: ignore[arg-type]
            obstacles += [Bbox.from_extents(px - m, py - m, px + m, py + m) for px, py in xy]
        if line.get_linestyle() not in ("None", "", " ") and len(xy) > 1:
            obstacles += _along(xy, step=3.0 * scale)
    for collection in ax.collections:  # error bars
        for seg in getattr(collection, "get_segments", lambda: [])():
            (x0, y0), (x1, y1) = ax.transData.transform(np.asarray(seg))
            obstacles.append(Bbox.from_extents(min(x0, x1) - 2, min(y0, y1), max(x0, x1) + 2,
                                               max(y0, y1)))  # fmt: skip
    placed: list[Bbox] = []
    out = []
    offsets = [
        (dx * k, dy * k, ha, va)
        for k in (1.0, 2.2, 3.6, 5.0, 7.0)
        for dx, dy, ha, va in (
            (5, 3, "left", "bottom"),
            (5, -3, "left", "top"),
            (-5, 3, "right", "bottom"),
            (-5, -3, "right", "top"),
            (0, 6, "center", "bottom"),
            (0, -6, "center", "top"),
            (6, 0, "left", "center"),
            (-6, 0, "right", "center"),
        )
    ]
    for x, y, text, colour in labels:
        best: tuple[float, Any, Bbox] | None = None
        for dx, dy, ha, va in offsets:
            ann = ax.annotate(text, (x, y), xytext=(dx, dy), textcoords="offset points",
                              fontsize=6.5, color=colour, ha=ha, va=va)  # fmt: skip
            box = ann.get_window_extent(renderer).padded(pad * scale)
            overlap = sum(_area(box, o) for o in [*placed, *obstacles])
            outside = box.width * box.height - _area(box, frame)
            cost = overlap + 10 * outside
            if best is None or cost < best[0]:
                if best is not None:
                    best[1].remove()
                best = (cost, ann, box)
            else:
                ann.remove()
            if cost == 0:
                break
        assert best is not None
        best[1].set_in_layout(False)
        placed.append(best[2])
        out.append(best[1])
    return out


def _along(xy: np.ndarray, step: float) -> list[Any]:
    """Small boxes every ``step`` display units along the polyline ``xy``: where a label
    would sit on a line."""
    from matplotlib.transforms import Bbox

    boxes = []
    for (x0, y0), (x1, y1) in zip(xy[:-1], xy[1:]):
        n = max(1, int(math.hypot(x1 - x0, y1 - y0) / step))
        for t in np.linspace(0.0, 1.0, n + 1):
            x, y = x0 + t * (x1 - x0), y0 + t * (y1 - y0)
            boxes.append(Bbox.from_extents(x - 1.5, y - 1.5, x + 1.5, y + 1.5))
    return boxes


def _area(a: Any, b: Any) -> float:
    w = min(a.x1, b.x1) - max(a.x0, b.x0)
    h = min(a.y1, b.y1) - max(a.y0, b.y0)
    return max(0.0, w) * max(0.0, h)


def _interval_text(items: Iterable[DoseItem]) -> set[str]:
    return {str(p.summary["interval"]) for i in items for p in i.points if p.summary["n"]}


def _dose_plot(
    groups: dict[Group, list[RunRecord]], tasks: list[str], study: str
) -> MplFigure | None:
    """Curve area against the critic's mean dose per application, a row per task: a line per
    method and its settings through its knob's values (FGSF across λ, S&P across (α, p), ReDo
    across τ, the matched Gaussian across λ; a fisher-sp that selects otherwise is a control of
    fisher-sp, a point of its own beside it, never a dose), a point for a method that acts once
    a run (a reset when priming ends), SAC's bands across (its first two in every panel). At
    most :data:`MAX_ARMS` of these a panel, a method's controls beside it; the panels of a task
    share its limits (the area is on the returns' 0–1000 scale), never an axis. None unless
    some method acts more than once."""
    layout = []
    for task in tasks:
        items = _dose_items(groups, task)
        if items is None:
            continue
        references, arms = items
        units = _units(arms, lambda a, b: is_control(a.config, b.config, tuple(_knobs(b.method))))
        # A line over a knob takes a panel's room; a point (a control, a method acting once)
        # sits beside the lines it is read against.
        panels = _pack(units, MAX_ARMS - len(references), weight=lambda i: len(i.points) > 1)
        layout.append((task, references, arms, panels))
    if not layout:
        return None
    figure, axes = _grid([len(p) for *_, p in layout], 2, 5.4, 4.7)
    annotations: list[tuple[Axes, list[tuple[float, float, str, Any]]]] = []
    for (task, references, arms, panels), row in zip(layout, axes):
        everything = [*references, *arms]
        xs = [p.x for i in everything for p in i.points if i.kind != "band"]
        lows = [float(p.summary["low"]) for i in everything for p in i.points]
        highs = [float(p.summary["high"]) for i in everything for p in i.points]
        lows = [v for v in lows if math.isfinite(v)] or [0.0]
        highs = [v for v in highs if math.isfinite(v)] or [1000.0]
        finite_x = [x for x in xs if math.isfinite(x) and x > 0]
        # From 0, on the returns' own scale: a panel zoomed to its points' range would make a
        # gap of a few seeds look like a finding.
        ylim = (0.0, max(max(highs), 0.0) * 1.08 or 1000.0)
        xlim = (min(finite_x) / 2.0, max(finite_x) * 2.0) if finite_x else None
        for i, (ax, panel) in enumerate(zip(row, panels)):
            one = sum(len(item.points) for item in panel if item.kind != "band") == 1
            labels = _dose_panel(ax, panel, references, one_point=one)
            annotations.append((ax, labels))
            ax.set_ylim(*ylim)
            if xlim is not None and not one:
                ax.set_xlim(*xlim)
            methods = ", ".join(dict.fromkeys(item.method for item in panel))
            ax.set_title(task if len(panels) == 1 else f"{task} ({i + 1}/{len(panels)}): "
                         f"{methods}", fontsize=9)  # fmt: skip
            _panel_legend(ax)
    figure.suptitle(f"Return against dose: study {study}", fontsize=10)
    figure.canvas.draw()  # the layout, so that the labels are placed where they will be
    figure.set_layout_engine("none")
    for ax, labels in annotations:
        _labels_apart(ax, labels)
    return figure


def _dose_panel(
    ax: Axes, panel: list[DoseItem], references: list[DoseItem], *, one_point: bool = False
) -> list[tuple[float, float, str, Any]]:
    """One dose panel's arms and references; the labels of its points, to place. With
    ``one_point`` (a single arm's single point) there is no dose axis: the point stands alone,
    its dose written beside it."""
    lines = [item for item in panel if item.kind != "band" and len(item.points) > 1]
    line_styles, ref_styles = _panel_styles(len(lines), len(references))
    style = dict(zip(map(id, lines), line_styles))
    labels = []
    kinds = _interval_text([*panel, *references])
    band = "min–max" if kinds <= {"range"} else "95% CI"
    for i, (item, ls) in enumerate(zip(references, ref_styles)):
        s = item.points[0].summary
        colour = SECOND_REFERENCE if i == 1 else colour_of(item.method)
        ax.axhspan(float(s["low"]), float(s["high"]), color=colour, alpha=0.16, lw=0, zorder=0)
        ax.axhline(float(s["centre"]), color=colour, lw=1.6, ls=ls, zorder=1,
                   label=_with_seeds(f"{item.label} (band: {band})", item.seeds))  # fmt: skip
    for k, item in enumerate(panel):
        colour = colour_of(item.method)
        if item.kind == "band":
            s = item.points[0].summary
            ax.axhspan(float(s["low"]), float(s["high"]), color=colour, alpha=0.16, lw=0)
            ax.axhline(float(s["centre"]), color=colour, lw=1.4, ls="--",
                       label=_with_seeds(f"{item.label} (band: {band})", item.seeds))  # fmt: skip
            continue
        pts = item.points
        knobs = ", ".join(_knobs(item.method).values())
        if item.kind == "once":
            name = f"{item.label} (acts once)"
        elif len(pts) > 1 and knobs:
            name = f"{item.label} across {knobs}"
        else:
            name = item.label
        centre = [float(p.summary["centre"]) for p in pts]
        err = [
            [c - float(p.summary["low"]) for c, p in zip(centre, pts)],
            [float(p.summary["high"]) - c for c, p in zip(centre, pts)],
        ]
        xs = [1.0] if one_point else [p.x for p in pts]
        ax.errorbar(
            xs,
            centre,
            yerr=err,
            color=colour,
            marker=MARKERS[k % len(MARKERS)],
            ms=5,
            lw=1.5,
            capsize=3,
            ls=style.get(id(item), "none"),
            label=_with_seeds(name, item.seeds),
        )
        if one_point:
            labels.append((1.0, centre[0], f"dose {pts[0].x:.2g} a scrub", colour))
        elif len(pts) > 1:
            labels += [(p.x, c, p.knob, colour) for p, c in zip(pts, centre) if p.knob]
        elif item.control:  # a control beside its arm's line says which it is
            labels.append((pts[0].x, centre[0], item.control, colour))
    if one_point:
        ax.set_xlim(0.0, 2.0)
        ax.set_xticks([])
        ax.set_xlabel("one setting, so no dose axis", fontsize=8)
    else:
        ax.set_xscale("log")
        ax.set_xlabel("critic's dose per application, Σ‖Δθ‖² / ‖θ‖² (mean over seeds)", fontsize=8)
    ax.set_ylabel(
        "curve area (mean return over training)\n" + _note(kinds, line="marker", band="bar"),
        fontsize=7.5,
    )
    ax.grid(alpha=0.3)
    return labels


def _dose_figure(
    groups: dict[Group, list[RunRecord]], tasks: list[str], study: str, out: Path
) -> list[Path]:
    figure = _dose_plot(groups, tasks, study)
    return [] if figure is None else _save(figure, out, "dose_response", tight=True)


# ---------------------------------------------------------------------------------------------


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
