"""The field's plasticity methods against a direct computation on a small agent: Shrink &
Perturb's θ ← α·θ + p·θ_fresh, and ReDo's recycling of exactly the dormant units."""

from __future__ import annotations

import copy

import pytest
import torch
from torch import nn

from conftest import random_batch
from fgsf.flat import flatten_parameters
from fgsf.rl.config import TrainConfig
from fgsf.rl.methods.redo import unit_scores
from fgsf.rl.sac import SAC

CPU = torch.device("cpu")


def _agent(cfg: TrainConfig) -> SAC:
    torch.manual_seed(0)
    agent = SAC(4, 2, cfg.agent_config(), CPU)
    g = torch.Generator().manual_seed(1)
    for _ in range(3):  # moments for every weight
        agent.update(random_batch(g, 16, 4, 2), update_target=True)
    return agent


def _state(agent: SAC) -> dict[str, torch.Tensor]:
    """The rows as vectors of each member's parameters (no padding)."""
    critic, actor = agent.learner.critic, agent.learner.actor
    assert critic.target is not None
    return {
        "critic": critic.layout.gather(critic.params.detach()),
        "actor": actor.layout.gather(actor.params.detach()),
        "target": critic.layout.gather(critic.target),
        "critic_m": critic.layout.gather(critic.adam.m),
        "actor_m": actor.layout.gather(actor.adam.m),
    }


@pytest.mark.parametrize("networks", ["critic", "both"])
def test_shrink_perturb_is_alpha_theta_plus_p_fresh_on_its_networks_only(networks):
    cfg = TrainConfig(
        method="shrink-perturb", hidden=(8, 8), sp_alpha=0.4, sp_perturb=0.1, sp_every=5,
        sp_networks=networks,
    )  # fmt: skip
    agent, sp = _agent(cfg), cfg.intervention()
    before = _state(agent)
    assert sp.after_update(agent, None, {}, 4) == []  # not due
    assert torch.equal(agent.critic.flat.vector(), before["critic"][0])
    torch.manual_seed(7)
    fresh = {}
    for name in ("critic", "actor") if networks == "both" else ("critic",):
        twin = copy.deepcopy(agent.networks[name].module)
        for layer in (m for m in twin.modules() if isinstance(m, nn.Linear)):
            layer.reset_parameters()
        fresh[name] = flatten_parameters(twin).params.clone()
    torch.manual_seed(7)
    assert sp.after_update(agent, None, {}, 5) == list(fresh)
    for name in ("critic", "actor"):
        now = agent.networks[name].flat.vector()
        if name in fresh:
            want = before[name][0] * 0.4 + fresh[name] * 0.1
            torch.testing.assert_close(now, want, rtol=0, atol=1e-7)  # one mul and one add
        else:
            assert torch.equal(now, before[name][0])
        assert torch.equal(_state(agent)[f"{name}_m"], before[f"{name}_m"])  # kept
    # The target critic takes the same shrink and the same fresh draw.
    want = before["target"][0] * 0.4 + fresh["critic"] * 0.1
    torch.testing.assert_close(_state(agent)["target"][0], want, rtol=0, atol=1e-7)
    assert sp.metrics({})["sp_applied"] == 1


def _expected_recycling(net, scores, tau: float):
    """The row ReDo should leave, from the scores, with fresh layers drawn as the hook draws
    them (one nn.Linear per layer with dormant units, in layer order)."""
    want = net.flat.vector().detach().clone()
    slices, names = net.flat.slices(), dict(net.module.named_modules())
    layer_names = [n for n, m in names.items() if isinstance(m, nn.Linear)]
    for index, score in scores.items():
        units = torch.nonzero(score <= tau).flatten()
        if not units.numel():
            continue
        layer, nxt = layer_names[index], layer_names[index + 1]
        m = names[layer]
        fresh = nn.Linear(m.in_features, m.out_features)
        want[slices[f"{layer}.weight"]].view(m.out_features, -1)[units] = fresh.weight[units]
        want[slices[f"{layer}.bias"]][units] = 0.0
        want[slices[f"{nxt}.weight"]].view(-1, m.out_features)[:, units] = 0.0
    return want


def test_redo_recycles_exactly_the_dormant_units():
    cfg = TrainConfig(method="redo", hidden=(8, 8), redo_tau=0.05, redo_every=10, redo_probe=32)
    agent, redo = _agent(cfg), cfg.intervention()
    probe = random_batch(torch.Generator().manual_seed(3), 32, 4, 2)
    redo.bind(lambda size: probe)
    critic = agent.critic
    with torch.no_grad():  # silence Q1's unit 2 and Q2's first-layer unit 6: dormant
        critic.layers[0].weight[2] = 0.0
        critic.layers[0].bias[2] = -1.0
        critic.layers[3].weight[6] = 0.0
        critic.layers[3].bias[6] = -1.0
    scores = {
        "critic": unit_scores(critic, probe.obs, probe.action),
        "actor": unit_scores(agent.actor, probe.obs),
    }
    assert 2 in torch.nonzero(scores["critic"][0] <= 0.05) and scores["critic"][3][6] == 0
    before = _state(agent)
    torch.manual_seed(11)
    want = {name: _expected_recycling(agent.networks[name], scores[name], 0.05) for name in scores}
    torch.manual_seed(11)
    assert redo.after_update(agent, None, {}, 10) == ["critic", "actor"]
    after = _state(agent)
    for name in ("critic", "actor"):
        assert torch.equal(agent.networks[name].flat.vector(), want[name]), name
        changed = want[name] != before[name][0]
        m = after[f"{name}_m"][0]
        assert not m[changed].any() and torch.equal(m[~changed], before[f"{name}_m"][0][~changed])
    changed = want["critic"] != before["critic"][0]
    assert torch.equal(after["target"][0][changed], want["critic"][changed])
    assert torch.equal(after["target"][0][~changed], before["target"][0][~changed])
    dormant = sum(int((s <= 0.05).sum()) for net in scores.values() for s in net.values())
    total = sum(s.numel() for net in scores.values() for s in net.values())
    assert redo.metrics({}) == {"redo_recycled": dormant, "redo_fraction": dormant / total}
