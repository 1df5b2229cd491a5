"""``redo`` (Sokar et al. 2023): every ``redo_every`` updates, on a probe of ``redo_probe``
transitions drawn from the replay buffer by the method's own generator, hidden unit i of a layer
scores s_i = E|h_i| / mean_k E|h_k| and is dormant when s_i ≤ τ; a dormant unit's incoming
weights are re-drawn from the layer's initialiser, its bias set to 0, its outgoing weights
zeroed, and every weight changed gets a fresh optimiser (moments zero, bias correction from its
next step); output layers are never recycled. Chosen here: the target critic copies the
recycled weights (a recycled unit of the online critic and its stale twin in the target would
disagree for hundreds of steps otherwise).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from fgsf.rl.methods.base import SCRUB_TARGETS, Fishers, Intervention, RunContext, targeted
from fgsf.rl.methods.registry import Method, register
from fgsf.rl.metrics import relu_outputs
from fgsf.rl.networks import Network
from fgsf.rl.options import Options, at_least, in_range, setting
from fgsf.rl.sac import Agent, UpdateResult

__all__ = ["ReDo", "ReDoOptions", "unit_scores"]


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
    def __init__(self, context: RunContext, opts: ReDoOptions) -> None:
        super().__init__(context, opts)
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
        knobs={"redo_tau": "τ"},
    )
)
