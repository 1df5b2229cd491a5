"""A method's own settings: a typed record (a frozen dataclass of :func:`setting` fields) with
defaults, help and checks, for the built-in methods and plugins alike.

Each field is a ``fgsf train`` flag ``--NAME`` and a key of ``config.json``'s ``options``; two
methods may share a setting (FGSF and the Gaussian control share the noise law's) when they
declare the same field, inherited from one record. :func:`coerce` is the one place a value
given as text (a flag), as JSON or as a Python value becomes the type its field declares.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Callable
from typing import Any, ClassVar, NamedTuple, TypeVar

__all__ = [
    "Options",
    "Setting",
    "at_least",
    "coerce",
    "in_range",
    "positive",
    "setting",
    "settings_of",
]

Check = Callable[[Any], str | None]  # a problem with a value, or None


def setting(
    default: Any,
    help: str,
    *,
    choices: tuple[str, ...] | None = None,
    check: Check | None = None,
) -> Any:
    """A field of an :class:`Options` record: its default, its help and its own check."""
    return dataclasses.field(
        default=default, metadata={"help": help, "choices": choices, "check": check}
    )


def at_least(low: int) -> Check:
    return lambda v: None if v >= low else f"must be >= {low}"


def positive(v: float | None) -> str | None:
    """> 0 and finite, or none."""
    return None if v is None or (math.isfinite(v) and v > 0) else "must be > 0 or none"


def in_range(low: float, high: float, *, closed: str = "[)") -> Check:
    """Within the interval, its ends open or closed as ``closed`` draws them."""

    def check(v: float | None) -> str | None:
        if v is None:
            return None
        above = v >= low if closed[0] == "[" else v > low
        below = v <= high if closed[1] == "]" else v < high
        return None if above and below else f"must be in {closed[0]}{low}, {high}{closed[1]}"

    return check


def _optional(hint: Any) -> Any | None:
    """``X`` for ``X | None``, else None."""
    args = typing.get_args(hint)
    if typing.get_origin(hint) in (typing.Union, types.UnionType) and type(None) in args:
        return next(a for a in args if a is not type(None))
    return None


def coerce(hint: Any, value: Any, name: str) -> Any:
    """``value`` (text, JSON or Python) as type ``hint`` (int, float, str, bool, X | None,
    tuple[int, ...]); ``ValueError`` naming the flag ``--name`` otherwise."""
    flag = "--" + name.replace("_", "-")
    inner = _optional(hint)
    if inner is not None:
        if value is None or (isinstance(value, str) and value.lower() == "none"):
            return None
        return coerce(inner, value, name)
    try:
        if hint is bool:
            if isinstance(value, str) and value.lower() in ("true", "false"):
                return value.lower() == "true"
            if isinstance(value, bool):
                return value
        elif hint == tuple[int, ...]:
            items = value.split() if isinstance(value, str) else value
            items = items if isinstance(items, (list, tuple)) else [items]
            return tuple(coerce(int, x, name) for x in items)
        elif hint is int and not isinstance(value, (bool, float)):
            return int(value)
        elif hint is float and not isinstance(value, bool):
            return float(value)
        elif hint is str and isinstance(value, str):
            return value
    except (TypeError, ValueError):
        pass
    kind = getattr(hint, "__name__", str(hint))
    article = "an" if kind[0] in "aeiou" else "a"
    raise ValueError(f"{flag} must be {article} {kind}, got {value!r}")


class Setting(NamedTuple):
    """One field of a record, as the CLI, the study and the docs see it."""

    name: str
    hint: Any
    default: Any
    help: str
    choices: tuple[str, ...] | None
    check: Check | None


R = TypeVar("R", bound="Options")


@dataclasses.dataclass(frozen=True)
class Options:
    """The base of every method's settings record (a frozen dataclass of :func:`setting`
    fields); :meth:`problems` checks each field and then the record's own :meth:`check`. A
    float field must be finite whatever its own check says (none, where the field allows it,
    stands for no value), so a setting declared without a bound still lets no NaN in."""

    _settings: ClassVar[dict[type, tuple[Setting, ...]]] = {}

    def check(self) -> list[str]:
        """Problems that involve several fields (none here)."""
        return []

    def problems(self) -> list[str]:
        out = []
        for s in settings_of(type(self)):
            value = getattr(self, s.name)
            flag = "--" + s.name.replace("_", "-")
            if s.choices is not None and value not in s.choices:
                out.append(f"{flag} must be one of {', '.join(s.choices)}, got {value!r}")
            elif s.check is not None and (problem := s.check(value)) is not None:
                out.append(f"{flag} {problem}, got {value!r}")
            elif isinstance(value, float) and not math.isfinite(value):
                out.append(f"{flag} must be finite, got {value!r}")
        return out + self.check()

    @classmethod
    def parse(cls: type[R], values: dict[str, Any]) -> R:
        """The record of ``values`` by field name (defaults for the rest), each coerced."""
        return cls(
            **{
                s.name: coerce(s.hint, values[s.name], s.name)
                for s in settings_of(cls)
                if s.name in values
            }
        )


def settings_of(record: type[Options]) -> tuple[Setting, ...]:
    """The fields of a record type, in declaration order."""
    if record not in Options._settings:
        hints = typing.get_type_hints(record)
        Options._settings[record] = tuple(
            Setting(
                f.name,
                hints[f.name],
                f.default,
                f.metadata.get("help", ""),
                f.metadata.get("choices"),
                f.metadata.get("check"),
            )
            for f in dataclasses.fields(record)
        )
    return Options._settings[record]
