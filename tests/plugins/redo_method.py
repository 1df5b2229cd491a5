"""A ReDo-like method in one file (Sokar et al. 2023), as a plugin would add it: every
``--recycle-every`` updates, score each hidden unit of both networks on a probe batch from the
replay buffer, s_i = E|h_i| / mean_k E|h_k|, and recycle the units with s_i <= ``--recycle-tau``
(incoming weights re-drawn, outgoing weights zeroed, their Adam moments fresh, the target copied:
:meth:`fgsf.rl.networks.Network.reinit_units`). It records its count as the column ``recycled``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from fgsf.rl.methods import Intervention, Method, RunContext, register
from fgsf.rl.methods.redo import unit_scores  # the built-in's scores, s_i = E|h_i| / mean_k E|h_k|
from fgsf.rl.options import Options, at_least, in_range, setting
from fgsf.rl.sac import Agent, UpdateResult


@dataclass(frozen=True)
class RecycleOptions(Options):
    recycle_every: int = setting(100, "updates between two recyclings", check=at_least(1))
    recycle_tau: float = setting(
        0.1, "dormancy threshold of the unit score", check=in_range(0.0, 1.0, closed="[]")
    )


class Recycle(Intervention[RecycleOptions]):
    def __init__(self, context: RunContext, opts: RecycleOptions) -> None:
        super().__init__(context, opts)
        self.recycled = 0

    def after_update(
        self,
        agent: Agent,
        result: UpdateResult,
        fishers: dict[str, torch.Tensor],
        update_index: int,
    ) -> list[str]:
        if update_index % self.opts.recycle_every:
            return []
        probe = self.sample(64)
        inputs = {"critic": (probe.obs, probe.action), "actor": (probe.obs,)}
        for name, net in agent.networks.items():
            for index, score in unit_scores(net, *inputs[name]).items():
                units = torch.nonzero(score <= self.opts.recycle_tau).flatten()
                if units.numel():
                    net.reinit_units(index, units)
                    self.recycled += units.numel()
        return list(agent.networks)

    def metrics(self, step_sq: dict[str, float]) -> dict[str, float]:
        return {"recycled": self.recycled}

    def state_dict(self) -> dict[str, Any]:
        return {"recycled": self.recycled}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.recycled = int(state.get("recycled", 0))


register(
    Method(
        "recycle",
        Recycle,
        "recycle dormant hidden units every --recycle-every updates",
        options=RecycleOptions,
    )
)
