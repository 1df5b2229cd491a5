"""One SAC update, the Polyak target, the temperature, and seeded determinism."""

from __future__ import annotations

import io

import torch

from fgsf.config import TrainConfig
from fgsf.replay import Batch
from fgsf.sac import SAC

CPU = torch.device("cpu")


def make(seed: int = 0) -> SAC:
    torch.manual_seed(seed)
    return SAC(6, 2, TrainConfig(hidden=(32, 32)), CPU)


def batch(seed: int = 0, b: int = 64) -> Batch:
    g = torch.Generator().manual_seed(seed)
    return Batch(torch.randn(b, 6, generator=g), torch.rand(b, 2, generator=g) * 2 - 1,
                 torch.randn(b, generator=g), torch.randn(b, 6, generator=g), torch.zeros(b))


def test_update_moves_every_network_and_polyak_follows_exactly():
    agent = make()
    before = {k: f.params.clone() for k, f in
              {"actor": agent.actor_flat, "critic": agent.critic_flat, "target": agent.target_flat}.items()}
    assert torch.equal(before["critic"], before["target"])
    agent.update(batch(), update_target=True)
    tau = agent.cfg.tau
    assert not torch.equal(agent.actor_flat.params, before["actor"])
    assert not torch.equal(agent.critic_flat.params, before["critic"])
    want = before["target"] + tau * (agent.critic_flat.params - before["target"])
    torch.testing.assert_close(agent.target_flat.params, want, rtol=0, atol=1e-7)
    target_now = agent.target_flat.params.clone()
    agent.update(batch(1), update_target=False)
    assert torch.equal(agent.target_flat.params, target_now)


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
        ra = a.update(batch(s), update_target=True, critic_fisher=True, actor_fisher=True)
        torch.set_rng_state(state)
        rb = b.update(batch(s), update_target=True, critic_fisher=True, actor_fisher=True)
        assert (ra.critic_loss, ra.actor_loss) == (rb.critic_loss, rb.actor_loss)
        assert torch.equal(ra.critic_fisher, rb.critic_fisher)
    assert torch.equal(a.critic_flat.params, b.critic_flat.params)


def test_update_fisher_is_that_of_the_batch_before_the_step():
    # The Gauss-Newton kind draws nothing, so the update's critic Fisher must equal the one
    # computed on its own from the same weights and batch.
    torch.manual_seed(4)
    agent = SAC(6, 2, TrainConfig(hidden=(32, 32), fisher="exact"), CPU)
    twin = SAC(6, 2, TrainConfig(hidden=(32, 32), fisher="exact"), CPU)
    twin.load_state_dict(agent.state_dict())
    b = batch(2)
    result = agent.update(b, update_target=True, critic_fisher=True, actor_fisher=True)
    critic_f, _ = twin.fisher(b)
    torch.testing.assert_close(result.critic_fisher, critic_f, rtol=1e-6, atol=0)
    assert result.actor_fisher.shape == (agent.actor_flat.numel,)
    assert float(result.actor_fisher.sum()) > 0
    plain = agent.update(b, update_target=True)
    assert plain.critic_fisher is None and plain.actor_fisher is None


def test_state_dict_round_trip():
    a, b = make(1), make(2)
    a.update(batch(), update_target=True)
    saved = io.BytesIO()  # through serialisation, as a checkpoint goes: no shared tensors
    torch.save(a.state_dict(), saved)
    saved.seek(0)
    b.load_state_dict(torch.load(saved, weights_only=True))
    for x, y in ((a.actor_flat, b.actor_flat), (a.critic_flat, b.critic_flat), (a.target_flat, b.target_flat)):
        assert torch.equal(x.params, y.params)
    assert a.alpha == b.alpha
    state = torch.get_rng_state()
    ra = a.update(batch(5), update_target=True)
    torch.set_rng_state(state)
    rb = b.update(batch(5), update_target=True)
    assert ra.critic_loss == rb.critic_loss and torch.equal(a.actor_flat.params, b.actor_flat.params)


def test_update_reports_its_own_step_norm_and_weight_kl():
    """Σ‖Δθ‖² and the layer-Gaussian KL of the optimiser step, against a direct computation."""
    import copy
    import math

    from fgsf.metrics import layer_gaussians, weight_kl

    agent = make()
    before = copy.deepcopy(agent)
    result = agent.update(batch(), update_target=True, measure_kl=True)
    for net in ("critic", "actor"):
        old, new = getattr(before, net), getattr(agent, net)
        want_kl = weight_kl(layer_gaussians(old), layer_gaussians(new))
        assert getattr(result, f"{net}_update_kl") == want_kl > 0
        flat_old = torch.cat([p.detach().reshape(-1) for p in old.parameters()])  # a deep copy's
        step = getattr(agent, f"{net}_flat").params.double() - flat_old.double()  # are not views
        assert math.isclose(getattr(result, f"{net}_step_sq"), float(step.square().sum()), rel_tol=1e-6)
    assert math.isnan(agent.update(batch(1), update_target=True).critic_update_kl)
