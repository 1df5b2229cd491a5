"""Soft Actor-Critic (Haarnoja et al. 2018b): twin critics with Polyak targets, automatic
temperature, and the diagonal Fisher of either network taken from the update's own forward.

Every network is flattened (:func:`fgsf.flatten_parameters`), so a scrub, a Polyak step or a
Gaussian perturbation is one operation on one buffer.
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from fgsf.config import TrainConfig
from fgsf.fisher import LayerGrad, LayerTape
from fgsf.flat import FlatParameters, flatten_parameters
from fgsf.metrics import layer_gaussians, weight_kl
from fgsf.networks import Actor, TwinCritic
from fgsf.replay import Batch

__all__ = ["SAC", "UpdateResult"]


@dataclass
class UpdateResult:
    critic_loss: float
    actor_loss: float
    alpha: float
    # Diagonal Fisher (mean over the batch) of the networks asked for (not with K-FAC), else None.
    critic_fisher: torch.Tensor | None = None
    actor_fisher: torch.Tensor | None = None
    fisher_seconds: float = 0.0
    # The layers' inputs and per-sample output gradients behind those Fishers (for K-FAC).
    critic_layers: list[LayerGrad] | None = None
    actor_layers: list[LayerGrad] | None = None
    # Σ‖Δθ‖² of this update's optimiser step, per network (float64).
    critic_step_sq: float = 0.0
    actor_step_sq: float = 0.0
    # With ``measure_kl``: Σ over layers of the KL between Gaussian fits of the layer's weights
    # before and after this update's optimiser step (:func:`fgsf.metrics.weight_kl`), else NaN.
    critic_update_kl: float = math.nan
    actor_update_kl: float = math.nan


@torch.no_grad()
def _step(optimizer: torch.optim.Optimizer, flat: FlatParameters, module: nn.Module,
          measure_kl: bool) -> tuple[float, float]:
    """``optimizer.step()``; returns Σ‖Δθ‖² of the step on ``module`` (float64) and, with
    ``measure_kl``, the KL between its layers' weight distributions before and after (else NaN)."""
    before = flat.params.clone()
    fits = layer_gaussians(module) if measure_kl else None
    optimizer.step()
    kl = math.nan if fits is None else weight_kl(fits, layer_gaussians(module))
    return float(before.sub_(flat.params).square_().sum(dtype=torch.float64)), kl


class SAC:
    """The agent: networks, optimisers, temperature, and one gradient step at a time."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: TrainConfig, device: torch.device) -> None:
        self.obs_dim, self.act_dim, self.cfg, self.device = obs_dim, act_dim, cfg, device
        self.target_entropy = -float(act_dim)
        self.build()

    def build(self) -> None:
        """Brand-new networks, targets, temperature and optimiser state (a reset uses this too)."""
        cfg = self.cfg
        self.actor = Actor(self.obs_dim, self.act_dim, cfg.hidden).to(self.device)
        self.critic = TwinCritic(self.obs_dim, self.act_dim, cfg.hidden).to(self.device)
        self.critic_target = TwinCritic(self.obs_dim, self.act_dim, cfg.hidden).to(self.device)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.actor_flat: FlatParameters = flatten_parameters(self.actor)
        self.critic_flat: FlatParameters = flatten_parameters(self.critic)
        self.target_flat: FlatParameters = flatten_parameters(self.critic_target)
        self.actor_tape, self.critic_tape = LayerTape(self.actor), LayerTape(self.critic)
        self.log_alpha = torch.zeros(1, device=self.device, requires_grad=True)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.lr)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=cfg.lr)

    @property
    def alpha(self) -> float:
        return float(self.log_alpha.detach().exp())

    @torch.no_grad()
    def act(self, obs: np.ndarray, *, deterministic: bool) -> np.ndarray:
        o = torch.as_tensor(obs, device=self.device).unsqueeze(0)
        if deterministic:
            mean, _ = self.actor(o)
            return torch.tanh(mean)[0].cpu().numpy()
        return self.actor.sample(o)[0][0].cpu().numpy()

    # --- the Fisher of each network -----------------------------------------------------------

    def _critic_output_grads(self, q1: torch.Tensor, q2: torch.Tensor, y: torch.Tensor,
                             kind: str) -> list[torch.Tensor]:
        """Per-sample ∂ℓ/∂Q for the critic Fisher of ``kind`` (loss ℓ = ½ (Q − target)²)."""
        if kind == "mc":  # target ~ N(Q, 1): ∂ℓ/∂Q = −ε, ε ~ N(0, 1)
            return [torch.randn_like(q1), torch.randn_like(q2)]
        if kind == "exact":  # Gauss-Newton: E[(∂Q/∂θ)²]
            return [torch.ones_like(q1), torch.ones_like(q2)]
        return [(q1 - y).detach(), (q2 - y).detach()]  # empirical: the replay TD targets

    def _critic_layers(self, q1: torch.Tensor, q2: torch.Tensor, y: torch.Tensor) -> list[LayerGrad]:
        return self.critic_tape.layer_grads([q1, q2], self._critic_output_grads(q1, q2, y, self.cfg.fisher))

    def _actor_layers(self, u: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor) -> list[LayerGrad]:
        """For E[(∇φ log π(a|s))²] with a ~ π(·|s): the score of the sampled pre-tanh action."""
        score = Actor.gaussian_log_prob(u.detach(), mean, log_std)
        return self.actor_tape.layer_grads([score], [torch.ones_like(score)])

    def _diagonal(self, tape: LayerTape, layers: list[LayerGrad]) -> torch.Tensor | None:
        """The diagonal Fisher (batch mean); skipped (None) where K-FAC shapes the noise instead."""
        if self.cfg.fisher_structure == "kfac":
            return None
        return tape.squares(layers).div_(layers[0].inputs.shape[0])

    @torch.no_grad()
    def _td_target(self, batch: Batch) -> torch.Tensor:
        next_action, next_logp, *_ = self.actor.sample(batch.next_obs)
        tq1, tq2 = self.critic_target(batch.next_obs, next_action)
        soft_q = torch.min(tq1, tq2) - self.log_alpha.exp() * next_logp
        return batch.reward + self.cfg.gamma * (1.0 - batch.terminated) * soft_q

    def fisher(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        """The diagonal Fisher of (critic, actor) on ``batch``, without updating anything."""
        y = self._td_target(batch)
        with self.critic_tape:
            q1, q2 = self.critic(batch.obs, batch.action)
        with self.actor_tape:
            _, _, u, mean, log_std = self.actor.sample(batch.obs)
        critic, actor = self._critic_layers(q1, q2, y), self._actor_layers(u, mean, log_std)
        return (self.critic_tape.squares(critic).div_(q1.shape[0]),
                self.actor_tape.squares(actor).div_(u.shape[0]))

    # --- one update ---------------------------------------------------------------------------

    def update(self, batch: Batch, *, update_target: bool, critic_fisher: bool = False,
               actor_fisher: bool = False, measure_kl: bool = False) -> UpdateResult:
        """One SAC gradient step on critics, actor and temperature.

        With ``critic_fisher``/``actor_fisher`` it also returns that network's diagonal Fisher on
        this batch, from this update's own forward pass, at the weights just before the step;
        with ``measure_kl`` the weight-distribution KL of each network's optimiser step.
        """
        fisher_seconds = 0.0
        y = self._td_target(batch)
        with self.critic_tape if critic_fisher else contextlib.nullcontext():
            q1, q2 = self.critic(batch.obs, batch.action)
        critic_loss = 0.5 * ((q1 - y).square().mean() + (q2 - y).square().mean())
        cf = cl = None
        if critic_fisher:
            t0 = time.perf_counter()
            cl = self._critic_layers(q1, q2, y)
            cf = self._diagonal(self.critic_tape, cl)
            fisher_seconds += time.perf_counter() - t0
        self.critic_flat.zero_grad()
        critic_loss.backward()
        critic_step_sq, critic_kl = _step(self.critic_opt, self.critic_flat, self.critic, measure_kl)

        with self.actor_tape if actor_fisher else contextlib.nullcontext():
            action, logp, u, mean, log_std = self.actor.sample(batch.obs)
        # The actor's loss needs only ∂Q/∂a: with the critic's weights frozen, autograd skips
        # their gradients, half of the backward pass through the critic, which nothing uses.
        self.critic.requires_grad_(False)
        qa1, qa2 = self.critic(batch.obs, action)
        self.critic.requires_grad_(True)
        alpha = self.log_alpha.detach().exp()
        actor_loss = (alpha * logp - torch.min(qa1, qa2)).mean()
        af = al = None
        if actor_fisher:
            t0 = time.perf_counter()
            al = self._actor_layers(u, mean, log_std)
            af = self._diagonal(self.actor_tape, al)
            fisher_seconds += time.perf_counter() - t0
        self.actor_flat.zero_grad()
        actor_loss.backward()
        actor_step_sq, actor_kl = _step(self.actor_opt, self.actor_flat, self.actor, measure_kl)

        alpha_loss = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
        self.alpha_opt.zero_grad(set_to_none=False)
        alpha_loss.backward()
        self.alpha_opt.step()

        if update_target:
            with torch.no_grad():
                self.target_flat.params.lerp_(self.critic_flat.params, self.cfg.tau)
        return UpdateResult(critic_loss.item(), actor_loss.item(), alpha.item(), critic_fisher=cf,
                            actor_fisher=af, fisher_seconds=fisher_seconds, critic_layers=cl,
                            actor_layers=al, critic_step_sq=critic_step_sq,
                            actor_step_sq=actor_step_sq, critic_update_kl=critic_kl,
                            actor_update_kl=actor_kl)

    # --- checkpoints --------------------------------------------------------------------------

    def state_dict(self) -> dict[str, object]:
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "log_alpha": self.log_alpha.detach().clone(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "alpha_opt": self.alpha_opt.state_dict(),
        }

    def load_state_dict(self, state: dict[str, object]) -> None:
        self.actor.load_state_dict(state["actor"])  # type: ignore[arg-type]
        self.critic.load_state_dict(state["critic"])  # type: ignore[arg-type]
        self.critic_target.load_state_dict(state["critic_target"])  # type: ignore[arg-type]
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])  # type: ignore[arg-type]
        self.actor_opt.load_state_dict(state["actor_opt"])  # type: ignore[arg-type]
        self.critic_opt.load_state_dict(state["critic_opt"])  # type: ignore[arg-type]
        self.alpha_opt.load_state_dict(state["alpha_opt"])  # type: ignore[arg-type]
