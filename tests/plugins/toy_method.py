"""A method in one file: Shrink-and-Perturb's shrink (Ash & Adams 2020), as a plugin would add it.

Every ``--shrink-every`` updates both networks' weights are multiplied by ``--shrink``; the
method records its count of shrinks as the metrics column ``shrinks``. Registered on import;
the tests make it visible to every ``fgsf`` command through the ``fgsf.methods`` entry point
group.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from fgsf.rl.methods import Intervention, Method, RunContext, register
from fgsf.rl.options import Options, at_least, setting
from fgsf.rl.sac import Agent, UpdateResult


@dataclass(frozen=True)
class ShrinkOptions(Options):
    shrink: float = setting(0.8, "weight factor")
    shrink_every: int = setting(10, "updates between two shrinks", check=at_least(1))

    def check(self) -> list[str]:
        ok = 0 < self.shrink <= 1
        return [] if ok else [f"--shrink must be in (0, 1], got {self.shrink!r}"]


class Shrink(Intervention[ShrinkOptions]):
    def __init__(self, context: RunContext, opts: ShrinkOptions) -> None:
        super().__init__(context, opts)
        self.shrinks = 0

    def after_update(
        self,
        agent: Agent,
        result: UpdateResult,
        fishers: dict[str, torch.Tensor],
        update_index: int,
    ) -> list[str]:
        if update_index % self.opts.shrink_every:
            return []
        with torch.no_grad():
            for net in agent.networks.values():
                net.flat.params.mul_(self.opts.shrink)
        self.shrinks += 1
        return list(agent.networks)

    def metrics(self, step_sq: dict[str, float]) -> dict[str, float]:
        return {"shrinks": self.shrinks}

    def state_dict(self) -> dict[str, Any]:
        return {"shrinks": self.shrinks}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.shrinks = int(state.get("shrinks", 0))


register(
    Method(
        "shrink",
        Shrink,
        "multiply every weight by --shrink every --shrink-every updates",
        options=ShrinkOptions,
        columns={"shrinks": "shrinks so far"},
        knobs={"shrink": "factor"},  # the dose figure draws a line over the factor
    )
)
