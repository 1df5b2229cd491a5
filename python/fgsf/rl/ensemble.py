"""K SAC agents of one task and architecture as one batched model: each network's weights of
every member in one ``[K, P]`` buffer, one batched forward and backward per update.

Member k's row is laid out exactly as a single run's flat buffer (``module.parameters()``
order), and :class:`MemberAgent` is a single-run view onto it: its modules' parameters are
views of row k, so acting, the diagonal Fisher, the diagnostics and every intervention (a
scrub writes row k in place, a reset rebuilds member k only) are the single-run code, unchanged.
Only the update is batched (:meth:`EnsembleSAC.update`): ``torch.baddbmm`` over the member axis,
Adam elementwise on the ``[K, P]`` buffers with a step count per member (:class:`RowAdam`), and
the per-member losses summed, so that no member's numbers ever reach another's gradient.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

from fgsf.fisher import LayerGrad
from fgsf.flat import parameter_offsets
from fgsf.rl.metrics import layer_gaussians, weight_kl
from fgsf.rl.networks import Actor, BaseNetwork, TwinCritic, _linears
from fgsf.rl.replay import Batch
from fgsf.rl.sac import (
    Agent,
    FisherRequest,
    NetworkUpdate,
    SACConfig,
    UpdateResult,
    critic_output_grads,
)

__all__ = ["EnsembleNetwork", "EnsembleSAC", "MemberAgent", "MemberNetwork", "RowAdam"]

BETAS, EPS = (0.9, 0.999), 1e-8  # torch.optim.Adam's defaults, which single runs use


class RowAdam:
    """Adam on a ``[K, P]`` buffer, each row its own optimiser with its own step count, so a
    reset member restarts its bias correction: torch.optim.Adam's update, elementwise."""

    def __init__(self, shape: tuple[int, int], lr: float, device: torch.device) -> None:
        self.lr = lr
        self.m = torch.zeros(shape, device=device)
        self.v = torch.zeros(shape, device=device)
        self.steps = torch.zeros(shape[0], 1, dtype=torch.float64, device=device)

    @torch.no_grad()
    def step(self, params: torch.Tensor, grad: torch.Tensor) -> None:
        (b1, b2), m, v = BETAS, self.m, self.v
        self.steps += 1
        m.lerp_(grad, 1 - b1)
        v.mul_(b2).addcmul_(grad, grad, value=1 - b2)
        step_size = (self.lr / (1 - b1**self.steps)).float()
        root_bc2 = (1 - b2**self.steps).sqrt().float()
        params.sub_(m / (v.sqrt() / root_bc2 + EPS) * step_size)

    @torch.no_grad()
    def forget(self, member: int, columns: slice = slice(None)) -> None:
        """Member ``member``'s moments of ``columns`` start afresh; all of them: also its step
        count, as a new optimiser's."""
        self.m[member, columns] = 0.0
        self.v[member, columns] = 0.0
        if columns == slice(None):
            self.steps[member] = 0.0

    def state_dict(self, member: int) -> dict[str, torch.Tensor]:
        return {
            "m": self.m[member].clone(),
            "v": self.v[member].clone(),
            "steps": self.steps[member].clone(),
        }

    @torch.no_grad()
    def load_state_dict(self, member: int, state: dict[str, torch.Tensor]) -> None:
        self.m[member] = state["m"]
        self.v[member] = state["v"]
        self.steps[member] = state["steps"]


class EnsembleNetwork:
    """One network of all K members: weights ``[K, P]`` (the autograd leaf), their Adam, and
    the Polyak target's ``[K, P]`` when the network has one. ``template`` gives the layout."""

    def __init__(
        self, template: nn.Module, members: int, lr: float, target: bool, device: torch.device
    ) -> None:
        _, numel = parameter_offsets(template)
        self.params = torch.zeros(members, numel, device=device, requires_grad=True)
        self.target = torch.zeros(members, numel, device=device) if target else None
        self.adam = RowAdam((members, numel), lr, device)
        self._shapes = [p.shape for p in template.parameters()]
        self._sizes = [p.numel() for p in template.parameters()]
        self.depth = len(_linears(template))

    def layers(self, flat: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Each ``nn.Linear``'s ``(weight [K, out, in], bias [K, out])`` as views of ``flat``."""
        k = flat.shape[0]
        pieces = [
            t.view(k, *shape)
            for t, shape in zip(flat.split(self._sizes, dim=1), self._shapes, strict=True)
        ]
        return list(zip(pieces[0::2], pieces[1::2], strict=True))

    @torch.no_grad()
    def step(self, grad: torch.Tensor) -> torch.Tensor:
        """One Adam step of every member; returns each member's Σ‖Δθ‖² (float64, ``[K]``)."""
        before = self.params.detach().clone()
        self.adam.step(self.params, grad)
        return before.sub_(self.params).square_().sum(1, dtype=torch.float64)


class _Tape:
    """The layer inputs and pre-activation outputs of one batched forward."""

    def __init__(self) -> None:
        self.inputs: list[torch.Tensor] = []
        self.outputs: list[torch.Tensor] = []

    def grads(
        self, outputs: Sequence[torch.Tensor], grad_outputs: Sequence[torch.Tensor]
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Each layer's ``(inputs [K, N, in], per-sample output gradients [K, N, out])``."""
        deltas = torch.autograd.grad(
            list(outputs), self.outputs, list(grad_outputs), retain_graph=True
        )
        return [(a.detach(), d) for a, d in zip(self.inputs, deltas, strict=True)]


def _mlp(
    x: torch.Tensor, layers: list[tuple[torch.Tensor, torch.Tensor]], tape: _Tape | None
) -> torch.Tensor:
    """:func:`fgsf.rl.networks.mlp`'s forward for every member at once (``x``: [K, N, in])."""
    for i, (w, b) in enumerate(layers):
        z = torch.baddbmm(b.unsqueeze(1), x, w.transpose(1, 2))
        if tape is not None:
            tape.inputs.append(x)
            tape.outputs.append(z)
        x = torch.relu(z) if i < len(layers) - 1 else z
    return x


class MemberNetwork(BaseNetwork[Any]):
    """Member ``k``'s view of an :class:`EnsembleNetwork`: the module's parameters (and its
    target's) are views of row k, so writing the module writes the ensemble."""

    def __init__(
        self, module: nn.Module, ensemble: EnsembleNetwork, k: int, target: nn.Module | None
    ) -> None:
        rows = ensemble.target[k] if ensemble.target is not None else None
        super().__init__(module, target, out=ensemble.params.detach()[k], target_out=rows)
        self.ensemble, self.k = ensemble, k
        self._offsets, _ = parameter_offsets(module)

    def forget_moments(self, params: list[nn.Parameter]) -> None:
        for p in params:
            start = self._offsets[p]
            self.ensemble.adam.forget(self.k, slice(start, start + p.numel()))


class MemberAgent(Agent):
    """Member ``k`` of an :class:`EnsembleSAC`, as a single-run agent: what the trainer and
    the interventions use. :meth:`build` (a reset) draws new weights for member k alone, from
    torch's generator in the same order as :meth:`fgsf.rl.sac.SAC.build`."""

    def __init__(self, ensemble: EnsembleSAC, k: int) -> None:
        self.ensemble, self.k = ensemble, k
        super().__init__(ensemble.obs_dim, ensemble.act_dim, ensemble.cfg, ensemble.device)

    @torch.no_grad()
    def build(self) -> None:
        ens, k = self.ensemble, self.k
        actor, critic, target = self._new_modules()
        self.actor = MemberNetwork(actor, ens.actor, k, None)
        self.critic = MemberNetwork(critic, ens.critic, k, target)
        self.networks = {"critic": self.critic, "actor": self.actor}
        self.log_alpha = ens.log_alpha.detach()[k]
        self.log_alpha.zero_()
        for adam in (ens.actor.adam, ens.critic.adam, ens.alpha_adam):
            adam.forget(k)

    def state_dict(self) -> dict[str, Any]:
        ens, k = self.ensemble, self.k
        assert ens.critic.target is not None
        return {
            "actor": ens.actor.params.detach()[k].clone(),
            "critic": ens.critic.params.detach()[k].clone(),
            "critic_target": ens.critic.target[k].clone(),
            "log_alpha": self.log_alpha.clone(),
            "actor_adam": ens.actor.adam.state_dict(k),
            "critic_adam": ens.critic.adam.state_dict(k),
            "alpha_adam": ens.alpha_adam.state_dict(k),
        }

    @torch.no_grad()
    def load_state_dict(self, state: dict[str, Any]) -> None:
        ens, k = self.ensemble, self.k
        self.actor.flat.params.copy_(state["actor"])
        self.critic.flat.params.copy_(state["critic"])
        assert self.critic.target_flat is not None
        self.critic.target_flat.params.copy_(state["critic_target"])
        self.log_alpha.copy_(state["log_alpha"])
        ens.actor.adam.load_state_dict(k, state["actor_adam"])
        ens.critic.adam.load_state_dict(k, state["critic_adam"])
        ens.alpha_adam.load_state_dict(k, state["alpha_adam"])


class EnsembleSAC:
    """K members' networks, optimisers and temperatures, updated together.

    ``members[k]`` is member k's :class:`MemberAgent`; building it (at construction, as each
    member's trainer sets up) draws its weights from torch's generator of that moment.
    """

    def __init__(
        self, members: int, obs_dim: int, act_dim: int, cfg: SACConfig, device: torch.device
    ) -> None:
        self.size, self.obs_dim, self.act_dim, self.cfg, self.device = (
            members,
            obs_dim,
            act_dim,
            cfg,
            device,
        )
        self.target_entropy = -float(act_dim)
        dims = (obs_dim, act_dim, cfg.hidden)
        with torch.random.fork_rng(devices=[]):  # the templates only give the layout
            self.actor = EnsembleNetwork(Actor(*dims), members, cfg.lr, False, device)
            self.critic = EnsembleNetwork(TwinCritic(*dims), members, cfg.lr, True, device)
        self.log_alpha = torch.zeros(members, 1, device=device, requires_grad=True)
        self.alpha_adam = RowAdam((members, 1), cfg.lr, device)
        self.members: list[MemberAgent] = []

    def member(self, k: int) -> MemberAgent:
        """Builds member ``k`` (in order: 0, 1, …) and returns it."""
        if k != len(self.members):
            raise ValueError(f"members are built in order: expected {len(self.members)}, got {k}")
        self.members.append(MemberAgent(self, k))
        return self.members[-1]

    # --- the batched networks -----------------------------------------------------------

    def _critic(
        self, flat: torch.Tensor, obs: torch.Tensor, action: torch.Tensor, tape: _Tape | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        layers = self.critic.layers(flat)
        x = torch.cat([obs, action], dim=-1)
        depth = self.critic.depth // 2
        q1 = _mlp(x, layers[:depth], tape).squeeze(-1)
        q2 = _mlp(x, layers[depth:], tape).squeeze(-1)
        return q1, q2

    def _actor(
        self, flat: torch.Tensor, obs: torch.Tensor, tape: _Tape | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return Actor.head(_mlp(obs, self.actor.layers(flat), tape))

    @torch.no_grad()
    def _td_target(self, batch: Batch) -> torch.Tensor:
        next_action, next_logp, *_ = Actor.sample_from(
            *self._actor(self.actor.params.detach(), batch.next_obs)
        )
        assert self.critic.target is not None
        tq1, tq2 = self._critic(self.critic.target, batch.next_obs, next_action, None)
        soft_q = torch.min(tq1, tq2) - self.log_alpha.detach().exp() * next_logp
        return batch.reward + self.cfg.gamma * (1.0 - batch.terminated) * soft_q

    def _member_layers(
        self, network: str, taped: list[tuple[torch.Tensor, torch.Tensor]], asked: list[bool]
    ) -> list[list[LayerGrad] | None]:
        """Each asking member's layers as its single-run network's :class:`LayerGrad` list."""
        out: list[list[LayerGrad] | None] = []
        for k, want in enumerate(asked):
            if not want:
                out.append(None)
                continue
            modules = self.members[k].networks[network].layers
            out.append([LayerGrad(m, a[k], d[k]) for m, (a, d) in zip(modules, taped, strict=True)])
        return out

    def _kls(self, network: str, before: list[Any] | None) -> list[float]:
        if before is None:
            return [float("nan")] * self.size
        return [
            weight_kl(fits, layer_gaussians(m.networks[network].module))
            for fits, m in zip(before, self.members, strict=True)
        ]

    def _fits(self, network: str, measure: bool) -> list[Any] | None:
        return (
            [layer_gaussians(m.networks[network].module) for m in self.members] if measure else None
        )

    # --- one update of every member -------------------------------------------------------

    def update(
        self,
        batch: Batch,
        *,
        update_target: bool,
        fisher: Sequence[FisherRequest],
        measure_kl: bool = False,
    ) -> list[UpdateResult]:
        """One SAC step of every member on its rows of ``batch`` (fields ``[K, N, …]``);
        member k's result is what :meth:`fgsf.rl.sac.SAC.update` would return for it."""
        critic, actor = self.critic, self.actor
        want_critic = [r.critic for r in fisher]
        want_actor = [r.actor for r in fisher]
        y = self._td_target(batch)
        tape = _Tape() if any(want_critic) else None
        q1, q2 = self._critic(critic.params, batch.obs, batch.action, tape)
        critic_loss = 0.5 * ((q1 - y).square().mean(1) + (q2 - y).square().mean(1))  # [K]
        critic_layers: list[list[LayerGrad] | None] = [None] * self.size
        fisher_seconds = 0.0
        if tape is not None:
            t0 = time.perf_counter()
            grads = critic_output_grads(q1, q2, y, self.cfg.critic_fisher)
            critic_layers = self._member_layers("critic", tape.grads([q1, q2], grads), want_critic)
            fisher_seconds += time.perf_counter() - t0
        (grad,) = torch.autograd.grad(critic_loss.sum(), [critic.params])
        fits = self._fits("critic", measure_kl)
        critic_sq = critic.step(grad)
        critic_kl = self._kls("critic", fits)

        tape = _Tape() if any(want_actor) else None
        action, logp, u, mean, log_std = Actor.sample_from(
            *self._actor(actor.params, batch.obs, tape)
        )
        # ∂Q/∂a through the stepped critic; only the actor's weights get gradients.
        qa1, qa2 = self._critic(critic.params.detach(), batch.obs, action, None)
        alpha = self.log_alpha.detach().exp()
        actor_loss = (alpha * logp - torch.min(qa1, qa2)).mean(1)
        actor_layers: list[list[LayerGrad] | None] = [None] * self.size
        if tape is not None:
            t0 = time.perf_counter()
            score = Actor.gaussian_log_prob(u.detach(), mean, log_std)
            taped = tape.grads([score], [torch.ones_like(score)])
            actor_layers = self._member_layers("actor", taped, want_actor)
            fisher_seconds += time.perf_counter() - t0
        (grad,) = torch.autograd.grad(actor_loss.sum(), [actor.params])
        fits = self._fits("actor", measure_kl)
        actor_sq = actor.step(grad)
        actor_kl = self._kls("actor", fits)

        alpha_loss = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean(1)
        (grad,) = torch.autograd.grad(alpha_loss.sum(), [self.log_alpha])
        self.alpha_adam.step(self.log_alpha, grad)

        if update_target:
            assert critic.target is not None
            with torch.no_grad():
                critic.target.lerp_(critic.params, self.cfg.tau)
        closs, aloss, a = critic_loss.tolist(), actor_loss.tolist(), alpha.view(-1).tolist()
        csq, asq = critic_sq.tolist(), actor_sq.tolist()
        return [
            UpdateResult(
                NetworkUpdate(closs[k], csq[k], critic_kl[k], critic_layers[k]),
                NetworkUpdate(aloss[k], asq[k], actor_kl[k], actor_layers[k]),
                a[k],
                fisher_seconds / self.size,  # each member's share
            )
            for k in range(self.size)
        ]
