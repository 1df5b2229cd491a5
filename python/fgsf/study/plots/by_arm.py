"""The small multiples, arm by arm: a panel per task and variant, its own arms beside SAC and
the base variant's FGSF, for a task with more arms than one panel holds."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

from fgsf.study.results import (
    Group,
    RunRecord,
)

if TYPE_CHECKING:
    from matplotlib.figure import Figure as MplFigure


from fgsf.study.plots.drawing import _curve_panel, _curves, _grid, _returns_top, _save
from fgsf.study.plots.panels import (
    MAX_ARMS,
    MAX_COLUMNS,
    Curve,
    Figure,
    _base_variant,
    _pack,
    _references,
)

# What every arm's panel of a ``NAME_by_arm`` figure is read against: each of SAC's variants
# (primed, unprimed, another head: every claim's reference) and the base variant's FGSF (the
# method whose controls and settings the other arms are).
REFERENCE = "fgsf"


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
