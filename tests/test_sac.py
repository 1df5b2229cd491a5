"""One SAC update, the Polyak target, the temperature, and seeded determinism."""

from __future__ import annotations

import io
import json

import pytest
import torch

from conftest import random_batch
from fgsf.rl.config import TrainConfig
from fgsf.rl.networks import Actor
from fgsf.rl.replay import Batch
from fgsf.rl.sac import SAC, FisherRequest

CPU = torch.device("cpu")


def make(seed: int = 0) -> SAC:
    torch.manual_seed(seed)
    return SAC(6, 2, TrainConfig(hidden=(32, 32)).agent_config(), CPU)


def batch(seed: int = 0, b: int = 64) -> Batch:
    return random_batch(torch.Generator().manual_seed(seed), b, 6, 2)


def test_update_moves_every_network_and_polyak_follows_exactly():
    agent = make()
    before = {
        k: f.params.clone()
        for k, f in {
            "actor": agent.actor.flat,
            "critic": agent.critic.flat,
            "target": agent.critic.target_flat,
        }.items()
    }
    assert torch.equal(before["critic"], before["target"])
    agent.update(batch(), update_target=True)
    tau = agent.cfg.tau
    assert not torch.equal(agent.actor.flat.params, before["actor"])
    assert not torch.equal(agent.critic.flat.params, before["critic"])
    want = before["target"] + tau * (agent.critic.flat.params - before["target"])
    torch.testing.assert_close(agent.critic.target_flat.params, want, rtol=0, atol=1e-7)
    target_now = agent.critic.target_flat.params.clone()
    agent.update(batch(1), update_target=False)
    assert torch.equal(agent.critic.target_flat.params, target_now)


def test_temperature_falls_when_entropy_exceeds_its_target():
    agent = make()
    alpha0 = agent.alpha
    for s in range(5):  # a fresh tanh-Gaussian with log_std ~ -1.5 has entropy above -|A|
        result = agent.update(batch(s), update_target=True)
    assert agent.alpha < alpha0 and result.alpha > 0


def test_same_seed_same_updates():
    a, b = make(3), make(3)
    for s in range(3):
        state = torch.get_rng_state()  # one global stream: replay it for the twin
        ra = a.update(batch(s), update_target=True, fisher=FisherRequest(True, True))
        torch.set_rng_state(state)
        rb = b.update(batch(s), update_target=True, fisher=FisherRequest(True, True))
        assert (ra.critic.loss, ra.actor.loss) == (rb.critic.loss, rb.actor.loss)
        assert torch.equal(
            a.critic.diagonal_fisher(ra.critic.layers), b.critic.diagonal_fisher(rb.critic.layers)
        )
    assert torch.equal(a.critic.flat.params, b.critic.flat.params)


def test_update_fisher_is_that_of_the_batch_before_the_step():
    # The Gauss-Newton kind draws nothing, so the update's critic Fisher must equal the one
    # computed on its own from the same weights and batch.
    torch.manual_seed(4)
    cfg = TrainConfig(hidden=(32, 32), fisher="exact").agent_config()
    agent, twin = SAC(6, 2, cfg, CPU), SAC(6, 2, cfg, CPU)
    twin.load_state_dict(agent.state_dict())
    b = batch(2)
    result = agent.update(b, update_target=True, fisher=FisherRequest(True, True))
    critic_f, _ = twin.fisher(b)
    torch.testing.assert_close(
        agent.critic.diagonal_fisher(result.critic.layers), critic_f, rtol=1e-6, atol=0
    )
    actor_f = agent.actor.diagonal_fisher(result.actor.layers)
    assert actor_f.shape == (agent.actor.flat.numel,)
    assert float(actor_f.sum()) > 0
    plain = agent.update(b, update_target=True)
    assert plain.critic.layers is None and plain.actor.layers is None


def test_state_dict_round_trip():
    a, b = make(1), make(2)
    a.update(batch(), update_target=True)
    saved = io.BytesIO()  # through serialisation, as a checkpoint goes: no shared tensors
    torch.save(a.state_dict(), saved)
    saved.seek(0)
    b.load_state_dict(torch.load(saved, weights_only=True))
    for x, y in (
        (a.actor.flat, b.actor.flat),
        (a.critic.flat, b.critic.flat),
        (a.critic.target_flat, b.critic.target_flat),
    ):
        assert torch.equal(x.params, y.params)
    assert a.alpha == b.alpha
    state = torch.get_rng_state()
    ra = a.update(batch(5), update_target=True)
    torch.set_rng_state(state)
    rb = b.update(batch(5), update_target=True)
    assert ra.critic.loss == rb.critic.loss and torch.equal(
        a.actor.flat.params, b.actor.flat.params
    )


def test_update_reports_its_own_step_norm_and_weight_kl():
    """Σ‖Δθ‖² and the layer-Gaussian KL of the optimiser step, against a direct computation."""
    import copy
    import math

    from fgsf.rl.metrics import layer_gaussians, weight_kl

    agent = make()
    before = copy.deepcopy(agent)
    result = agent.update(batch(), update_target=True, measure=True)
    for net in ("critic", "actor"):
        old, new = before.networks[net].module, agent.networks[net].module
        want_kl = weight_kl(layer_gaussians(old), layer_gaussians(new))
        assert result.networks[net].update_kl == want_kl > 0
        flat_old = torch.cat([p.detach().reshape(-1) for p in old.parameters()])  # a deep copy's
        step = agent.networks[net].flat.vector().double() - flat_old.double()  # are not views
        assert math.isclose(result.networks[net].step_sq, float(step.square().sum()), rel_tol=1e-6)
    assert math.isnan(agent.update(batch(1), update_target=True).critic.update_kl)


def test_log_std_heads_keep_their_ranges_and_the_batched_update_uses_the_runs_head():
    raw = torch.tensor([[0.0, 0.0, -30.0, 5.0]])  # (mean, raw log σ) for two action dims
    _, tanh = Actor.head(raw, "tanh")
    _, clip = Actor.head(raw, "clip")
    torch.testing.assert_close(tanh, torch.tensor([[-5.0, 2.0]]), rtol=0, atol=1e-3)  # saturated
    assert clip.tolist() == [[-20.0, 2.0]]
    _, inside = Actor.head(torch.tensor([[0.0, -7.0]]), "clip")
    assert inside.tolist() == [[-7.0]]  # clip passes the raw value inside its range
    # A fresh actor's raw log σ is near 0: σ ≈ 1 with SB3's clip, e^-1.5 ≈ 0.22 with tanh.
    obs = torch.randn(256, 6, generator=torch.Generator().manual_seed(0))
    for head, low, high in (("tanh", 0.15, 0.35), ("clip", 0.7, 1.4)):
        torch.manual_seed(0)
        agent = SAC(6, 2, TrainConfig(hidden=(32, 32), log_std=head).agent_config(), CPU)
        with torch.no_grad():
            mean, log_std = agent.actor.module(obs)
        sigma = float(log_std.exp().median())
        assert low < sigma < high, (head, sigma)
        learner = agent.learner
        batched = learner._actor(learner.actor.params.detach(), obs.unsqueeze(0))
        assert torch.equal(batched[1][0], log_std) and torch.equal(batched[0][0], mean)


def test_actor_names_an_unknown_log_std_head():
    with pytest.raises(ValueError, match="log_std must be one of tanh, clip, got 'wide'"):
        Actor(6, 2, (32,), "wide")


def test_runs_take_sb3s_head_and_configs_from_before_the_field_the_tanh_head():
    assert TrainConfig().log_std == "clip" and TrainConfig().agent_config().log_std == "clip"
    old = json.loads(TrainConfig(log_std="clip").to_json())
    del old["log_std"]  # as every config.json written before 2026-12-18
    assert TrainConfig.from_json(json.dumps(old)).log_std == "tanh"
    assert TrainConfig.from_json(TrainConfig(log_std="clip").to_json()).log_std == "clip"
