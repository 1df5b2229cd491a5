"""The method registry: one record per method, and all that the rest of fgsf asks about one.

A method is an :class:`~fgsf.rl.interventions.Intervention` subclass plus its :class:`Method`
record: its name (``--method NAME``, the run directory's METHOD), the ``TrainConfig`` fields it
reads, settings of its own (:class:`Option`, flags ``--NAME`` stored in ``config.options``),
extra checks, the counters it logs as metrics columns, and its colour in ``fgsf plot`` (a colour
cycle where it names none). Registering the record is all it takes for ``fgsf train``,
``fgsf study``, ``fgsf report`` and ``fgsf plot`` to run it::

    from fgsf.rl.interventions import Intervention
    from fgsf.rl.methods import Method, Option, register

    class ShrinkPerturb(Intervention): ...

    register(Method("shrink-perturb", ShrinkPerturb, "Ash & Adams 2020",
                    options=(Option("shrink", 0.8, "weight factor at each shrink"),),
                    counters=("shrinks",)))

A package makes its methods visible to every ``fgsf`` command, subprocesses included, with an
entry point in the group ``fgsf.methods`` naming the module that registers them.

Methods compose: ``--method reset+fgsf`` runs both interventions, in that order, in one run
(at most one of them may perturb weights, since the ``scrub_*`` diagnostics describe one noise).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import TYPE_CHECKING, Any

from fgsf.rl.interventions import (
    Composite,
    FisherScrub,
    GaussianNoise,
    Intervention,
    Reset,
)

if TYPE_CHECKING:
    from fgsf.rl.config import TrainConfig

__all__ = [
    "Method",
    "Option",
    "all_options",
    "colour_of",
    "get",
    "make_intervention",
    "names",
    "option_of",
    "parts",
    "register",
    "width_of",
]

ENTRY_POINTS = "fgsf.methods"
# Colours for methods that name none, after the thesis's own (matplotlib's tab10 minus those).
CYCLE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22")


@dataclass(frozen=True)
class Option:
    """A setting of a method's own: ``--NAME`` on the command line, ``options[NAME]`` in
    ``config.json``; its type is that of ``default``."""

    name: str
    default: float | int | str
    help: str

    def parse(self, value: Any) -> float | int | str:
        kind = type(self.default)
        if kind is float and isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str) and kind is not str:
            return kind(value)
        if type(value) is not kind:
            raise ValueError(
                f"--{self.name.replace('_', '-')} must be a {kind.__name__}, got {value!r}"
            )
        return value


@dataclass(frozen=True)
class Method:
    name: str
    intervention: Callable[[TrainConfig], Intervention]
    description: str
    settings: tuple[str, ...] = ()  # the TrainConfig fields it reads
    options: tuple[Option, ...] = ()
    check: Callable[[TrainConfig], list[str]] | None = None  # problems with a config, if any
    counters: tuple[str, ...] = ()  # metrics columns: the keys of Intervention.counters()
    perturbs: bool = False  # adds noise to weights (it fills the scrub_* diagnostics)
    colour: str | None = None
    width: float = 1.2  # its line width in fgsf plot; wider curves are drawn first


_REGISTRY: dict[str, Method] = {}
_plugins_loaded = False


def register(method: Method) -> Method:
    """Adds ``method``; ``ValueError`` when its name or an option's name is taken."""
    from fgsf.rl.config import TrainConfig, field_names

    if not method.name or "+" in method.name or "/" in method.name:
        raise ValueError(f"method name {method.name!r}: non-empty, without '+' or '/'")
    if method.name in _REGISTRY:
        raise ValueError(f"method {method.name!r} is already registered")
    taken = set(field_names()) | {o.name for m in _REGISTRY.values() for o in m.options}
    clash = sorted({o.name for o in method.options} & taken)
    if clash:
        raise ValueError(f"method {method.name!r}: option names {clash} are taken")
    unknown = sorted(set(method.settings) - set(field_names()))
    if unknown:
        raise ValueError(f"method {method.name!r}: {unknown} are not {TrainConfig.__name__} fields")
    _REGISTRY[method.name] = method
    return method


def _load_plugins() -> None:
    global _plugins_loaded
    if not _plugins_loaded:
        _plugins_loaded = True
        for ep in entry_points(group=ENTRY_POINTS):
            ep.load()  # the module registers its methods when imported


def names() -> tuple[str, ...]:
    """Every registered method, built-ins first in the thesis's order."""
    _load_plugins()
    return tuple(_REGISTRY)


def get(name: str) -> Method:
    _load_plugins()
    if name not in _REGISTRY:
        raise ValueError(f"unknown method {name!r}; registered: {', '.join(_REGISTRY)}")
    return _REGISTRY[name]


def parts(name: str) -> list[Method]:
    """The methods of a composed name (``reset+fgsf``), each registered, none twice."""
    pieces = name.split("+")
    if len(set(pieces)) != len(pieces):
        raise ValueError(f"method {name!r} names a method twice")
    found = [get(p) for p in pieces]
    if sum(m.perturbs for m in found) > 1:
        raise ValueError(
            f"method {name!r} composes {sum(m.perturbs for m in found)} methods "
            "that perturb weights; at most one may"
        )
    return found


def all_options() -> dict[str, Option]:
    """Every registered method's own options, by name (names are unique across methods)."""
    _load_plugins()
    return {o.name: o for m in _REGISTRY.values() for o in m.options}


def option_of(name: str) -> Option | None:
    """The registered option called ``name``, if any."""
    return all_options().get(name)


def make_intervention(cfg: TrainConfig) -> Intervention:
    made = [m.intervention(cfg) for m in parts(cfg.method)]
    return made[0] if len(made) == 1 else Composite(cfg, made)


def colour_of(name: str) -> str:
    """A method's plot colour: its own, its first part's for a composition, else one of a
    cycle (fixed per name, so a method keeps its colour in every figure of a study)."""
    first = _REGISTRY.get(name.split("+")[0])
    if first is not None and first.colour is not None and "+" not in name:
        return first.colour
    return CYCLE[sum(map(ord, name)) % len(CYCLE)]


def width_of(name: str) -> float:
    method = _REGISTRY.get(name)
    return method.width if method is not None else 1.2


_NOISE = ("scrub_every", "scrub", "lam", "sigma", "law", "floor", "samples", "damping", "max_std")

register(Method("sac", Intervention, "no intervention", colour="#c9a227", width=2.6))
register(
    Method(
        "reset",
        Reset,
        "Nikishin et al. 2022: a brand-new agent every --reset-every steps "
        "(and once after priming)",
        settings=("reset_every",),
        colour="#1b9e9e",
        width=2.1,
    )
)
register(
    Method(
        "fgsf",
        FisherScrub,
        "Fisher-shaped noise every --scrub-every updates",
        settings=(*_NOISE, "fisher_structure", "kfac_every", "kfac_decay", "lam_schedule"),
        perturbs=True,
        colour="#d62728",
        width=1.6,
    )
)
register(
    Method(
        "gaussian",
        GaussianNoise,
        "isotropic noise every --scrub-every updates (§5.4), "
        "or of FGSF's energy (--noise-match fgsf)",
        settings=(*_NOISE, "noise_std", "noise_match"),
        perturbs=True,
        colour="#6a3d9a",
        width=1.2,
    )
)
