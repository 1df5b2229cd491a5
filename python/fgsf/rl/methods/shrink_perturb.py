"""``shrink-perturb`` (Ash & Adams 2020): every ``sp_every`` updates, each chosen network's
weights become θ ← α·θ + p·θ_fresh, θ_fresh a freshly initialised network of the same
architecture drawn from the method's torch stream (each ``nn.Linear`` as its constructor draws
it). Chosen here: the Adam moments are kept (the paper shrinks under SGD; the moments describe
gradients, which the shrink does not change), and the target critic is shrunk and perturbed with
the same θ_fresh, so α = 0, p = 1 is a reset of the weights (a target left to follow by Polyak
averaging gives TD targets the shrunk critic disagrees with: ``results/dose/README.md``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from fgsf.rl.methods.base import (
    SCRUB_TARGETS,
    Fishers,
    Intervention,
    RunContext,
    fresh_weights,
    targeted,
)
from fgsf.rl.methods.registry import Method, register
from fgsf.rl.networks import Network
from fgsf.rl.options import Options, at_least, in_range, setting
from fgsf.rl.sac import Agent, UpdateResult

__all__ = ["ShrinkPerturb", "ShrinkPerturbOptions", "shrink_perturb"]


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
    def __init__(self, context: RunContext, opts: ShrinkPerturbOptions) -> None:
        super().__init__(context, opts)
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


register(
    Method(
        "shrink-perturb",
        ShrinkPerturb,
        "Ash & Adams 2020: weights to alpha·θ + p·θ_fresh every --sp-every updates",
        options=ShrinkPerturbOptions,
        colour="#e7298a",
        width=1.4,
        columns={"sp_applied": "shrink-and-perturbs so far"},
        knobs={"sp_alpha": "α", "sp_perturb": "p"},
    )
)
