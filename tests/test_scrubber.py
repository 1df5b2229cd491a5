"""FGSF in anyone's loop: the recommended law by default, autograd-safe in-place writes, and
``fgsf.Scrubber``, three lines in a plain PyTorch loop."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from torch import nn

import fgsf


def net(seed: int = 0) -> nn.Sequential:
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(6, 32), nn.ReLU(), nn.Linear(32, 1))


def train(
    model: nn.Module,
    steps: int,
    scrubber: fgsf.Scrubber | None = None,
    set_to_none: bool = False,
    optimiser: torch.optim.Optimizer | None = None,
) -> torch.optim.Optimizer:
    """A regression of ``steps`` Adam steps on fixed data, the scrubber stepped after each."""
    optimiser = optimiser or torch.optim.Adam(model.parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(1)
    x = torch.randn(256, 6, generator=g)
    y = x[:, :1].sin()
    for _ in range(steps):
        optimiser.zero_grad(set_to_none=set_to_none)
        (model(x) - y).square().mean().backward()
        optimiser.step()
        if scrubber is not None:
            scrubber.step()
    return optimiser


def weights(model: nn.Module) -> torch.Tensor:
    return torch.cat([p.detach().reshape(-1) for p in model.parameters()])


def test_the_default_law_is_the_recommended_one():
    g = torch.rand(10_000) * 1e-4
    defaults = dataclasses.asdict(fgsf.ScrubOptions())
    assert (defaults["law"], defaults["floor"], defaults["samples"]) == ("relative", 1e-3, 1e7)
    implicit, explicit = torch.zeros(10_000), torch.zeros(10_000)
    fgsf.scrub_(implicit, g, 5e-7, seed=1)
    fgsf.scrub_(explicit, g, 5e-7, seed=1, law="relative", floor=1e-3, samples=1e7)
    assert torch.equal(implicit, explicit)
    # At the thesis's λ a squared-gradient Fisher of this scale gets a small noise by default,
    # and a huge one from the absolute law.
    assert implicit.std() < 0.01
    absolute = torch.zeros(10_000)
    fgsf.scrub_(absolute, g, 5e-7, seed=1, law="absolute")
    assert absolute.std() > 0.1


def test_a_scrub_of_a_parameter_makes_a_pending_backward_raise_as_torch_does():
    w = nn.Parameter(torch.ones(8))
    loss = (w * w).sum()  # saves w for its backward
    fgsf.scrub_(w, torch.ones(8), 1e-4, seed=0)
    with pytest.raises(RuntimeError, match="modified by an inplace operation"):
        loss.backward()


def test_a_non_leaf_tensor_is_refused_and_left_as_it_was():
    w = nn.Parameter(torch.ones(8))
    computed = w * 2.0
    before = computed.detach().clone()
    with pytest.raises(ValueError, match="params was computed by autograd .* no leaf"):
        fgsf.scrub_(computed, torch.ones(8), 1e-4, seed=0)
    assert torch.equal(computed.detach(), before)


def test_three_lines_scrub_every_nth_step_on_the_scrubbers_own_stream():
    plain, scrubbed, again = net(), net(), net()
    train(plain, 30)
    scrubber = fgsf.Scrubber(scrubbed, lam=5e-7, every=10, seed=3)
    train(scrubbed, 30, scrubber)
    assert not torch.equal(weights(plain), weights(scrubbed))
    torch.manual_seed(99)  # neither torch's generator nor the package's moves its noise
    fgsf.manual_seed(99)
    train(again, 30, fgsf.Scrubber(again, lam=5e-7, every=10, seed=3))
    assert torch.equal(weights(scrubbed), weights(again))
    assert scrubber.steps == 30 and scrubber.booked == 0


def test_it_returns_each_modules_stats_on_the_scrubbing_step_only():
    a, b = net(0), net(1)
    scrubber = fgsf.Scrubber([a, b], lam=5e-7, every=2)
    x = torch.randn(16, 6)
    (a(x).sum() + b(x).sum()).backward()
    assert scrubber.step() is None
    stats = scrubber.step()
    assert stats is not None and len(stats) == 2
    assert all(s.numel == sum(p.numel() for p in m.parameters()) for s, m in zip(stats, (a, b)))


def test_zero_grad_set_to_none_gives_the_same_scrubs_as_views():
    views, fresh = net(), net()
    train(views, 20, fgsf.Scrubber(views, every=5, seed=1))
    train(fresh, 20, fgsf.Scrubber(fresh, every=5, seed=1), set_to_none=True)
    assert torch.equal(weights(views), weights(fresh))


def test_the_optimisers_state_is_left_alone():
    model = net()
    scrubber = fgsf.Scrubber(model, every=1)
    optimiser = train(model, 3)
    state = {k: {n: t.clone() for n, t in v.items()} for k, v in optimiser.state.items()}
    scrubber.step()
    for k, v in optimiser.state.items():
        for n, t in v.items():
            assert torch.equal(t, state[k][n]), n


def test_a_resumed_scrubber_is_the_one_never_stopped():
    straight, stopped = net(), net()
    train(straight, 25, fgsf.Scrubber(straight, every=10, seed=5))
    first = fgsf.Scrubber(stopped, every=10, seed=5)
    optimiser = train(stopped, 15, first)  # stopped mid-window: 5 batches booked
    saved = {"model": stopped.state_dict(), "adam": optimiser.state_dict()}
    scrub_state = first.state_dict()
    resumed = net(7)
    resumed.load_state_dict(saved["model"])
    adam = torch.optim.Adam(resumed.parameters(), lr=1e-3)
    adam.load_state_dict(saved["adam"])
    second = fgsf.Scrubber(resumed, every=10, seed=5)
    second.load_state_dict(scrub_state)
    # The data of the straight run's steps 16-25: train() draws the same batch each step.
    train(resumed, 10, second, optimiser=adam)
    assert torch.equal(weights(straight), weights(resumed))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"every": 0}, "every must be an int >= 1"),
        ({"lam": -1.0}, "lam must be"),
        ({"law": "sqrt"}, "law must be one of"),
        ({"floor": -1.0}, "floor must be"),
    ],
)
def test_bad_settings_are_refused_before_anything_changes(kwargs, message):
    model = net()
    before = weights(model).clone()
    with pytest.raises(ValueError, match=message):
        fgsf.Scrubber(model, **kwargs)
    assert torch.equal(weights(model), before)


def test_a_wrong_fisher_is_refused_naming_the_module():
    scrubber = fgsf.Scrubber([net(0), net(1)], every=1)
    with pytest.raises(ValueError, match="grads_sq has 1 entries for 2 modules"):
        scrubber.step([torch.ones(257)])
    with pytest.raises(ValueError, match=r"grads_sq\[1\] has shape \(3,\); module 1 has 257"):
        scrubber.step([torch.ones(257), torch.ones(3)])
