"""The method registry: one :class:`Method` record per method, and all that the rest of fgsf asks
about one (its settings, its parts when composed, its colour), plugins loaded on first use.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from typing import Any

from fgsf.rl.methods.base import Composite, Intervention, NoOptions, RunContext
from fgsf.rl.options import Options, Setting, settings_of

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
    intervention: Callable[[RunContext, Any], Intervention[Any]]  # (the run, its options)
    description: str
    options: type[Options] = NoOptions
    perturbs: bool = False  # adds noise to weights (it fills the scrub_* diagnostics)
    colour: str | None = None
    width: float = 1.2  # its line width in fgsf plot; wider curves are drawn first
    # The values its metrics() records, by name, with their meaning.
    columns: dict[str, str] = field(default_factory=dict)
    # fgsf plot's dose figure: the settings whose values make one line of it, each with the
    # symbol its labels use (fgsf's λ); how a line's label names another of its settings
    # (None: not at this value); and which of those make a run a control of another arm.
    knobs: dict[str, str] = field(default_factory=dict)
    line_names: dict[str, Callable[[Any], str | None]] = field(default_factory=dict)
    controls: tuple[str, ...] = ()
    # The arm a run of these options is a control of, for the report and the figures: its
    # method and the options that differ from the control's own (the rest it shares, where
    # that method has them); None for a run that is no control.
    control_of: Callable[[dict[str, Any]], tuple[str, dict[str, Any]] | None] | None = None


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


def make_intervention(
    method: str, settings: dict[str, Options], context: RunContext
) -> Intervention[Any]:
    """The (composed) ``method`` of a run, each part with its own record of ``settings`` (by
    the part's name)."""
    made = [m.intervention(context, settings[m.name]) for m in parts(method)]
    return made[0] if len(made) == 1 else Composite(context, made)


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


# The base itself is the method of no intervention, first of the built-ins.
register(Method("sac", Intervention, "no intervention", colour="#c9a227", width=2.6))
