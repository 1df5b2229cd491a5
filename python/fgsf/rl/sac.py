"""Soft Actor-Critic (Haarnoja et al. 2018b), written once for K members: twin critics with
Polyak targets, automatic temperature, and, when asked, each network's layer tape of the
update's own forward, from which an intervention builds the diagonal or Kronecker-factored
Fisher it needs.

A :class:`Learner` holds every member's networks as member-major rows
(:class:`~fgsf.rl.networks.NetworkRows`) and updates them all in one batched forward and
backward; a single run is a learner of one member (:class:`SAC`). Member k's :class:`Agent` is
what a run sees: modules whose parameters are views of row k, so acting, the Fisher, the
diagnostics and every intervention are one run's code. Every draw the update makes for member k
(the reparameterisation noise of the target and the actor, the sampled critic targets of the
Monte-Carlo Fisher) comes from member k's own generators, and the members' losses are summed, so
a member's numbers are the same whichever members share its learner.

The agent knows nothing of interventions: it has its own small :class:`SACConfig` and returns
an :class:`UpdateResult` named per network.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import torch

from fgsf.fisher import LayerGrad
from fgsf.rl.adam import RowAdam
from fgsf.rl.metrics import layer_gaussians, weight_kl
from fgsf.rl.networks import Actor, BatchTape, Network, NetworkRows, TwinCritic
from fgsf.rl.replay import Batch

__all__ = [
    "NO_FISHER",
    "SAC",
    "Agent",
    "FisherRequest",
    "Learner",
    "NetworkUpdate",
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
    # The actor's log σ head (a key of fgsf.rl.networks.LOG_STD_RANGES).
    log_std: str = "clip"


def critic_output_grads(
    q: torch.Tensor, y: torch.Tensor, kind: str, eps: torch.Tensor | None = None
) -> torch.Tensor:
    """Per-sample ∂ℓ/∂Q for the critic Fisher of ``kind`` (loss ℓ = ½ (Q − target)²), for
    ``q`` of any shape whose last dimension is the batch's (``y`` broadcast to it); ``mc`` takes
    its standard normal ``eps`` of ``q``'s shape (drawn from torch's generator if not given)."""
    if kind == "mc":  # target ~ N(Q, 1): ∂ℓ/∂Q = −ε, ε ~ N(0, 1)
        return torch.randn_like(q) if eps is None else eps
    if kind == "exact":  # Gauss-Newton: E[(∂Q/∂θ)²]
        return torch.ones_like(q)
    return (q - y).detach()  # empirical: the replay TD targets


class FisherRequest(NamedTuple):
    """Which networks' layer tapes an update must return (for their Fisher)."""

    critic: bool = False
    actor: bool = False


NO_FISHER = FisherRequest()


@dataclass
class NetworkUpdate:
    """What one update did to one network."""

    loss: float
    step_sq: float  # Σ‖Δθ‖² of the optimiser step (float64; NaN unless step norms were asked)
    update_kl: float = math.nan  # with measure: KL of its layers' weight fits across the step
    grad_norm: float = math.nan  # with measure: ‖∇θ loss‖ of the step (float64)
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


class Agent:
    """Member ``k`` of a :class:`Learner`, as one run's agent: its networks and temperature
    (views of row k), acting, the diagonal Fisher of a batch, and :meth:`build`, which a reset
    calls. Its update noise comes from :attr:`noise`, a generator of its own seeded from
    torch's when the agent is made, and kept across resets; the sampled targets of the critic's
    Monte-Carlo Fisher from :attr:`fisher_noise`, seeded from :attr:`noise`'s seed without
    drawing from it, so that taping a Fisher leaves the update's stream as it is."""

    actor: Network[Actor]
    critic: Network[TwinCritic]
    networks: dict[str, Network[Any]]
    log_alpha: torch.Tensor

    def __init__(self, learner: Learner, k: int) -> None:
        if k != len(learner.members):
            raise ValueError(f"members are made in order: expected {len(learner.members)}, got {k}")
        self.learner, self.k = learner, k
        self.cfg, self.device = learner.cfg, learner.device
        self.obs_dim, self.act_dim = learner.obs_dim, learner.act_dim
        self.build()
        self.noise = torch.Generator(device=self.device)
        self.noise.manual_seed(int(torch.randint(0, 2**62, (1,))))
        self.fisher_noise = torch.Generator(device=self.device)
        self.fisher_noise.manual_seed(self.noise.initial_seed() ^ 0x5DEECE66D)
        learner.members.append(self)

    @torch.no_grad()
    def build(self) -> None:
        """Brand-new networks, target, temperature and optimiser state for this member alone:
        actor, critic and target critic drawn from torch's generator in that order (the
        target is drawn, then overwritten with the critic's weights)."""
        learner, k = self.learner, self.k
        dims = (self.obs_dim, self.act_dim, self.cfg.hidden)
        actor = Actor(*dims, self.cfg.log_std).to(self.device)
        critic = TwinCritic(*dims).to(self.device)
        target = TwinCritic(*dims).to(self.device)
        self.actor = Network(actor, learner.actor, k)
        self.critic = Network(critic, learner.critic, k, target)
        self.networks = {"critic": self.critic, "actor": self.actor}
        self.log_alpha = learner.log_alpha.detach()[k]
        self.log_alpha.zero_()
        for adam in (learner.actor.adam, learner.critic.adam, learner.alpha_adam):
            adam.forget(k)

    @property
    def alpha(self) -> float:
        return float(self.log_alpha.exp())

    @torch.no_grad()
    def act(self, obs: np.ndarray, *, deterministic: bool) -> np.ndarray:
        o = torch.as_tensor(obs, device=self.device).unsqueeze(0)
        if deterministic:
            mean, _ = self.actor.module(o)
            return torch.tanh(mean)[0].cpu().numpy()
        return self.actor.module.sample(o)[0][0].cpu().numpy()

    @torch.no_grad()
    def td_target(self, batch: Batch) -> torch.Tensor:
        """The soft TD target of ``batch`` from this agent's modules (next actions drawn from
        torch's generator)."""
        next_action, next_logp, *_ = self.actor.module.sample(batch.next_obs)
        assert self.critic.target is not None
        tq1, tq2 = self.critic.target(batch.next_obs, next_action)
        return td_target(batch, tq1, tq2, self.log_alpha.exp(), next_logp, self.cfg.gamma)

    def fisher(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        """The diagonal Fisher of (critic, actor) on ``batch``, without updating anything
        (its noise from torch's generator)."""
        y = self.td_target(batch)
        with self.critic.tape:
            q1, q2 = self.critic.module(batch.obs, batch.action)
        with self.actor.tape:
            _, _, u, mean, log_std = self.actor.module.sample(batch.obs)
        q = torch.stack([q1, q2])
        critic_layers = self.critic.tape.layer_grads(
            [q], [critic_output_grads(q, y, self.cfg.critic_fisher)]
        )
        score = Actor.gaussian_log_prob(u.detach(), mean, log_std)
        actor_layers = self.actor.tape.layer_grads([score], [torch.ones_like(score)])
        return (
            self.critic.diagonal_fisher(critic_layers),
            self.actor.diagonal_fisher(actor_layers),
        )

    def state_dict(self) -> dict[str, Any]:
        """What a checkpoint keeps of the agent: its parameters, moments and update generator,
        each network's as vectors of its parameters (no padding)."""
        learner, k = self.learner, self.k
        assert self.critic.target_flat is not None
        return {
            "actor": self.actor.flat.vector().clone(),
            "critic": self.critic.flat.vector().clone(),
            "critic_target": self.critic.target_flat.vector().clone(),
            "log_alpha": self.log_alpha.clone(),
            "actor_adam": learner.actor.adam_state(k),
            "critic_adam": learner.critic.adam_state(k),
            "alpha_adam": learner.alpha_adam.state_dict(k),
            "noise": self.noise.get_state(),
            "fisher_noise": self.fisher_noise.get_state(),
        }

    @torch.no_grad()
    def load_state_dict(self, state: dict[str, Any]) -> None:
        learner, k = self.learner, self.k
        assert self.critic.target_flat is not None
        for flat, name in (
            (self.actor.flat, "actor"),
            (self.critic.flat, "critic"),
            (self.critic.target_flat, "critic_target"),
        ):
            with flat.editing() as params:
                params.copy_(state[name])
        self.log_alpha.copy_(state["log_alpha"])
        learner.actor.load_adam_state(k, state["actor_adam"])
        learner.critic.load_adam_state(k, state["critic_adam"])
        learner.alpha_adam.load_state_dict(k, state["alpha_adam"])
        self.noise.set_state(state["noise"])
        self.fisher_noise.set_state(state["fisher_noise"])


def td_target(
    batch: Batch,
    tq1: torch.Tensor,
    tq2: torch.Tensor,
    alpha: torch.Tensor,
    next_logp: torch.Tensor,
    gamma: float,
) -> torch.Tensor:
    """The soft TD target r + γ (1 − done) (min(Q̄₁, Q̄₂) − α log π(a'|s'))."""
    soft_q = torch.min(tq1, tq2) - alpha * next_logp
    return batch.reward + gamma * (1.0 - batch.terminated) * soft_q


class Learner:
    """K members' networks, optimisers and temperatures, updated together; ``members[k]`` is
    member k's :class:`Agent` (made in order with :meth:`member`, each drawing its weights
    from torch's generator of that moment)."""

    def __init__(
        self, size: int, obs_dim: int, act_dim: int, cfg: SACConfig, device: torch.device
    ) -> None:
        if cfg.critic_fisher not in CRITIC_FISHERS:
            raise ValueError(
                f"critic_fisher must be one of {', '.join(CRITIC_FISHERS)}, "
                f"got {cfg.critic_fisher!r}"
            )
        self.size, self.obs_dim, self.act_dim = size, obs_dim, act_dim
        self.cfg, self.device = cfg, device
        self.target_entropy = -float(act_dim)
        dims = (obs_dim, act_dim, cfg.hidden)
        with torch.random.fork_rng(devices=[]):  # the templates only give the layout
            self.actor = NetworkRows(
                Actor(*dims, cfg.log_std), size, cfg.lr, target=False, heads=1, device=device
            )
            self.critic = NetworkRows(
                TwinCritic(*dims), size, cfg.lr, target=True, heads=TwinCritic.HEADS, device=device
            )
        self.log_alpha = torch.zeros(size, 1, device=device, requires_grad=True)
        self.alpha_adam = RowAdam((size, 1), cfg.lr, device)
        self.members: list[Agent] = []

    def member(self, k: int) -> Agent:
        """Makes member ``k`` (in order: 0, 1, …) and returns it."""
        return Agent(self, k)

    # --- the batched networks -----------------------------------------------------------

    def _critic(
        self, flat: torch.Tensor, obs: torch.Tensor, action: torch.Tensor, tape: BatchTape | None
    ) -> torch.Tensor:
        """Both critics of every member: ``[K, 2, N]``."""
        x = torch.cat([obs, action], dim=-1)  # [K, N, in]
        heads = self.critic.heads
        x = x.unsqueeze(1).expand(-1, heads, -1, -1).reshape(-1, *x.shape[1:])
        return self.critic.mlp(flat, x, tape).view(self.size, heads, -1)

    def _actor(
        self, flat: torch.Tensor, obs: torch.Tensor, tape: BatchTape | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return Actor.head(self.actor.mlp(flat, obs, tape), self.cfg.log_std)

    def _noise(self, shape: tuple[int, ...], asked: Sequence[bool] | None = None) -> torch.Tensor:
        """``[K, *shape]`` standard normal draws, row k from member k's update generator; with
        ``asked``, from its Fisher generator instead (zeros for members not asked)."""
        rows = [
            torch.randn(
                shape, generator=m.noise if asked is None else m.fisher_noise, device=self.device
            )
            if asked is None or asked[m.k]
            else torch.zeros(shape, device=self.device)
            for m in self.members
        ]
        return torch.stack(rows)

    def _member_layers(
        self, network: str, taped: list[tuple[torch.Tensor, torch.Tensor]], asked: list[bool]
    ) -> list[list[LayerGrad] | None]:
        """Each asking member's layers as its network's :class:`LayerGrad` list (head by head,
        in ``module.parameters()`` order)."""
        heads = self.critic.heads if network == "critic" else 1
        out: list[list[LayerGrad] | None] = []
        for k, want in enumerate(asked):
            if not want:
                out.append(None)
                continue
            modules = iter(self.members[k].networks[network].layers)
            out.append(
                [
                    LayerGrad(next(modules), a[k * heads + h], d[k * heads + h])
                    for h in range(heads)
                    for a, d in taped
                ]
            )
        return out

    def _fits(self, network: str, measure: bool) -> list[torch.Tensor] | None:
        if not measure:
            return None
        return [layer_gaussians(m.networks[network].module) for m in self.members]

    def _grad_norms(self, grad: torch.Tensor, measure: bool) -> list[float]:
        if not measure:
            return [math.nan] * self.size
        return grad.reshape(self.size, -1).square().sum(1, dtype=torch.float64).sqrt().tolist()

    def _kls(self, network: str, before: list[torch.Tensor] | None) -> list[float]:
        if before is None:
            return [math.nan] * self.size
        return [
            weight_kl(fits, layer_gaussians(m.networks[network].module))
            for fits, m in zip(before, self.members, strict=True)
        ]

    def _step(
        self, network: str, loss: torch.Tensor, measure: bool, step_norms: bool
    ) -> tuple[list[float], list[float], list[float]]:
        """One optimiser step of every member's ``network`` on its summed ``loss``: each
        member's Σ‖Δθ‖² (with ``step_norms``), and with ``measure`` the step's weight KL and
        the gradient's norm (NaN otherwise)."""
        net = self.critic if network == "critic" else self.actor
        (grad,) = torch.autograd.grad(loss.sum(), [net.params])
        fits = self._fits(network, measure)  # before the step
        norm = self._grad_norms(grad, measure)
        sq = net.step(grad, measure=step_norms)
        return sq, self._kls(network, fits), norm

    # --- one update of every member -------------------------------------------------------

    def update(
        self,
        batches: Sequence[Batch],
        fisher: Sequence[FisherRequest],
        *,
        update_target: bool,
        measure: bool = False,
        step_norms: bool = True,
    ) -> list[UpdateResult]:
        """One SAC gradient step on critics, actor and temperature of every member, member k on
        ``batches[k]``; ``fisher[k]`` names the networks whose layer tapes member k's result
        returns (see :class:`NetworkUpdate`); with ``measure`` (a logged update), the
        weight-distribution KL of each network's optimiser step and its gradient's norm; with
        ``step_norms``, its Σ‖Δθ‖²."""
        if len(batches) != self.size or len(fisher) != self.size:
            raise ValueError(
                f"an update of {self.size} members needs {self.size} batches and Fisher "
                f"requests, got {len(batches)} and {len(fisher)}"
            )
        if self.size == 1:  # one member: views, no copy
            batch = Batch(*(f.unsqueeze(0) for f in batches[0]))
        else:
            batch = Batch(*(torch.stack(f) for f in zip(*batches)))
        critic, actor, cfg = self.critic, self.actor, self.cfg
        n, act_dim = batch.action.shape[1], self.act_dim
        want_critic = [r.critic for r in fisher]
        want_actor = [r.actor for r in fisher]
        next_eps = self._noise((n, act_dim))
        eps = self._noise((n, act_dim))
        mc = cfg.critic_fisher == "mc" and any(want_critic)
        target_eps = self._noise((critic.heads, n), want_critic) if mc else None

        with torch.no_grad():
            mean, log_std = self._actor(actor.params.detach(), batch.next_obs)
            next_action, next_logp, *_ = Actor.sample_from(mean, log_std, next_eps)
            assert critic.target is not None
            tq = self._critic(critic.target, batch.next_obs, next_action, None)
            alpha = self.log_alpha.detach().exp()
            y = td_target(batch, tq[:, 0], tq[:, 1], alpha, next_logp, cfg.gamma)

        tape = BatchTape() if any(want_critic) else None
        q = self._critic(critic.params, batch.obs, batch.action, tape)
        critic_loss = 0.5 * (q - y.unsqueeze(1)).square().mean(2).sum(1)  # [K]
        critic_layers: list[list[LayerGrad] | None] = [None] * self.size
        fisher_seconds = 0.0
        if tape is not None:
            t0 = time.perf_counter()
            grads = critic_output_grads(q, y.unsqueeze(1), cfg.critic_fisher, target_eps)
            critic_layers = self._member_layers("critic", tape.grads([q], [grads]), want_critic)
            fisher_seconds += time.perf_counter() - t0
        critic_sq, critic_kl, critic_norm = self._step("critic", critic_loss, measure, step_norms)

        tape = BatchTape() if any(want_actor) else None
        mean, log_std = self._actor(actor.params, batch.obs, tape)
        action, logp, u, mean, log_std = Actor.sample_from(mean, log_std, eps)
        # ∂Q/∂a through the stepped critic; only the actor's weights get gradients.
        qa = self._critic(critic.params.detach(), batch.obs, action, None)
        actor_loss = (alpha * logp - qa.min(1).values).mean(1)
        actor_layers: list[list[LayerGrad] | None] = [None] * self.size
        if tape is not None:
            t0 = time.perf_counter()
            score = Actor.gaussian_log_prob(u.detach(), mean, log_std)
            taped = tape.grads([score], [torch.ones_like(score)])
            actor_layers = self._member_layers("actor", taped, want_actor)
            fisher_seconds += time.perf_counter() - t0
        actor_sq, actor_kl, actor_norm = self._step("actor", actor_loss, measure, step_norms)

        alpha_loss = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean(1)
        (grad,) = torch.autograd.grad(alpha_loss.sum(), [self.log_alpha])
        self.alpha_adam.step(self.log_alpha, grad)

        if update_target:
            critic.polyak(cfg.tau)
        closs, aloss, a = critic_loss.tolist(), actor_loss.tolist(), alpha.view(-1).tolist()
        return [
            UpdateResult(
                NetworkUpdate(
                    closs[k], critic_sq[k], critic_kl[k], critic_norm[k], critic_layers[k]
                ),
                NetworkUpdate(aloss[k], actor_sq[k], actor_kl[k], actor_norm[k], actor_layers[k]),
                a[k],
                fisher_seconds / self.size,  # each member's share
            )
            for k in range(self.size)
        ]


class SAC(Agent):
    """The agent of one run with a learner of its own: K = 1 of the same update."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: SACConfig, device: torch.device) -> None:
        super().__init__(Learner(1, obs_dim, act_dim, cfg, device), 0)

    def update(
        self,
        batch: Batch,
        *,
        update_target: bool,
        fisher: FisherRequest = NO_FISHER,
        measure: bool = False,
        step_norms: bool = True,
    ) -> UpdateResult:
        """One SAC gradient step on critics, actor and temperature (see :meth:`Learner.update`)."""
        (result,) = self.learner.update(
            [batch],
            [fisher],
            update_target=update_target,
            measure=measure,
            step_norms=step_norms,
        )
        return result
