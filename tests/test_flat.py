"""flatten_parameters: a flattened network behaves exactly as before."""

from __future__ import annotations

import pytest
import torch
from torch import nn

import fgsf


def mlp(seed: int = 0) -> nn.Module:
    torch.manual_seed(seed)
    return nn.Sequential(
        nn.Linear(11, 64),
        nn.ReLU(),
        nn.LayerNorm(64),
        nn.Linear(64, 64),
        nn.Tanh(),
        nn.Linear(64, 3),
    )


def batch(seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(32, 11, generator=gen), torch.randn(32, 3, generator=gen)


def loss(net: nn.Module, seed: int) -> torch.Tensor:
    x, y = batch(seed)
    return ((net(x) - y) ** 2).mean()


def test_views_cover_every_parameter_in_order():
    net = mlp()
    values = [p.detach().clone() for p in net.parameters()]
    flat = fgsf.flatten_parameters(net)
    assert flat.numel == sum(v.numel() for v in values)
    assert torch.equal(flat.params, torch.cat([v.reshape(-1) for v in values]))
    loss(net, 0).backward()
    assert torch.equal(flat.grads, torch.cat([p.grad.reshape(-1) for p in net.parameters()]))
    assert list(flat.slices()) == [name for name, _ in net.named_parameters()]


def test_outputs_and_gradients_unchanged():
    twin, net = mlp(), mlp()
    fgsf.flatten_parameters(net)
    x, _ = batch(1)
    assert torch.equal(twin(x), net(x))
    loss(twin, 1).backward()
    loss(net, 1).backward()
    for a, b in zip(twin.parameters(), net.parameters(), strict=True):
        assert torch.equal(a.grad, b.grad)


@pytest.mark.parametrize("build_before", [False, True])
def test_adam_steps_identical_to_unflattened_twin(build_before):
    twin, net = mlp(), mlp()
    opt_twin = torch.optim.Adam(twin.parameters(), lr=3e-4)
    opt = torch.optim.Adam(net.parameters(), lr=3e-4) if build_before else None
    flat = fgsf.flatten_parameters(net)
    opt = opt or torch.optim.Adam(net.parameters(), lr=3e-4)
    for step in range(5):
        opt_twin.zero_grad()
        loss(twin, step).backward()
        opt_twin.step()
        flat.zero_grad()
        loss(net, step).backward()
        opt.step()
    for a, b in zip(twin.parameters(), net.parameters(), strict=True):
        assert torch.equal(a, b)
    assert torch.equal(flat.params, torch.cat([p.detach().reshape(-1) for p in twin.parameters()]))


def test_state_dict_round_trip_keeps_the_views():
    source, net = mlp(1), mlp(2)
    flat = fgsf.flatten_parameters(net)
    net.load_state_dict(source.state_dict())
    assert torch.equal(
        flat.params, torch.cat([p.detach().reshape(-1) for p in source.parameters()])
    )
    restored = mlp(3)
    restored.load_state_dict(net.state_dict())
    x, _ = batch(0)
    assert torch.equal(restored(x), source(x))


def test_scrub_on_the_flat_buffer_moves_the_module():
    net = mlp()
    flat = fgsf.flatten_parameters(net)
    before = [p.detach().clone() for p in net.parameters()]
    fgsf.scrub_(flat.params, torch.full((flat.numel,), 1.0), 1e-4, seed=0)
    assert all(not torch.equal(a, b) for a, b in zip(before, net.parameters(), strict=True))


def test_replaced_gradients_fail_loudly():
    net = mlp()
    flat = fgsf.flatten_parameters(net)
    opt = torch.optim.Adam(net.parameters())
    opt.zero_grad()  # set_to_none=True by default: the .grad views are dropped
    loss(net, 0).backward()
    with pytest.raises(
        RuntimeError, match=r"'0.weight'.*\.grad is no longer a view.*set_to_none=False"
    ):
        _ = flat.grads
    opt.zero_grad(set_to_none=False)


def test_moved_module_fails_loudly():
    net = mlp()
    flat = fgsf.flatten_parameters(net)
    net.double()
    with pytest.raises(RuntimeError, match="storage is no longer a view"):
        _ = flat.params


def test_refuses_mixed_or_empty_modules():
    with pytest.raises(ValueError, match="no parameters"):
        fgsf.flatten_parameters(nn.ReLU())
    mixed = nn.Sequential(nn.Linear(2, 2), nn.Linear(2, 2).double())
    with pytest.raises(ValueError, match="one dtype and device"):
        fgsf.flatten_parameters(mixed)
