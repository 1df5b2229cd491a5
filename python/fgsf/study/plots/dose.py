"""The dose figure: curve area against the critic's dose per application, a line per method
and knob, the controls as labelled points."""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from fgsf.rl import methods
from fgsf.rl.methods import colour_of
from fgsf.study.controls import control_target, default_options, is_control
from fgsf.study.intervals import seed_interval
from fgsf.study.results import (
    Group,
    RunRecord,
    as_float,
    curve_area,
    dose_per_application,
)

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure as MplFigure
    from matplotlib.text import Annotation


from fgsf.study.plots.drawing import _grid, _panel_legend, _panel_styles, _save, _with_seeds
from fgsf.study.plots.panels import (
    MARKERS,
    MAX_ARMS,
    MAX_REFERENCES,
    SECOND_REFERENCE,
    _arm_name,
    _note,
    _pack,
    _setting,
    _units,
)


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
