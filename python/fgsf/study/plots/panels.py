"""What a figure is and which arms share its panels: the figures (:data:`FIGURES`), the
summaries over seeds, and the packing of a task's arms into panels (references, controls,
diverging and tangled arms)."""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, TypeVar

import numpy as np

from fgsf.study.controls import is_control, top_level
from fgsf.study.intervals import MIN_BOOTSTRAP, seed_interval
from fgsf.study.results import (
    Group,
    RunRecord,
    eval_curve,
)

if TYPE_CHECKING:
    pass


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


def _base_variant(variants: list[str]) -> str:
    return "default" if "default" in variants else variants[0]


def _arm_name(g: Group, variants: int) -> str:
    """A group's name: its method, and its variant where the study has several and it is not
    the method's name (the dose study's ``reset``)."""
    return g.method if g.variant == g.method else g.label(variants)
