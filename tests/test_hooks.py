"""The hooks plasticity methods need: single units re-initialised element by element against a
direct computation, a fresh optimiser's step-count semantics for forgotten moments, in a single
run and in an ensemble member alike, and a ReDo-like plugin written in one file."""

from __future__ import annotations

import importlib
import math

import numpy as np
import pytest
import torch

from conftest import random_batch
from fgsf.rl.adam import BETAS, EPS, RETIRE, RowAdam
from fgsf.rl.metrics import read_metrics
from fgsf.rl.replay import Batch
from fgsf.rl.sac import FisherRequest, Learner, SACConfig
from fgsf.rl.train import Trainer

CPU = torch.device("cpu")


def _batch(g: torch.Generator, n: int = 16) -> Batch:
    return random_batch(g, n, 4, 2)


def _trained(members: int) -> Learner:
    learner = Learner(members, 4, 2, SACConfig(hidden=(8, 8)), CPU)
    for k in range(members):
        torch.manual_seed(k)
        learner.member(k)
    g = torch.Generator().manual_seed(1)
    for _ in range(4):
        learner.update(
            [_batch(g) for _ in range(members)], [FisherRequest()] * members, update_target=True
        )
    return learner


def _snapshot(learner: Learner) -> dict[str, torch.Tensor]:
    """The critic's rows as vectors of each member's parameters (no padding)."""
    rows = learner.critic
    assert rows.target is not None
    kept = {"params": rows.params.detach(), "target": rows.target}
    kept |= {"m": rows.adam.m, "v": rows.adam.v}
    return {name: rows.layout.gather(t) for name, t in kept.items()}


@pytest.mark.parametrize("members,k", [(1, 0), (3, 1)])
def test_reinit_units_changes_exactly_the_units_weights_moments_and_target(members, k):
    learner = _trained(members)
    critic = learner.members[k].critic
    before = _snapshot(learner)
    units = torch.tensor([5, 1])
    layer, following = critic.layers[3], critic.layers[4]  # Q2's first hidden layer, and next
    torch.manual_seed(42)
    fresh = torch.nn.Linear(layer.in_features, layer.out_features)  # what the hook draws
    torch.manual_seed(42)
    critic.reinit_units(3, units)

    # The expected row, built from the snapshot by hand in the module's own tensor views.
    want = before["params"][k].clone()
    slices = critic.flat.slices()
    w = want[slices["q2.0.weight"]].view(8, layer.in_features)
    b = want[slices["q2.0.bias"]]
    nxt = want[slices["q2.2.weight"]].view(8, 8)
    changed = torch.zeros_like(want, dtype=torch.bool)
    cw = changed[slices["q2.0.weight"]].view(8, -1)
    cb = changed[slices["q2.0.bias"]]
    cn = changed[slices["q2.2.weight"]].view(8, 8)
    for u in (1, 5):
        w[u], b[u], nxt[:, u] = fresh.weight[u].detach(), fresh.bias[u].detach(), 0.0
        cw[u], cb[u], cn[:, u] = True, True, True
    assert int(changed.sum()) == 2 * layer.in_features + 2 + 2 * 8

    rows, now = learner.critic, _snapshot(learner)
    assert torch.equal(now["params"][k], want)
    assert torch.equal(following.weight, nxt)
    assert torch.equal(now["target"][k][changed], want[changed])  # the target copies them
    assert torch.equal(now["target"][k][~changed], before["target"][k][~changed])
    for moment in ("m", "v"):
        assert not now[moment][k][changed].any()
        assert torch.equal(now[moment][k][~changed], before[moment][k][~changed])
    born = rows.layout.gather(rows.adam.born[k])
    assert torch.equal(born[changed], rows.adam.steps[k].expand(int(changed.sum())))
    assert not born[~changed].any()
    for other in set(range(members)) - {k}:  # other members' rows: untouched, bit for bit
        assert torch.equal(now["params"][other], before["params"][other])
        assert torch.equal(now["m"][other], before["m"][other])
    with pytest.raises(ValueError, match="layer 2 has no next layer"):
        critic.reinit_units(2, units)  # Q1's output layer


def test_forgotten_moments_step_as_a_fresh_torch_adam_and_other_rows_keep_their_bits():
    """After 5 steps, columns 3..7 of row 0 are forgotten: their next steps equal a brand-new
    torch.optim.Adam's on those elements (to float32 rounding: torch fuses the division
    differently), every other element of row 0 and all of row 1 equal a RowAdam that forgot
    nothing, bit for bit."""
    g = torch.Generator().manual_seed(0)
    grads = [torch.randn(2, 10, generator=g) for _ in range(9)]
    start = torch.randn(2, 10, generator=g)
    plain, forgetful = RowAdam((2, 10), 1e-2, CPU), RowAdam((2, 10), 1e-2, CPU)
    p_plain, p_forget = start.clone(), start.clone()
    for grad in grads[:5]:
        plain.step(p_plain, grad)
        forgetful.step(p_forget, grad)
    forgetful.forget(0, slice(3, 8))
    fresh = torch.nn.Parameter(p_forget[0, 3:8].clone())
    reference = torch.optim.Adam([fresh], lr=1e-2, betas=BETAS, eps=EPS)
    for grad in grads[5:]:
        plain.step(p_plain, grad)
        forgetful.step(p_forget, grad)
        fresh.grad = grad[0, 3:8].clone()
        reference.step()
    torch.testing.assert_close(p_forget[0, 3:8], fresh.detach(), rtol=0, atol=1e-6)
    keep = torch.ones(10, dtype=torch.bool)
    keep[3:8] = False
    assert torch.equal(p_forget[0, keep], p_plain[0, keep])
    assert torch.equal(p_forget[1], p_plain[1])
    # The first step after forgetting moves each element by lr·sign(g), as a new Adam's does
    # (with the row's step count kept it would be about 3x that).
    one = RowAdam((1, 4), 1e-2, CPU)
    p = torch.zeros(1, 4)
    for _ in range(50):
        one.step(p, torch.ones(1, 4))
    one.forget(0, slice(0, 2))
    before = p.clone()
    one.step(p, torch.ones(1, 4))
    assert (before - p)[0, :2].tolist() == pytest.approx([1e-2, 1e-2], rel=1e-5)


@pytest.mark.slow
def test_a_redo_like_plugin_in_one_file_recycles_units_and_resumes(tiny_config):
    importlib.import_module("plugins.redo_method")  # registers "recycle"
    cfg = tiny_config(method="recycle", options={"recycle_every": 50, "recycle_tau": 0.5})
    summary = Trainer(cfg, progress=False).run()[cfg.run_dir()]
    m = read_metrics(cfg.run_dir() / "metrics.csv")
    assert "recycled" in summary["columns"] and m["recycled"][-1] > 0
    assert np.all(np.diff(m["recycled"]) >= 0) and math.isfinite(m["critic_loss"][-1])


def test_an_aged_row_returns_to_the_fused_kernel_once_its_corrections_are_one():
    """RETIRE steps after the last forget, every bias correction of the row is 1 in float32:
    the row leaves the elementwise path, and its next step is the fused kernel's: the step
    of converged moments, lr · g / (|g| + eps)."""
    adam = RowAdam((1, 6), 1e-3, CPU)
    p, g = torch.zeros(1, 6), torch.full((1, 6), 0.5)
    adam.step(p, g)
    adam.forget(0, slice(0, 3))
    for _ in range(RETIRE - 1):
        adam.step(p, g)
    assert 0 in adam.born  # the youngest elements are RETIRE - 1 steps old
    adam.step(p, g)
    assert 0 not in adam.born
    before = p.clone()
    adam.step(p, g)
    # With m and v converged to g and g², the step is lr · g / (|g| + eps) = lr · (1 − 2e-8),
    # read off weights near −20, whose float32 spacing (1.9e-6) is 2e-3 of the step.
    torch.testing.assert_close(before - p, torch.full((1, 6), 1e-3), rtol=4e-3, atol=0)
