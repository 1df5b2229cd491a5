"""The thesis's interventions against the primacy bias, applied around SAC's updates.

- ``sac``: none.
- ``reset`` (Nikishin et al. 2022): every ``reset_every`` environment steps a brand-new agent
  (actor, critics, targets, temperature, optimiser state); the replay buffer is kept.
- ``fgsf``: every ``scrub_every`` updates, noise shaped by the diagonal Fisher of that update's
  batch, ``(λσ²)^(1/4) (F + damping)^(-1/4)`` capped at ``max_std``, on the critic, the actor
  or both. The target critics are not scrubbed: they trail the online critic by Polyak
  averaging (τ = 0.005), which passes the scrub on slowly instead of injecting it into the
  bootstrap targets at once.
- ``gaussian`` (the thesis's ablation): isotropic noise at the same frequency on the same
  networks, with variance 0.001·|mean of the network's parameters| (§5.4's N(0, 0.001 μ)),
  or the std given by ``noise_std``.
"""

from __future__ import annotations

import math

import torch

import fgsf
from fgsf.config import TrainConfig
from fgsf.flat import FlatParameters
from fgsf.sac import SAC, UpdateResult

__all__ = ["Intervention", "make_intervention"]


class Intervention:
    """No intervention (``sac``); the base of the others."""

    def __init__(self, cfg: TrainConfig) -> None:
        self.cfg = cfg

    def wants_fisher(self, update_index: int) -> tuple[bool, bool]:
        """Whether update ``update_index`` (1-based) must return the (critic, actor) Fisher."""
        return False, False

    def after_update(self, agent: SAC, result: UpdateResult, update_index: int) -> list[str]:
        """Acts after an update; returns the names of the networks it changed."""
        return []

    def after_env_step(self, agent: SAC, step: int) -> bool:
        """Acts after environment step ``step`` (1-based); True when it reset the agent."""
        return False


class Reset(Intervention):
    def after_env_step(self, agent: SAC, step: int) -> bool:
        if step % self.cfg.reset_every == 0:
            agent.build()
            return True
        return False


class _Periodic(Intervention):
    """Noise on the networks named by ``--scrub`` every ``scrub_every`` updates."""

    def _networks(self, agent: SAC) -> dict[str, FlatParameters]:
        chosen = {"critic": agent.critic_flat, "actor": agent.actor_flat}
        return chosen if self.cfg.scrub == "both" else {self.cfg.scrub: chosen[self.cfg.scrub]}

    def _due(self, update_index: int) -> bool:
        return update_index % self.cfg.scrub_every == 0


class FisherScrub(_Periodic):
    def wants_fisher(self, update_index: int) -> tuple[bool, bool]:
        due = self._due(update_index)
        return due and self.cfg.scrub != "actor", due and self.cfg.scrub != "critic"

    def after_update(self, agent: SAC, result: UpdateResult, update_index: int) -> list[str]:
        if not self._due(update_index):
            return []
        fishers = {"critic": result.critic_fisher, "actor": result.actor_fisher}
        for name, flat in self._networks(agent).items():
            fisher = fishers[name]
            assert fisher is not None, f"update {update_index} did not return the {name} Fisher"
            fgsf.scrub_(flat.params, fisher, self.cfg.lam, sigma=self.cfg.sigma,
                        damping=self.cfg.damping, max_std=self.cfg.max_std)
        return list(self._networks(agent))


class GaussianNoise(_Periodic):
    def after_update(self, agent: SAC, result: UpdateResult, update_index: int) -> list[str]:
        if not self._due(update_index):
            return []
        for flat in self._networks(agent).values():
            params = flat.params
            std = self.cfg.noise_std
            if std is None:
                std = math.sqrt(0.001 * abs(float(params.mean(dtype=torch.float64))))
            # Isotropic noise through the same kernel: power 0 makes every std (λσ²)^(1/4) = std.
            fgsf.scrub_(params, torch.zeros_like(params), std**4, power=0.0, damping=1.0)
        return list(self._networks(agent))


def make_intervention(cfg: TrainConfig) -> Intervention:
    kinds = {"sac": Intervention, "reset": Reset, "fgsf": FisherScrub, "gaussian": GaussianNoise}
    return kinds[cfg.method](cfg)
