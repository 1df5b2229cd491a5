"""A method in one file: Shrink-and-Perturb's shrink (Ash & Adams 2020), as a plugin would add it.

Every ``--scrub-every`` updates both networks' weights are multiplied by ``--shrink``; the
method counts its shrinks in the metrics column ``shrinks``. Registered on import; the tests
make it visible to every ``fgsf`` command through the ``fgsf.methods`` entry point group.
"""

from __future__ import annotations

from typing import Any

import torch

from fgsf.rl.config import TrainConfig
from fgsf.rl.interventions import Intervention
from fgsf.rl.methods import Method, Option, register
from fgsf.rl.sac import Agent, UpdateResult


class Shrink(Intervention):
    def __init__(self, cfg: TrainConfig) -> None:
        super().__init__(cfg)
        self.shrinks = 0

    def after_update(
        self,
        agent: Agent,
        result: UpdateResult,
        fishers: dict[str, torch.Tensor],
        update_index: int,
    ) -> list[str]:
        if update_index % self.cfg.scrub_every:
            return []
        with torch.no_grad():
            for net in agent.networks.values():
                net.flat.params.mul_(self.cfg.option("shrink"))
        self.shrinks += 1
        return list(agent.networks)

    def counters(self) -> dict[str, float]:
        return {"shrinks": self.shrinks}

    def state_dict(self) -> dict[str, Any]:
        return {"shrinks": self.shrinks}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.shrinks = int(state.get("shrinks", 0))


def _check(cfg: TrainConfig) -> list[str]:
    shrink = cfg.option("shrink")
    return [] if 0 < shrink <= 1 else [f"--shrink must be in (0, 1], got {shrink!r}"]


register(
    Method(
        "shrink",
        Shrink,
        "multiply every weight by --shrink every --scrub-every updates",
        settings=("scrub_every",),
        options=(Option("shrink", 0.8, "weight factor"),),
        check=_check,
        counters=("shrinks",),
    )
)
