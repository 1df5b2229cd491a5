"""fisher-sp (fgsf.rl.methods.fisher_sp): each weight's strength from the Fisher, against a direct
computation element by element; s ≡ 1 is shrink-perturb bit for bit."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from torch import nn

from conftest import random_batch
from fgsf.flat import flatten_parameters
from fgsf.rl.config import TrainConfig
from fgsf.rl.methods.fisher_sp import FisherSPOptions, s_max, strengths
from test_plasticity import _agent, _state


def _direct_strengths(fisher, segments, power, floor, cap):
    """s per tensor in float64 numpy: x = max(F/mean, floor), x^power / mean, then the values
    above cap set to it and the others rescaled to keep the mean, until none is above."""
    out, start = [], 0
    for end in segments:
        f = fisher[start:end].astype(np.float64)
        s = np.maximum(f / f.mean(), floor) ** power
        s = s / s.mean()
        fixed = np.zeros(s.shape, bool)
        while (s > cap).any():
            fixed |= s >= cap
            s[fixed] = cap
            free = ~fixed
            s[free] *= (s.size - cap * fixed.sum()) / s[free].sum()
        out.append(s)
        start = end
    return np.concatenate(out)


def _opts(**kw) -> FisherSPOptions:
    return FisherSPOptions(**{"sp_alpha": 0.4, "sp_perturb": 0.1, **kw})


def test_strengths_follow_the_fisher_per_tensor_with_mean_one_and_the_clip():
    g = torch.Generator().manual_seed(0)
    fisher = torch.rand(300, generator=g) ** 8  # eight decades of spread: the clip binds
    fisher[5] = 0.0  # a dead weight: the floor bounds it
    segments = [120, 130, 300]
    opts = _opts()
    cap = s_max(opts)
    assert cap == pytest.approx(1 / 0.6)
    s = strengths(fisher, segments, opts)
    want = _direct_strengths(fisher.numpy(), segments, -0.25, 1e-3, cap)
    np.testing.assert_allclose(s.numpy(), want, rtol=1e-6)
    start = 0
    for end in segments:  # mean 1 and within [0, s_max] in every tensor
        part = s[start:end].double()
        assert float(part.mean()) == pytest.approx(1.0, abs=1e-6)
        assert float(part.max()) <= cap * (1 + 1e-6) and float(part.min()) > 0
        start = end
    assert float(s[5]) == pytest.approx(cap)  # the dead weight is forgotten most
    assert (s >= cap * (1 - 1e-6)).sum() > 1  # the clip bound somewhere
    # inverse: the power negated; shuffled: fisher's values permuted within each tensor.
    inverse = strengths(fisher, segments, _opts(sp_select="inverse"))
    np.testing.assert_allclose(
        inverse.numpy(), _direct_strengths(fisher.numpy(), segments, 0.25, 1e-3, cap), rtol=1e-6
    )
    torch.manual_seed(3)
    shuffled = strengths(fisher, segments, _opts(sp_select="shuffled"))
    start = 0
    for end in segments:
        assert torch.equal(shuffled[start:end].sort().values, s[start:end].sort().values)
        start = end
    assert not torch.equal(shuffled, s)


def _fisher_sp(**kw) -> TrainConfig:
    return TrainConfig(
        method="fisher-sp", hidden=(8, 8), sp_alpha=0.4, sp_perturb=0.1, sp_every=5,
        sp_fisher_batch=32, **kw,
    )  # fmt: skip


def test_fisher_sp_is_the_formula_on_each_weight_and_the_target():
    cfg = _fisher_sp()
    agent, method = _agent(cfg), cfg.intervention()
    probe = random_batch(torch.Generator().manual_seed(3), 32, 4, 2)
    method.bind(lambda size: probe)
    before = _state(agent)
    torch.manual_seed(7)  # the method's draws, redone by hand: fresh networks, then the Fisher
    fresh = {}
    for name in ("critic", "actor"):
        twin = copy.deepcopy(agent.networks[name].module)
        for layer in (m for m in twin.modules() if isinstance(m, nn.Linear)):
            layer.reset_parameters()
        fresh[name] = flatten_parameters(twin).params.clone()
    fishers = dict(zip(("critic", "actor"), agent.fisher(probe), strict=True))
    torch.manual_seed(7)
    assert method.after_update(agent, None, {}, 5) == ["critic", "actor"]
    after = _state(agent)
    for name in ("critic", "actor"):
        segments = agent.networks[name].flat.segments()
        s = torch.from_numpy(
            _direct_strengths(fishers[name].numpy(), segments, -0.25, 1e-3, 1 / 0.6)
        ).float()
        want = (1 - s * 0.6) * before[name][0] + s * 0.1 * fresh[name]
        torch.testing.assert_close(after[name][0], want, rtol=0, atol=2e-6)
        moved = (after[name][0] - before[name][0]).abs()
        assert float(moved.max()) > 0
        if name == "critic":  # the target: the same coefficients toward the same draw
            want = (1 - s * 0.6) * before["target"][0] + s * 0.1 * fresh[name]
            torch.testing.assert_close(after["target"][0], want, rtol=0, atol=2e-6)
    assert method.metrics({})["sp_applied"] == 1
    assert 0 < method.metrics({})["sp_capped"] < 1


def test_uniform_strength_is_shrink_perturb_bit_for_bit():
    """sp_power 0 makes s ≡ 1: the same application as shrink-perturb's, to the bit."""
    uniform = _fisher_sp(sp_power=0.0)
    plain = TrainConfig(
        method="shrink-perturb", hidden=(8, 8), sp_alpha=0.4, sp_perturb=0.1, sp_every=5
    )
    probe = random_batch(torch.Generator().manual_seed(3), 32, 4, 2)
    states = []
    for cfg in (uniform, plain):
        agent, method = _agent(cfg), cfg.intervention()
        method.bind(lambda size: probe)
        torch.manual_seed(7)
        assert method.after_update(agent, None, {}, 5) == ["critic", "actor"]
        states.append(_state(agent))
    for name in states[0]:
        assert torch.equal(states[0][name], states[1][name]), name
