"""DiagonalFisher against a numpy reference, and its contract."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import fgsf

N = 70_001  # above the kernels' parallel threshold, not a multiple of any chunk


def batches(k: int) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(0)
    return [torch.rand(N, generator=gen) * 10 ** (i % 4) for i in range(k)]


@pytest.mark.parametrize("decay", [None, 0.9, 0.0])
def test_matches_numpy_reference(decay):
    fisher = fgsf.DiagonalFisher(N, decay=decay)
    ref = np.zeros(N)
    for count, g in enumerate(batches(6)):
        trace = fisher.update_(g)
        w = 1.0 if count == 0 else (1.0 / (count + 1) if decay is None else 1.0 - decay)
        ref = (1 - w) * ref + w * g.double().numpy()
        np.testing.assert_allclose(fisher.fisher.numpy(), ref, rtol=1e-5)
        assert trace == pytest.approx(ref.sum(), rel=1e-6)
        assert fisher.trace() == pytest.approx(trace, rel=1e-12)
        assert fisher.count == count + 1


def test_fisher_is_a_view_and_reset_clears_it():
    fisher = fgsf.DiagonalFisher(10)
    view = fisher.fisher
    fisher.update_(torch.ones(10))
    assert view.data_ptr() == fisher.fisher.data_ptr() and torch.equal(view, torch.ones(10))
    fisher.reset_()
    assert fisher.count == 0 and torch.equal(view, torch.zeros(10))


def test_scrub_from_the_estimate_equals_scrub_():
    fisher = fgsf.DiagonalFisher(N, decay=0.5)
    g1, g2 = batches(2)
    fisher.update_(g1)
    p1, p2 = torch.zeros(N), torch.zeros(N)
    t1 = fisher.scrub_(p1, 1e-4, seed=4, max_std=0.1)
    t2 = fgsf.scrub_(p2, fisher.fisher.clone(), 1e-4, seed=4, max_std=0.1)
    assert torch.equal(p1, p2) and t1 == t2


def test_update_scrub_is_update_then_scrub_in_one_pass():
    a, b = fgsf.DiagonalFisher(N, decay=0.8), fgsf.DiagonalFisher(N, decay=0.8)
    pa, pb = torch.zeros(N), torch.zeros(N)
    for s, g in enumerate(batches(3)):
        ta = a.update_scrub_(g, pa, 1e-5, seed=s, max_std=0.05)
        b.update_(g)
        tb = b.scrub_(pb, 1e-5, seed=s, max_std=0.05)
        assert torch.equal(pa, pb) and torch.equal(a.fisher, b.fisher)
        assert ta == pytest.approx(tb, rel=1e-12)
    assert a.count == b.count == 3


def test_bad_batch_changes_nothing():
    fisher = fgsf.DiagonalFisher(100)
    fisher.update_(torch.ones(100))
    before = fisher.fisher.clone()
    bad = torch.ones(100)
    bad[17] = float("nan")
    params = torch.zeros(100)
    with pytest.raises(
        ValueError, match="grads_sq must be finite and non-negative, got nan at flat index 17"
    ):
        fisher.update_(bad)
    with pytest.raises(ValueError, match="flat index 17"):
        fisher.update_scrub_(bad, params, 1e-3)
    with pytest.raises(ValueError, match="lam"):
        fisher.update_scrub_(torch.ones(100), params, -1.0)
    with pytest.raises(ValueError, match="grads_sq has 99 elements but fisher has 100"):
        fisher.update_(torch.ones(99))
    assert torch.equal(fisher.fisher, before) and fisher.count == 1
    assert torch.equal(params, torch.zeros(100))


@pytest.mark.parametrize("decay", [1.0, -0.5, float("nan")])
def test_bad_decay(decay):
    with pytest.raises(ValueError, match="decay"):
        fgsf.DiagonalFisher(10, decay=decay)


def test_bad_numel():
    with pytest.raises(ValueError, match="numel"):
        fgsf.DiagonalFisher(-1)


def test_state_dict_round_trip():
    a = fgsf.DiagonalFisher(N, decay=0.9)
    for g in batches(2):
        a.update_(g)
    b = fgsf.DiagonalFisher(N, decay=0.9)
    b.load_state_dict(a.state_dict())
    assert torch.equal(a.fisher, b.fisher) and b.count == 2
    with pytest.raises(ValueError, match="decay"):
        fgsf.DiagonalFisher(N).load_state_dict(a.state_dict())
