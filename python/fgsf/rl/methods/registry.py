"""The method registry: one record per method, and all that the rest of fgsf asks about one.

A method is an :class:`~fgsf.rl.methods.base.Intervention` subclass plus its :class:`Method`
record: its name (``--method NAME``, the run directory's METHOD), its settings (a typed
:class:`~fgsf.rl.options.Options` record: flags ``--NAME``, ``config.json``'s ``options``,
defaults, help and checks), and its colour in ``fgsf plot`` (a colour cycle where it names
none). The values it records in ``metrics.csv`` are whatever its ``metrics()`` returns; its
record's ``columns`` says what each one means (the docs' metrics page reads them).
Registering the record is all it takes for ``fgsf train``, ``fgsf study``, ``fgsf report`` and
``fgsf plot`` to run it::

    from dataclasses import dataclass
    from fgsf.rl.methods import Intervention, Method, register
    from fgsf.rl.options import Options, setting

    @dataclass(frozen=True)
    class ShrinkOptions(Options):
        shrink: float = setting(0.8, "weight factor at each shrink")

    class Shrink(Intervention[ShrinkOptions]): ...

    register(Method("shrink", Shrink, "multiply every weight", options=ShrinkOptions))

A package makes its methods visible to every ``fgsf`` command, subprocesses included, with an
entry point in the group ``fgsf.methods`` naming the module that registers them.

Methods compose: ``--method reset+fgsf`` runs both interventions, in that order, in one run
(at most one of them may perturb weights, since the ``scrub_*`` diagnostics describe one noise).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from typing import TYPE_CHECKING, Any

from fgsf.rl.methods.base import (
    Composite,
    FGSFOptions,
    FisherScrub,
    GaussianNoise,
    GaussianOptions,
    Intervention,
    NoOptions,
    Reset,
    ResetOptions,
)
from fgsf.rl.methods.fisher_sp import FisherShrinkPerturb, FisherSPOptions
from fgsf.rl.methods.shrink_perturb import ReDo, ReDoOptions, ShrinkPerturb, ShrinkPerturbOptions
from fgsf.rl.metrics import SCRUB_HELP
from fgsf.rl.options import Options, Setting, settings_of

if TYPE_CHECKING:
    from fgsf.rl.config import TrainConfig

__all__ = [
    "Method",
    "all_options",
    "colour_of",
    "get",
    "make_intervention",
    "names",
    "option_of",
    "options_of",
    "owners",
    "parts",
    "register",
    "width_of",
]

ENTRY_POINTS = "fgsf.methods"
# Colours for methods that name none, after the thesis's own (matplotlib's tab10 minus those).
CYCLE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22")


@dataclass(frozen=True)
class Method:
    name: str
    intervention: Callable[[TrainConfig, Any], Intervention[Any]]  # (cfg, its options record)
    description: str
    options: type[Options] = NoOptions
    perturbs: bool = False  # adds noise to weights (it fills the scrub_* diagnostics)
    colour: str | None = None
    width: float = 1.2  # its line width in fgsf plot; wider curves are drawn first
    # The values its metrics() records, by name, with their meaning.
    columns: dict[str, str] = field(default_factory=dict)


_REGISTRY: dict[str, Method] = {}
_plugins_loaded = False


def register(method: Method) -> Method:
    """Adds ``method``; ``ValueError`` when its name is taken, or one of its settings is another
    method's under the same name but not the same field (the same type and default)."""
    if not method.name or "+" in method.name or "/" in method.name:
        raise ValueError(f"method name {method.name!r}: non-empty, without '+' or '/'")
    if method.name in _REGISTRY:
        raise ValueError(f"method {method.name!r} is already registered")
    taken = {s.name: s for m in _REGISTRY.values() for s in settings_of(m.options)}
    clash = sorted(
        s.name
        for s in settings_of(method.options)
        if s.name in taken and (taken[s.name].hint, taken[s.name].default) != (s.hint, s.default)
    )
    if clash:
        raise ValueError(f"method {method.name!r}: option names {clash} are taken")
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


def all_options() -> dict[str, Setting]:
    """Every registered method's settings, by name (a name shared by methods is one field)."""
    _load_plugins()
    return {s.name: s for m in _REGISTRY.values() for s in settings_of(m.options)}


def option_of(name: str) -> Setting | None:
    """The registered setting called ``name``, if any."""
    return all_options().get(name)


def owners(name: str) -> list[str]:
    """The methods that have the setting ``name``."""
    return [
        m.name for m in _REGISTRY.values() if any(s.name == name for s in settings_of(m.options))
    ]


def options_of(method: str) -> dict[str, Setting]:
    """The settings of a (composed) method, by name."""
    return {s.name: s for m in parts(method) for s in settings_of(m.options)}


def make_intervention(cfg: TrainConfig) -> Intervention[Any]:
    made = [m.intervention(cfg, m.options.parse(cfg.options)) for m in parts(cfg.method)]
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


register(Method("sac", Intervention, "no intervention", colour="#c9a227", width=2.6))
register(
    Method(
        "reset",
        Reset,
        "Nikishin et al. 2022: a brand-new agent every --reset-every steps "
        "(and once after priming)",
        options=ResetOptions,
        colour="#1b9e9e",
        width=2.1,
    )
)
register(
    Method(
        "fgsf",
        FisherScrub,
        "Fisher-shaped noise every --scrub-every updates",
        options=FGSFOptions,
        perturbs=True,
        colour="#d62728",
        width=1.6,
        columns={
            "lam": "the forgetting strength λ in force (it follows --lam-schedule)",
            **SCRUB_HELP,
        },
    )
)
register(
    Method(
        "gaussian",
        GaussianNoise,
        "isotropic noise every --scrub-every updates (§5.4), "
        "or of FGSF's energy (--noise-match fgsf)",
        options=GaussianOptions,
        perturbs=True,
        colour="#6a3d9a",
        width=1.2,
        columns=SCRUB_HELP,
    )
)
register(
    Method(
        "shrink-perturb",
        ShrinkPerturb,
        "Ash & Adams 2020: weights to alpha·θ + p·θ_fresh every --sp-every updates",
        options=ShrinkPerturbOptions,
        colour="#e7298a",
        width=1.4,
        columns={"sp_applied": "shrink-and-perturbs so far"},
    )
)
register(
    Method(
        "fisher-sp",
        FisherShrinkPerturb,
        "ours: Shrink & Perturb with a strength per weight from the diagonal Fisher, "
        "s ∝ (F/F̄)^power (--sp-select inverse, shuffled: the controls)",
        options=FisherSPOptions,
        colour="#1f4e9e",  # dark blue: apart from SAC's gold, whose bands it sits in
        width=1.4,
        columns={
            "sp_applied": "shrink-and-perturbs so far",
            "sp_capped": "the fraction of weights whose strength s was clipped to "
            "min(1/(1 - alpha), 1/p), at the last application",
        },
    )
)
register(
    Method(
        "redo",
        ReDo,
        "Sokar et al. 2023: dormant hidden units recycled every --redo-every updates",
        options=ReDoOptions,
        colour="#66a61e",
        width=1.4,
        columns={
            "redo_recycled": "hidden units recycled so far",
            "redo_fraction": "the fraction of the hidden units recycled at the last recycling",
        },
    )
)
