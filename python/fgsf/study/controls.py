"""Which arm of a study is a control of which, as each method's record says
(:attr:`~fgsf.rl.methods.Method.control_of`): the Gaussian whose noise is matched to a
method's is read against that method at the same settings, a fisher-sp that selects other
than by the Fisher (shuffled, inverse) against fisher-sp's own selection. The report tests
each control against its arm, and the figures draw them side by side."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

__all__ = ["control_target", "default_options", "is_control", "top_level"]

# Fields of a run's configuration that do not make it another arm.
NOT_SETTINGS = {"seed", "out", "device", "torch_threads", "tensorboard", "method"}


def top_level(cfg: Any) -> dict[str, Any]:
    """The shared settings of a run's configuration that make it another arm (its method's
    own aside)."""
    from fgsf.rl.config import field_names

    return {k: getattr(cfg, k) for k in field_names() if k not in NOT_SETTINGS}


def default_options(method: str) -> dict[str, Any]:
    from fgsf.rl.config import TrainConfig

    try:
        return dict(TrainConfig(method=method).options)
    except (ValueError, KeyError, TypeError):
        return {}


def control_target(cfg: Any) -> tuple[str, dict[str, Any], dict[str, Any]] | None:
    """(method, settings, options) of the arm that a run with configuration ``cfg`` is a
    control of, by its method's ``control_of``: the arm's method at the run's settings, with
    the run's options that method has, but those ``control_of`` sets. None for any other run
    (a composition of methods is no control)."""
    from fgsf.rl import methods

    record = methods.get(cfg.method) if cfg.method in methods.names() else None
    opts = dict(cfg.options)
    target = record.control_of(opts) if record and record.control_of else None
    if target is None:
        return None
    method, changed = target
    keys = default_options(method)
    return method, top_level(cfg), {**{k: v for k, v in opts.items() if k in keys}, **changed}


def is_control(control: Any, arm: Any, drop: Sequence[str] = ()) -> bool:
    """Whether a run of configuration ``control`` is a control of one of ``arm``
    (:func:`control_target`): the arm's method at the control's settings, where the arm has
    options the control does not name, at their defaults (less the ``drop`` options)."""
    target = control_target(control)
    if target is None or arm.method != target[0] or top_level(arm) != target[1]:
        return False
    defaults = default_options(arm.method)
    for key, value in arm.options.items():
        if key in drop:
            continue
        expected = target[2][key] if key in target[2] else defaults.get(key, value)
        if expected != value:
            return False
    return True
