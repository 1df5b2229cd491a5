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


def test_a_matrix_of_padded_rows_holds_the_parameters_block_by_block():
    """Two equal heads in the rows of a [2, 24] buffer, 4 elements of padding after each: the
    parameters and gradients are views there, vector() and editing() give them in order, and
    the padding stays untouched."""
    heads = nn.ModuleList([nn.Linear(3, 4), nn.Linear(3, 4)])  # 16 parameters a head
    values = torch.cat([p.detach().reshape(-1) for p in heads.parameters()])
    storage = torch.full((2, 20), -7.0)
    flat = fgsf.flatten_parameters(heads, storage[:, :16])
    assert torch.equal(flat.vector(), values) and flat.numel == 32
    assert torch.equal(storage[:, 16:], torch.full((2, 4), -7.0))
    assert heads[1].weight.data_ptr() == storage[1].data_ptr()
    with flat.editing() as vector:
        vector.mul_(2.0)
    assert torch.equal(flat.vector(), 2 * values) and torch.equal(heads[1].bias, 2 * values[28:])
    at = flat.index(torch.tensor([3, 17]))
    assert torch.equal(flat.params[at], 2 * values[[3, 17]])
    assert torch.equal(flat.params[flat.index(slice(28, 32))], heads[1].bias.detach())
    with pytest.raises(RuntimeError):
        with flat.editing() as vector:  # an error inside: nothing is written back
            vector.zero_()
            raise RuntimeError("stop")
    assert torch.equal(flat.vector(), 2 * values)
    (heads[0](torch.ones(1, 3)).sum() + heads[1](torch.ones(1, 3)).sum()).backward()
    assert torch.equal(flat.grads[1, 12:], torch.ones(4))  # head 1's bias gradient, in place


def test_a_parameter_across_two_rows_is_refused():
    with pytest.raises(ValueError, match="straddle two of its rows"):
        fgsf.flatten_parameters(nn.Linear(3, 4), torch.zeros(2, 8))
