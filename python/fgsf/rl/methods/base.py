"""What every method is: the hooks a run calls around SAC's updates (:class:`Intervention`),
what it is told of the run (:class:`RunContext`: a method reads no run configuration), several
methods in one run (:class:`Composite`), and what methods share: the networks a target names
(:func:`targeted`) and a fresh draw of a network's weights (:func:`fresh_weights`).

A *method* is the kind ``--method`` names (its record, :class:`~fgsf.rl.methods.registry.Method`,
in the registry); its *intervention* is what it does in one run, an instance with state of its
own (kept in checkpoints under ``"intervention"``).
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import torch
from torch import nn

from fgsf.flat import flatten_parameters
from fgsf.rl.networks import Network
from fgsf.rl.options import Options
from fgsf.rl.replay import Batch
from fgsf.rl.sac import Agent, FisherRequest, UpdateResult

__all__ = [
    "SCRUB_TARGETS",
    "Composite",
    "Fishers",
    "Intervention",
    "NoOptions",
    "RunContext",
    "fresh_weights",
    "targeted",
]

SCRUB_TARGETS = ("both", "critic", "actor")

P = TypeVar("P", bound=Options)
Fishers = dict[str, torch.Tensor]  # diagonal Fisher per network name


@dataclass(frozen=True)
class RunContext:
    """What a method is told of its run besides its own settings: the run's seed and sizes."""

    seed: int
    steps: int  # environment steps the run trains for
    replay_ratio: float  # SAC updates per environment step
    batch_size: int
    hidden: tuple[int, ...]  # hidden layer widths of actor and critics


@dataclass(frozen=True)
class NoOptions(Options):
    """The settings of a method that has none (``sac``)."""


def _no_replay(size: int) -> Batch:
    raise RuntimeError("this intervention is not bound to a run's replay buffer")


class Intervention(Generic[P]):
    """No intervention (``sac``); the base of the others, each with its settings record
    :attr:`opts` (its :class:`~fgsf.rl.options.Options`) beside its run's :attr:`context`.

    Around each update the trainer asks :meth:`wants_fisher`, passes the update's layer tapes
    to :meth:`fisher` (timed as Fisher time) and its result to :meth:`after_update` (timed as
    scrub time). Every hook runs with the method's own torch and scrub-kernel streams in place
    (seeded from the run's seed, saved in checkpoints), so what a method draws, through torch's
    or the kernel's generator, moves none of the run's streams; :meth:`sample` draws from the
    run's replay buffer (to read activations, say);
    the hooks that re-initialise weights are the networks' own
    (:meth:`fgsf.rl.networks.Network.reinit_layer`, :meth:`~fgsf.rl.networks.Network.reinit_units`).
    """

    # Whether metrics() reads the optimiser steps' Σ‖Δθ‖² (its step_sq), which costs a pass.
    wants_step_norms = False

    def __init__(self, context: RunContext, opts: P) -> None:
        self.context, self.opts = context, opts
        self._replay: Callable[[int], Batch] = _no_replay

    def bind(self, replay: Callable[[int], Batch]) -> None:
        """The run gives its ``replay(size)``: transitions drawn uniformly from its buffer by a
        generator of the method's own (saved in checkpoints), so drawing them moves none of
        the run's other streams."""
        self._replay = replay

    def sample(self, size: int) -> Batch:
        """``size`` transitions drawn uniformly from the run's replay buffer."""
        return self._replay(size)

    def wants_fisher(self, update_index: int) -> FisherRequest:
        """The networks whose Fisher update ``update_index`` (1-based) must tape."""
        return FisherRequest()

    def fisher(self, agent: Agent, result: UpdateResult) -> Fishers:
        """The diagonal Fishers this method needs from the update's layer tapes (none here)."""
        return {}

    def after_update(
        self, agent: Agent, result: UpdateResult, fishers: Fishers, update_index: int
    ) -> list[str]:
        """Acts after an update; returns the names of the networks it changed."""
        return []

    def after_env_step(self, agent: Agent, step: int) -> bool:
        """Acts after environment step ``step`` (1-based); True when it reset the agent."""
        return False

    def after_priming(self, agent: Agent) -> bool:
        """Acts once when priming ends; True when it reset the agent."""
        return False

    def metrics(self, step_sq: dict[str, float]) -> dict[str, float]:
        """The values the method records in a metrics row, by name (its columns in
        ``metrics.csv`` and TensorBoard); none here.

        ``step_sq`` holds each network's Σ‖Δθ‖² over the optimiser steps since the previous
        row (the noise methods divide their noise energy by it).
        """
        return {}

    def state_dict(self) -> dict[str, Any]:
        """What a checkpoint must keep for an exact resume (nothing, for most methods)."""
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        pass


def targeted(agent: Agent, which: str) -> dict[str, Network[Any]]:
    """The agent's networks that a target of :data:`SCRUB_TARGETS` names, by name."""
    return {name: net for name, net in agent.networks.items() if which in ("both", name)}


def fresh_weights(net: Network[Any]) -> torch.Tensor:
    """A freshly initialised twin of ``net``'s module as one vector in parameter order, drawn
    from torch's generator, the method's stream while it acts (each ``nn.Linear`` in order, as
    its constructor draws it)."""
    fresh = copy.deepcopy(net.module)
    for layer in (m for m in fresh.modules() if isinstance(m, nn.Linear)):
        layer.reset_parameters()
    return flatten_parameters(fresh).params


class Composite(Intervention[NoOptions]):
    """Several methods in one run (``--method reset+fgsf``), each acting in turn; at most one
    perturbs weights (:func:`fgsf.rl.methods.registry.parts` checks), so its scrub figures are
    the row's."""

    def __init__(self, context: RunContext, parts: list[Intervention[Any]]) -> None:
        super().__init__(context, NoOptions())
        self.parts = parts
        self.wants_step_norms = any(p.wants_step_norms for p in parts)

    def bind(self, replay: Callable[[int], Batch]) -> None:
        for p in self.parts:
            p.bind(replay)

    def wants_fisher(self, update_index: int) -> FisherRequest:
        asks = [p.wants_fisher(update_index) for p in self.parts]
        return FisherRequest(any(a.critic for a in asks), any(a.actor for a in asks))

    def fisher(self, agent: Agent, result: UpdateResult) -> Fishers:
        return {k: v for p in self.parts for k, v in p.fisher(agent, result).items()}

    def after_update(
        self, agent: Agent, result: UpdateResult, fishers: Fishers, update_index: int
    ) -> list[str]:
        changed: list[str] = []
        for p in self.parts:
            changed += [
                n for n in p.after_update(agent, result, fishers, update_index) if n not in changed
            ]
        return changed

    def after_env_step(self, agent: Agent, step: int) -> bool:
        return any([p.after_env_step(agent, step) for p in self.parts])  # each acts

    def after_priming(self, agent: Agent) -> bool:
        return any([p.after_priming(agent) for p in self.parts])

    def metrics(self, step_sq: dict[str, float]) -> dict[str, float]:
        return {k: v for p in self.parts for k, v in p.metrics(step_sq).items()}

    def state_dict(self) -> dict[str, Any]:
        return {"parts": [p.state_dict() for p in self.parts]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for p, s in zip(self.parts, state.get("parts", []), strict=False):
            p.load_state_dict(s)
