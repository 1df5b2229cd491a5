"""The field's plasticity methods, beside the thesis's (:mod:`fgsf.rl.methods.base`).

- ``shrink-perturb`` (Ash & Adams 2020): every ``sp_every`` updates, each chosen network's
  weights become θ ← α·θ + p·θ_fresh, θ_fresh a freshly initialised network of the same
  architecture drawn from the method's torch stream (each ``nn.Linear`` as its constructor
  draws it). Chosen here: the Adam moments are kept (the paper shrinks under SGD; the moments
  describe gradients, which the shrink does not change), and the target critic is shrunk and
  perturbed with the same θ_fresh, so α = 0, p = 1 is a reset of the weights. (Left to follow
  by Polyak averaging, as in the ``dose`` study's first S&P runs, the primed target's TD
  targets disagreed with the shrunk critic: its loss over the next 250 updates was 68 against
  primed SAC's 0.83, its features' effective rank fell to 1.7 against 3.6, and the curve area
  to 190–195 against 253.)
- ``redo`` (Sokar et al. 2023): every ``redo_every`` updates, on a probe of ``redo_probe``
  transitions drawn from the replay buffer by the method's own generator, hidden unit i of a
  layer scores s_i = E|h_i| / mean_k E|h_k| and is dormant when s_i ≤ τ; a dormant unit's
  incoming weights are re-drawn from the layer's initialiser, its bias set to 0, its outgoing
  weights zeroed, and every weight changed gets a fresh optimiser (moments zero, bias
  correction from its next step); output layers are never recycled. Chosen here: the target
  critic copies the recycled weights (a recycled unit of the online critic and its stale twin
  in the target would disagree for hundreds of steps otherwise).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from fgsf.flat import flatten_parameters
from fgsf.rl.methods.base import SCRUB_TARGETS, Fishers, Intervention, targeted
from fgsf.rl.metrics import relu_outputs
from fgsf.rl.networks import Network
from fgsf.rl.options import Options, at_least, in_range, setting
from fgsf.rl.sac import Agent, UpdateResult

if TYPE_CHECKING:
    from fgsf.rl.config import TrainConfig

__all__ = [
    "ReDo",
    "ReDoOptions",
    "ShrinkPerturb",
    "ShrinkPerturbOptions",
    "fresh_weights",
    "shrink_perturb",
    "unit_scores",
]


def fresh_weights(net: Network[Any]) -> torch.Tensor:
    """A freshly initialised twin of ``net``'s module as one vector in parameter order, drawn
    from torch's generator, the method's stream while it acts (each ``nn.Linear`` in order, as
    its constructor draws it)."""
    fresh = copy.deepcopy(net.module)
    for layer in (m for m in fresh.modules() if isinstance(m, nn.Linear)):
        layer.reset_parameters()
    return flatten_parameters(fresh).params


@torch.no_grad()
def shrink_perturb(
    net: Network[Any], shrink: float | torch.Tensor, perturbation: torch.Tensor, p: float
) -> None:
    """θ ← shrink · θ + p · perturbation on ``net`` and, alike, on its target; ``shrink`` a
    number or a vector in parameter order."""
    for flat in (net.flat, net.target_flat):
        if flat is not None:
            params = flat.params
            factor = shrink.view_as(params) if isinstance(shrink, torch.Tensor) else shrink
            params.mul_(factor).add_(perturbation.view_as(params), alpha=p)


@dataclass(frozen=True)
class ShrinkPerturbOptions(Options):
    sp_alpha: float = setting(
        0.8, "shrink factor alpha of the weights", check=in_range(0.0, 1.0, closed="[]")
    )
    sp_perturb: float = setting(
        0.2, "weight p of the fresh network's", check=in_range(0.0, 1.0, closed="[]")
    )
    sp_every: int = setting(20_000, "updates between two shrink-and-perturbs", check=at_least(1))
    sp_networks: str = setting(
        "both", "networks to shrink and perturb: " + ", ".join(SCRUB_TARGETS), choices=SCRUB_TARGETS
    )


class ShrinkPerturb(Intervention[ShrinkPerturbOptions]):
    def __init__(self, cfg: TrainConfig, opts: ShrinkPerturbOptions) -> None:
        super().__init__(cfg, opts)
        self.applied = 0

    @torch.no_grad()
    def after_update(
        self, agent: Agent, result: UpdateResult, fishers: Fishers, update_index: int
    ) -> list[str]:
        if update_index % self.opts.sp_every:
            return []
        changed = targeted(agent, self.opts.sp_networks)
        self.apply(agent, changed)
        self.applied += 1
        return list(changed)

    def apply(self, agent: Agent, changed: dict[str, Network[Any]]) -> None:
        """One shrink and perturb of the ``changed`` networks, each toward its own draw."""
        for net in changed.values():
            shrink_perturb(net, self.opts.sp_alpha, fresh_weights(net), self.opts.sp_perturb)

    def metrics(self, step_sq: dict[str, float]) -> dict[str, float]:
        return {"sp_applied": self.applied}

    def state_dict(self) -> dict[str, Any]:
        return {"applied": self.applied}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.applied = int(state.get("applied", 0))


@dataclass(frozen=True)
class ReDoOptions(Options):
    redo_tau: float = setting(
        0.1, "dormancy threshold tau of the unit score", check=in_range(0.0, 1.0, closed="[]")
    )
    redo_every: int = setting(1000, "updates between two recyclings", check=at_least(1))
    redo_probe: int = setting(
        256, "replay transitions the scores are measured on", check=at_least(1)
    )
    redo_networks: str = setting(
        "both", "networks to recycle: " + ", ".join(SCRUB_TARGETS), choices=SCRUB_TARGETS
    )


@torch.no_grad()
def unit_scores(net: Network[Any], *inputs: torch.Tensor) -> dict[int, torch.Tensor]:
    """Each hidden layer's unit scores E|h_i| / mean_k E|h_k| on ``inputs``, by layer index
    (a layer whose units are all silent scores 0 everywhere)."""
    scores = {}
    for index, h in zip(net.hidden_layers(), relu_outputs(net.module, *inputs), strict=True):
        score = h.abs().mean(0)
        mean = score.mean()
        scores[index] = score / mean if mean > 0 else torch.zeros_like(score)
    return scores


class ReDo(Intervention[ReDoOptions]):
    def __init__(self, cfg: TrainConfig, opts: ReDoOptions) -> None:
        super().__init__(cfg, opts)
        self.recycled = 0  # units recycled so far
        self.last_fraction = float("nan")  # of the hidden units, at the last recycling

    def after_update(
        self, agent: Agent, result: UpdateResult, fishers: Fishers, update_index: int
    ) -> list[str]:
        if update_index % self.opts.redo_every:
            return []
        probe = self.sample(self.opts.redo_probe)
        inputs = {"critic": (probe.obs, probe.action), "actor": (probe.obs,)}
        changed = targeted(agent, self.opts.redo_networks)
        dormant = total = 0
        for name, net in changed.items():
            for index, score in unit_scores(net, *inputs[name]).items():
                units = torch.nonzero(score <= self.opts.redo_tau).flatten()
                if units.numel():
                    net.reinit_units(index, units, zero_bias=True)
                dormant += units.numel()
                total += score.numel()
        self.recycled += dormant
        self.last_fraction = dormant / total
        return list(changed)

    def metrics(self, step_sq: dict[str, float]) -> dict[str, float]:
        return {"redo_recycled": self.recycled, "redo_fraction": self.last_fraction}

    def state_dict(self) -> dict[str, Any]:
        return {"recycled": self.recycled, "last_fraction": self.last_fraction}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state:
            self.recycled = int(state["recycled"])
            self.last_fraction = float(state["last_fraction"])
