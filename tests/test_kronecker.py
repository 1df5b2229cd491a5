"""KroneckerFisher and the K-FAC scrub against dense numpy on small layers."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

import fgsf
from fgsf import _native
from fgsf.fisher import LayerTape
from fgsf.kronecker import KroneckerFisher


def _layer_and_factors(seed: int = 0, rows: int = 3, cols: int = 4, batch: int = 40):
    """A real nn.Linear, one taped batch, and the factors computed by hand."""
    torch.manual_seed(seed)
    model = nn.Sequential(nn.Linear(cols, rows))
    x = torch.randn(batch, cols)
    tape = LayerTape(model)
    with tape:
        y = model(x)
    delta = torch.randn(batch, rows)
    layers = tape.layer_grads([y], [delta])
    kf = KroneckerFisher(model, refresh_every=10**9)
    kf.update_(layers)
    a1 = np.hstack([x.numpy().astype(np.float64), np.ones((batch, 1))])
    d = delta.numpy().astype(np.float64)
    return model, kf, a1.T @ a1 / batch, d.T @ d / batch


def _inv_sqrt(m: np.ndarray) -> np.ndarray:
    w, v = np.linalg.eigh(m)
    return (v * w**-0.5) @ v.T


def test_factors_and_trace_identity() -> None:
    _, kf, a, g = _layer_and_factors()
    # The batch Gram matrices are float32 (then accumulated in float64): ~1e-6 of the scale.
    np.testing.assert_allclose(kf.A[0].numpy(), a, rtol=1e-5, atol=1e-6 * np.abs(a).max())
    np.testing.assert_allclose(kf.G[0].numpy(), g, rtol=1e-5, atol=1e-6 * np.abs(g).max())
    a, g = kf.A[0].numpy(), kf.G[0].numpy()
    assert kf.trace() == pytest.approx(np.trace(np.kron(a, g)), rel=1e-12)
    assert kf.trace() == pytest.approx(np.trace(a) * np.trace(g), rel=1e-12)


def test_root_matches_numpy_eigh() -> None:
    _, _, a, _ = _layer_and_factors(rows=4, cols=16)
    w, v = np.linalg.eigh(a + 1e-3 * np.eye(len(a)))
    np.testing.assert_allclose(
        _native.kfac_root(a, 1e-3), (v * w**-0.25) @ v.T, rtol=1e-9, atol=1e-12
    )


@pytest.mark.parametrize("damping", [0.0, 1e-2])
def test_noise_covariance_is_c2_times_the_inverse_square_root_of_the_kronecker_fisher(
    damping: float,
) -> None:
    model, kf, a, g = _layer_and_factors()
    lam, sigma = 1e-4, 2.0
    c = (lam * sigma**2) ** 0.25
    pi = math.sqrt((np.trace(a) / len(a)) / (np.trace(g) / len(g)))
    gamma_a, gamma_g = pi * math.sqrt(damping), math.sqrt(damping) / pi
    # vec([W b]) stacks columns, so the Fisher of the vector is A ⊗ G (documented split).
    fisher = np.kron(a + gamma_a * np.eye(len(a)), g + gamma_g * np.eye(len(g)))
    want = c**2 * _inv_sqrt(fisher)
    got = _noise_covariance(model, kf, lam, law="absolute", sigma=sigma, damping=damping)
    # Sample covariance of 20000 Gaussian draws: each entry within a few σ_ij √(2/n) ≈ 1% of
    # the scale.
    assert np.abs(got - want).max() < 0.04 * np.abs(want).max()


def _noise_covariance(
    model: nn.Module, kf: KroneckerFisher, lam: float, n: int = 20_000, **options: object
) -> np.ndarray:
    """The sample covariance of vec([W b]) over n scrubs of a 3×4 layer from zero weights."""
    params = fgsf.flatten_parameters(model).params
    samples = np.empty((n, 15))
    for s in range(n):
        params.zero_()
        kf.scrub_(params, lam, seed=s, **options)  # type: ignore[arg-type]
        w, b = params[:12].reshape(3, 4).numpy(), params[12:].numpy()
        samples[s] = np.hstack([w, b[:, None]]).reshape(-1, order="F")
    return samples.T @ samples / n


def test_relative_law_normalises_and_floors_each_factor() -> None:
    model, kf, a, g = _layer_and_factors()
    lam, floor, n_samples = 1e-4, 0.3, 100.0

    def normalised(m: np.ndarray) -> np.ndarray:
        w, v = np.linalg.eigh(m * math.sqrt(n_samples) / (np.trace(m) / len(m)))
        return (v * np.maximum(w, math.sqrt(n_samples * floor))) @ v.T

    assert np.linalg.eigvalsh(a / (np.trace(a) / len(a))).min() < math.sqrt(
        floor
    )  # the floor binds
    want = lam**0.5 * _inv_sqrt(np.kron(normalised(a), normalised(g)))
    got = _noise_covariance(model, kf, lam, law="relative", floor=floor, samples=n_samples)
    assert np.abs(got - want).max() < 0.04 * np.abs(want).max()
    # Scaling the data's Fisher changes nothing: the law is relative.
    kf.A[0].mul_(1e3)
    kf.G[0].mul_(1e-5)
    kf.roots = None
    again = _noise_covariance(model, kf, lam, law="relative", floor=floor, samples=n_samples)
    np.testing.assert_allclose(again, got, rtol=1e-4, atol=1e-6 * np.abs(got).max())


def test_the_cap_bounds_every_direction() -> None:
    model, kf, _, _ = _layer_and_factors()
    lam, max_std = 1e-2, 1e-3
    kf.scrub_(fgsf.flatten_parameters(model).params, lam, max_std=max_std, seed=0)
    assert kf.roots is not None
    c = lam**0.25
    for rg, ra in kf.roots:
        top = (
            np.linalg.eigvalsh(rg.double().numpy()).max()
            * np.linalg.eigvalsh(ra.double().numpy()).max()
        )
        assert c * top <= max_std * (1 + 1e-5)


def test_one_seed_one_draw_and_the_package_generator() -> None:
    model, kf, _, _ = _layer_and_factors()
    params = fgsf.flatten_parameters(model).params

    def draw(seed: int | None) -> torch.Tensor:
        params.zero_()
        kf.scrub_(params, 1e-4, seed=seed)
        return params.clone()

    assert torch.equal(draw(5), draw(5)) and not torch.equal(draw(5), draw(6))
    fgsf.manual_seed(3)
    first = draw(None), draw(None)
    fgsf.manual_seed(3)
    assert torch.equal(draw(None), first[0]) and torch.equal(draw(None), first[1])
    assert not torch.equal(first[0], first[1])


def test_state_dict_round_trip_gives_the_same_next_scrub() -> None:
    model, kf, _, _ = _layer_and_factors()
    params = fgsf.flatten_parameters(model).params
    kf.scrub_(params, 1e-4, seed=1)
    other = KroneckerFisher(model, refresh_every=10**9)
    other.load_state_dict(kf.state_dict())
    before = params.clone()
    kf.scrub_(params, 1e-4, seed=2)
    after, params[:] = params.clone(), before
    other.scrub_(params, 1e-4, seed=2)
    assert torch.equal(params, after) and other.scrubs == kf.scrubs == 2


def test_ema_factors() -> None:
    model, kf, a, _ = _layer_and_factors()
    ema = KroneckerFisher(model, decay=0.75)
    tape = LayerTape(model)
    for scale in (1.0, 2.0):
        with tape:
            y = model(torch.full((4, 4), scale))
        ema.update_(tape.layer_grads([y], [torch.ones(4, 3)]))
    ones = np.ones(5)
    expected = 0.75 * np.outer(ones, ones) + 0.25 * np.outer([2, 2, 2, 2, 1], [2, 2, 2, 2, 1])
    np.testing.assert_allclose(ema.A[0].numpy(), expected, rtol=1e-12)


@pytest.mark.parametrize(
    "corrupt, message",
    [
        (
            lambda kf: kf.A[0].copy_(-torch.eye(5)),
            "factor A: factor must be positive semi-definite",
        ),
        (lambda kf: kf.G[0].fill_(math.nan), "factor G: factor must be finite"),
        (lambda kf: kf.G[0].__setitem__((0, 1), 5.0), "factor G: factor must be symmetric"),
    ],
)
def test_bad_factors_are_errors_and_leave_the_weights_alone(corrupt, message: str) -> None:  # type: ignore[no-untyped-def]
    model, kf, _, _ = _layer_and_factors()
    params = fgsf.flatten_parameters(model).params
    before = params.clone()
    corrupt(kf)
    with pytest.raises(ValueError, match=f"layer '0' \\(3×4\\): {message}"):
        kf.scrub_(params, 1e-4, seed=0)
    assert torch.equal(params, before)


def test_bad_calls() -> None:
    model = nn.Sequential(nn.Linear(4, 3))
    kf = KroneckerFisher(model)
    params = fgsf.flatten_parameters(model).params
    with pytest.raises(ValueError, match="call update_ before scrub_"):
        kf.scrub_(params, 1e-4)
    with pytest.raises(ValueError, match="params has 4 elements but the model has 15"):
        kf.scrub_(torch.zeros(4), 1e-4)
    with pytest.raises(TypeError, match="params must be float32"):
        kf.scrub_(params.double(), 1e-4)
    with pytest.raises(ValueError, match="lam"):
        kf.scrub_(params, -1.0)
    with pytest.raises(ValueError, match="no nn.Linear"):
        KroneckerFisher(nn.Sequential(nn.LayerNorm(3)))
    with pytest.raises(ValueError, match="missing \\['0'\\]"):
        kf.update_([])
    with pytest.raises(ValueError, match="refresh_every"):
        KroneckerFisher(model, refresh_every=0)
