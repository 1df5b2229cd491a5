"""The thesis's interventions against the primacy bias, applied around SAC's updates.

- ``sac``: none.
- ``reset`` (Nikishin et al. 2022): every ``reset_every`` environment steps a brand-new agent
  (actor, critics, targets, temperature, optimiser state); the replay buffer is kept.
- ``fgsf``: every ``scrub_every`` updates, noise shaped by the diagonal Fisher of that update's
  batch, ``(λσ²)^(1/4) (F + damping)^(-1/4)`` capped at ``max_std``, on the critic, the actor
  or both. The target critics are not scrubbed: they trail the online critic by Polyak
  averaging (τ = 0.005), which passes the scrub on slowly instead of injecting it into the
  bootstrap targets at once. With ``--fisher-structure kfac`` the noise comes from
  Kronecker factors instead (:mod:`fgsf.kronecker`), sampled from the batch of every
  ``kfac_every``-th scrub (EMA over those samples), their roots recomputed right after, the
  noise drawn at every scrub; with ``--lam-schedule adaptive`` λ follows the trace of the Fisher
  each scrub used (:mod:`fgsf.schedule`).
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
from fgsf.kronecker import KroneckerFisher
from fgsf.sac import SAC, UpdateResult
from fgsf.schedule import make_schedule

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

    @property
    def lam(self) -> float:
        """The forgetting strength in force (NaN for methods without one)."""
        return math.nan

    def state_dict(self) -> dict[str, object]:
        """What a checkpoint must keep for an exact resume (nothing, for most methods)."""
        return {}

    def load_state_dict(self, state: dict[str, object]) -> None:
        pass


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
    def __init__(self, cfg: TrainConfig) -> None:
        super().__init__(cfg)
        self.schedule = make_schedule(cfg.lam_schedule, cfg.lam)
        self.kfac: dict[str, KroneckerFisher] = {}
        self._kfac_state: dict[str, object] = {}  # restored before the networks are seen

    @property
    def lam(self) -> float:
        return self.schedule.lam

    def _scrub_index(self, update_index: int) -> int:
        """0-based index of the scrub at a due update (scrub k+1 is update (k+1)·scrub_every)."""
        return update_index // self.cfg.scrub_every - 1

    def _samples_factors(self, update_index: int) -> bool:
        """K-FAC: whether this update's scrub refreshes the factors and their roots; it is
        every ``kfac_every``-th scrub, counting from the first."""
        return self._scrub_index(update_index) % self.cfg.kfac_every == 0

    def wants_fisher(self, update_index: int) -> tuple[bool, bool]:
        due = self._due(update_index)
        if due and self.cfg.fisher_structure == "kfac":
            due = self._samples_factors(update_index)  # the other scrubs reuse the roots
        return due and self.cfg.scrub != "actor", due and self.cfg.scrub != "critic"

    def _kronecker(self, agent: SAC, name: str) -> KroneckerFisher:
        if name not in self.kfac:
            kf = KroneckerFisher(agent.critic if name == "critic" else agent.actor,
                                 decay=self.cfg.kfac_decay, refresh_every=self.cfg.kfac_every)
            if name in self._kfac_state:
                kf.load_state_dict(self._kfac_state.pop(name))  # type: ignore[arg-type]
            self.kfac[name] = kf
        return self.kfac[name]

    def after_update(self, agent: SAC, result: UpdateResult, update_index: int) -> list[str]:
        if not self._due(update_index):
            return []
        cfg, lam = self.cfg, self.schedule.lam
        fishers = {"critic": (result.critic_fisher, result.critic_layers),
                   "actor": (result.actor_fisher, result.actor_layers)}
        traces = {}
        kfac, fresh = cfg.fisher_structure == "kfac", self._samples_factors(update_index)
        for name, flat in self._networks(agent).items():
            fisher, layers = fishers[name]
            if kfac:
                kf = self._kronecker(agent, name)
                assert kf.scrubs == self._scrub_index(update_index), "scrubs out of step"
                if fresh:
                    assert layers is not None, f"update {update_index} did not return the {name} layers"
                    kf.update_(layers)  # roots follow in this scrub_ (refresh_every = kfac_every)
                traces[name] = kf.scrub_(flat.params, lam, sigma=cfg.sigma, damping=cfg.damping,
                                         max_std=cfg.max_std)
            else:
                assert fisher is not None, f"update {update_index} did not return the {name} Fisher"
                traces[name] = fgsf.scrub_(flat.params, fisher, lam, sigma=cfg.sigma,
                                           damping=cfg.damping, max_std=cfg.max_std)
        if fresh or not kfac:  # K-FAC's trace changes only when its factors do
            self.schedule.observe(traces.get("critic", traces.get("actor", math.nan)))
        return list(self._networks(agent))

    def state_dict(self) -> dict[str, object]:
        kfac = {name: kf.state_dict() for name, kf in self.kfac.items()}
        return {"schedule": self.schedule.state_dict(), "kfac": {**self._kfac_state, **kfac}}

    def load_state_dict(self, state: dict[str, object]) -> None:
        if state:
            self.schedule.load_state_dict(state["schedule"])  # type: ignore[arg-type]
            self.kfac, self._kfac_state = {}, dict(state["kfac"])  # type: ignore[call-overload]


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
