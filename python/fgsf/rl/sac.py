"""Soft Actor-Critic (Haarnoja et al. 2018b): twin critics with Polyak targets, automatic
temperature, and, when asked, each network's layer tape of the update's own forward, from which
an intervention builds the diagonal or Kronecker-factored Fisher it needs.

The agent knows nothing of interventions: it has its own small :class:`SACConfig`, two
:class:`~fgsf.rl.networks.Network` objects (``critic``, ``actor``; also in :attr:`SAC.networks`)
and returns an :class:`UpdateResult` named per network.
"""

from __future__ import annotations

import abc
import contextlib
import math
import time
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import torch

from fgsf.fisher import LayerGrad
from fgsf.rl.networks import Actor, BaseNetwork, Network, TwinCritic
from fgsf.rl.replay import Batch

__all__ = [
    "Agent",
    "FisherRequest",
    "NetworkUpdate",
    "SAC",
    "SACConfig",
    "UpdateResult",
    "critic_output_grads",
]

CRITIC_FISHERS = ("mc", "exact", "empirical")


@dataclass(frozen=True)
class SACConfig:
    hidden: tuple[int, ...] = (256, 256)
    lr: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    # The critic's Fisher: mc (sampled Gaussian targets), exact (Gauss-Newton), empirical.
    critic_fisher: str = "mc"


def critic_output_grads(
    q1: torch.Tensor, q2: torch.Tensor, y: torch.Tensor, kind: str
) -> list[torch.Tensor]:
    """Per-sample ∂ℓ/∂Q for the critic Fisher of ``kind`` (loss ℓ = ½ (Q − target)²)."""
    if kind == "mc":  # target ~ N(Q, 1): ∂ℓ/∂Q = −ε, ε ~ N(0, 1)
        return [torch.randn_like(q1), torch.randn_like(q2)]
    if kind == "exact":  # Gauss-Newton: E[(∂Q/∂θ)²]
        return [torch.ones_like(q1), torch.ones_like(q2)]
    return [(q1 - y).detach(), (q2 - y).detach()]  # empirical: the replay TD targets


class FisherRequest(NamedTuple):
    """Which networks' layer tapes an update must return (for their Fisher)."""

    critic: bool = False
    actor: bool = False


NO_FISHER = FisherRequest()


@dataclass
class NetworkUpdate:
    """What one update did to one network."""

    loss: float
    step_sq: float  # Σ‖Δθ‖² of the optimiser step (float64)
    update_kl: float = math.nan  # with measure_kl: KL of its layers' weight fits across the step
    # With a FisherRequest for it: its layers' inputs and per-sample output gradients in this
    # update's forward, at the weights just before the step.
    layers: list[LayerGrad] | None = None


@dataclass
class UpdateResult:
    critic: NetworkUpdate
    actor: NetworkUpdate
    alpha: float
    fisher_seconds: float = 0.0  # spent taping the layers' gradients
    networks: dict[str, NetworkUpdate] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.networks = {"critic": self.critic, "actor": self.actor}


class Agent(abc.ABC):
    """What the trainer and the interventions see of a SAC agent: its networks and temperature,
    acting, the diagonal Fisher of a batch, and :meth:`build`, which a reset calls.

    :class:`SAC` adds one run's optimisers and update; an ensemble member
    (:class:`fgsf.rl.ensemble.MemberAgent`) is the same view onto row k of an ensemble, which
    updates all its members at once.
    """

    actor: BaseNetwork[Actor]
    critic: BaseNetwork[TwinCritic]
    networks: dict[str, BaseNetwork[Any]]
    log_alpha: torch.Tensor

    def __init__(self, obs_dim: int, act_dim: int, cfg: SACConfig, device: torch.device) -> None:
        if cfg.critic_fisher not in CRITIC_FISHERS:
            raise ValueError(
                f"critic_fisher must be one of {', '.join(CRITIC_FISHERS)}, "
                f"got {cfg.critic_fisher!r}"
            )
        self.obs_dim, self.act_dim, self.cfg, self.device = obs_dim, act_dim, cfg, device
        self.target_entropy = -float(act_dim)
        self.build()

    @abc.abstractmethod
    def build(self) -> None:
        """Brand-new networks, targets, temperature and optimiser state (a reset uses this too)."""

    @abc.abstractmethod
    def state_dict(self) -> dict[str, Any]:
        """What a checkpoint keeps of the agent."""

    @abc.abstractmethod
    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Puts back what :meth:`state_dict` returned."""

    def _new_modules(self) -> tuple[Actor, TwinCritic, TwinCritic]:
        """Actor, critic and target critic, drawn from torch's generator in one fixed order
        (the target is drawn, then overwritten with the critic's weights)."""
        dims = (self.obs_dim, self.act_dim, self.cfg.hidden)
        return (
            Actor(*dims).to(self.device),
            TwinCritic(*dims).to(self.device),
            TwinCritic(*dims).to(self.device),
        )

    @property
    def alpha(self) -> float:
        return float(self.log_alpha.detach().exp())

    @torch.no_grad()
    def act(self, obs: np.ndarray, *, deterministic: bool) -> np.ndarray:
        o = torch.as_tensor(obs, device=self.device).unsqueeze(0)
        if deterministic:
            mean, _ = self.actor.module(o)
            return torch.tanh(mean)[0].cpu().numpy()
        return self.actor.module.sample(o)[0][0].cpu().numpy()

    # --- the layers behind each network's Fisher ----------------------------------------------

    def _critic_layers(
        self, q1: torch.Tensor, q2: torch.Tensor, y: torch.Tensor
    ) -> list[LayerGrad]:
        grads = critic_output_grads(q1, q2, y, self.cfg.critic_fisher)
        return self.critic.tape.layer_grads([q1, q2], grads)

    def _actor_layers(
        self, u: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor
    ) -> list[LayerGrad]:
        """For E[(∇φ log π(a|s))²] with a ~ π(·|s): the score of the sampled pre-tanh action."""
        score = Actor.gaussian_log_prob(u.detach(), mean, log_std)
        return self.actor.tape.layer_grads([score], [torch.ones_like(score)])

    @torch.no_grad()
    def _td_target(self, batch: Batch) -> torch.Tensor:
        next_action, next_logp, *_ = self.actor.module.sample(batch.next_obs)
        assert self.critic.target is not None
        tq1, tq2 = self.critic.target(batch.next_obs, next_action)
        soft_q = torch.min(tq1, tq2) - self.log_alpha.exp() * next_logp
        return batch.reward + self.cfg.gamma * (1.0 - batch.terminated) * soft_q

    def fisher(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        """The diagonal Fisher of (critic, actor) on ``batch``, without updating anything."""
        y = self._td_target(batch)
        with self.critic.tape:
            q1, q2 = self.critic.module(batch.obs, batch.action)
        with self.actor.tape:
            _, _, u, mean, log_std = self.actor.module.sample(batch.obs)
        return (
            self.critic.diagonal_fisher(self._critic_layers(q1, q2, y)),
            self.actor.diagonal_fisher(self._actor_layers(u, mean, log_std)),
        )


class SAC(Agent):
    """The agent of one run: networks, optimisers, temperature, one gradient step at a time."""

    actor: Network[Actor]
    critic: Network[TwinCritic]

    def build(self) -> None:
        actor, critic, target = self._new_modules()
        self.actor = Network(actor, self.cfg.lr)
        self.critic = Network(critic, self.cfg.lr, target=target)
        self.networks = {"critic": self.critic, "actor": self.actor}
        self.log_alpha = torch.zeros(1, device=self.device, requires_grad=True)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=self.cfg.lr)

    # --- one update ---------------------------------------------------------------------------

    def update(
        self,
        batch: Batch,
        *,
        update_target: bool,
        fisher: FisherRequest = NO_FISHER,
        measure_kl: bool = False,
    ) -> UpdateResult:
        """One SAC gradient step on critics, actor and temperature.

        ``fisher`` names the networks whose layer tapes to return (see :class:`NetworkUpdate`);
        with ``measure_kl``, the weight-distribution KL of each network's optimiser step.
        """
        critic, actor = self.critic, self.actor
        fisher_seconds = 0.0
        y = self._td_target(batch)
        with critic.tape if fisher.critic else contextlib.nullcontext():
            q1, q2 = critic.module(batch.obs, batch.action)
        critic_loss = 0.5 * ((q1 - y).square().mean() + (q2 - y).square().mean())
        critic_layers = None
        if fisher.critic:
            t0 = time.perf_counter()
            critic_layers = self._critic_layers(q1, q2, y)
            fisher_seconds += time.perf_counter() - t0
        critic.flat.zero_grad()
        critic_loss.backward()
        critic_step = critic.step(measure_kl)

        with actor.tape if fisher.actor else contextlib.nullcontext():
            action, logp, u, mean, log_std = actor.module.sample(batch.obs)
        # The actor's loss needs only ∂Q/∂a: with the critic's weights frozen, autograd skips
        # their gradients, half of the backward pass through the critic, which nothing uses.
        critic.module.requires_grad_(False)
        qa1, qa2 = critic.module(batch.obs, action)
        critic.module.requires_grad_(True)
        alpha = self.log_alpha.detach().exp()
        actor_loss = (alpha * logp - torch.min(qa1, qa2)).mean()
        actor_layers = None
        if fisher.actor:
            t0 = time.perf_counter()
            actor_layers = self._actor_layers(u, mean, log_std)
            fisher_seconds += time.perf_counter() - t0
        actor.flat.zero_grad()
        actor_loss.backward()
        actor_step = actor.step(measure_kl)

        alpha_loss = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
        self.alpha_opt.zero_grad(set_to_none=False)
        alpha_loss.backward()
        self.alpha_opt.step()

        if update_target:
            critic.polyak(self.cfg.tau)
        return UpdateResult(
            NetworkUpdate(critic_loss.item(), *critic_step, layers=critic_layers),
            NetworkUpdate(actor_loss.item(), *actor_step, layers=actor_layers),
            alpha.item(),
            fisher_seconds,
        )

    # --- checkpoints --------------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        return {
            **self.actor.state_dict("actor"),
            **self.critic.state_dict("critic"),
            "log_alpha": self.log_alpha.detach().clone(),
            "alpha_opt": self.alpha_opt.state_dict(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.actor.load_state_dict("actor", state)
        self.critic.load_state_dict("critic", state)
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.alpha_opt.load_state_dict(state["alpha_opt"])
