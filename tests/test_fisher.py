"""Sums of squared per-sample gradients against torch.func per-sample gradients (1e-5 relative)."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from fgsf.fisher import LayerTape, sum_grad_squared
from fgsf.rl.config import TrainConfig
from fgsf.rl.replay import Batch
from fgsf.rl.sac import SAC, critic_output_grads


def reference(model: nn.Module, inputs: tuple, per_sample_loss) -> torch.Tensor:
    """Σ_i (∂ℓ_i/∂θ)² the slow way: one backward pass per sample."""
    params = list(model.parameters())
    losses = per_sample_loss(model(*inputs))
    total = [torch.zeros_like(p) for p in params]
    for i in range(losses.shape[0]):
        for t, g in zip(
            total, torch.autograd.grad(losses[i], params, retain_graph=True), strict=True
        ):
            t += g.square()
    return torch.cat([t.reshape(-1) for t in total])


def assert_close(got: torch.Tensor, want: torch.Tensor) -> None:
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-7 * float(want.abs().max()))


class Custom(nn.Module):
    """A parameter outside nn.Linear/LayerNorm: the torch.func fallback must cover it."""

    def __init__(self) -> None:
        super().__init__()
        self.lin = nn.Linear(5, 3)
        self.scale = nn.Parameter(torch.linspace(0.5, 2.0, 3))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.lin(x)) * self.scale


class StateAction(nn.Module):
    """Two inputs, like a critic."""

    def __init__(self) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(7, 32), nn.ReLU(), nn.LayerNorm(32), nn.Linear(32, 3))

    def forward(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([s, a], -1))


@pytest.mark.parametrize(
    "make,inputs",
    [
        (
            lambda: nn.Sequential(nn.Linear(5, 16), nn.ReLU(), nn.LayerNorm(16), nn.Linear(16, 3)),
            (5,),
        ),
        (
            lambda: nn.Sequential(
                nn.Linear(5, 8), nn.Tanh(), nn.Linear(8, 8, bias=False), nn.Linear(8, 3)
            ),
            (5,),
        ),
        (StateAction, (4, 3)),
        (Custom, (5,)),
    ],
    ids=["linear-layernorm", "no-bias", "two-inputs", "fallback"],
)
def test_matches_per_sample_gradients(make, inputs):
    torch.manual_seed(0)
    model = make()
    xs = tuple(torch.randn(48, d) for d in inputs)
    target = torch.randn(48, 3)

    def per_sample_loss(out: torch.Tensor) -> torch.Tensor:
        return 0.5 * ((out - target) ** 2).sum(-1)

    got = sum_grad_squared(model, xs if len(xs) > 1 else xs[0], per_sample_loss)
    assert got.shape == (sum(p.numel() for p in model.parameters()),)
    assert_close(got, reference(model, xs, per_sample_loss))


def test_tape_refuses_what_its_rule_does_not_cover():
    with pytest.raises(ValueError, match="nn.Linear or nn.LayerNorm"):
        LayerTape(Custom())
    lin = nn.Linear(3, 3)
    tape = LayerTape(lin)
    with tape:
        out = lin(lin(torch.randn(4, 3)))  # the same layer twice
    with pytest.raises(ValueError, match="more than once"):
        tape.sum_grad_squared([out.sum(-1)], [torch.ones(4)])


@pytest.mark.parametrize("kind", ["mc", "exact", "empirical"])
def test_sac_critic_and_actor_fisher_match_their_definitions(kind):
    torch.manual_seed(3)
    cfg = TrainConfig(hidden=(16, 16), fisher=kind)
    agent = SAC(5, 2, cfg.agent_config(), torch.device("cpu"))
    B = 32
    batch = Batch(
        torch.randn(B, 5),
        torch.rand(B, 2) * 2 - 1,
        torch.randn(B),
        torch.randn(B, 5),
        torch.zeros(B),
    )
    rng_state = torch.get_rng_state()
    critic_f, actor_f = agent.fisher(batch)
    torch.set_rng_state(rng_state)
    # Replay the same draws in the same order: the TD target's next actions, the actor's
    # sampled actions, then the critic's output gradients.
    y = agent.td_target(batch)
    critic, actor = agent.critic.module, agent.actor.module
    q1, q2 = critic(batch.obs, batch.action)
    _, _, u, _, _ = actor.sample(batch.obs)
    g1, g2 = critic_output_grads(torch.stack([q1, q2]), y, kind)
    want = reference(critic, (batch.obs, batch.action), lambda out: out[0] * g1 + out[1] * g2) / B
    assert_close(critic_f, want)

    want_actor = (
        reference(actor, (batch.obs,), lambda out: actor.gaussian_log_prob(u.detach(), *out)) / B
    )
    assert_close(actor_f, want_actor)
