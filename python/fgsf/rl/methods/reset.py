"""``reset`` (Nikishin et al. 2022): every ``reset_every`` environment steps a brand-new agent
(actor, critics, targets, temperature, optimiser state); the replay buffer is kept. A run with
priming also resets once when priming ends.
"""

from __future__ import annotations

from dataclasses import dataclass

from fgsf.rl.methods.base import Intervention
from fgsf.rl.methods.registry import Method, register
from fgsf.rl.options import Options, at_least, setting
from fgsf.rl.sac import Agent

__all__ = ["Reset", "ResetOptions"]


@dataclass(frozen=True)
class ResetOptions(Options):
    reset_every: int = setting(
        200_000, "environment steps between full agent resets", check=at_least(1)
    )


class Reset(Intervention[ResetOptions]):
    def after_env_step(self, agent: Agent, step: int) -> bool:
        if step % self.opts.reset_every == 0:
            agent.build()
            return True
        return False

    def after_priming(self, agent: Agent) -> bool:
        """Priming's natural reply: forget what the priming updates fitted (the data stays)."""
        agent.build()
        return True


register(
    Method(
        "reset",
        Reset,
        "Nikishin et al. 2022: a brand-new agent every --reset-every steps "
        "(and once after priming)",
        options=ResetOptions,
        colour="#1b9e9e",
        width=2.1,
    )
)
