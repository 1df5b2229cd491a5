"""Every member of a pack sits at a single run's alignment, and the padding that puts it there
is no parameter (fgsf.rl.networks.RowLayout).

On AVX2 CPUs MKL's single-row product (acting, evaluation) gives other bits for the same
weights at another address modulo 16 bytes. What these tests check does not depend on the
machine: the addresses modulo 64 of every layer of every member, the bit-identity of each
member's batch-1 forward with the single run's, and that the padding stays zero and outside
every vector a scrub, norm, dose, Fisher or checkpoint reads.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from conftest import TINY, random_batch
from fgsf.rl.config import TrainConfig
from fgsf.rl.networks import ALIGN, NetworkRows
from fgsf.rl.sac import FisherRequest, Learner, SACConfig
from fgsf.rl.train import Trainer

CPU = torch.device("cpu")
OBS, ACT = 5, 1
# (32, 32) hidden: 1,313 parameters per critic head and 1,314 in the actor, neither a
# multiple of 16, so that without padding members k ≥ 1 would start elsewhere modulo 64.
CFG = SACConfig(hidden=(32, 32))


def _learner(seeds: list[int]) -> Learner:
    learner = Learner(len(seeds), OBS, ACT, CFG, CPU)
    for seed in seeds:
        torch.manual_seed(seed)
        learner.member(len(learner.members))
    return learner


def _addresses(learner: Learner, k: int) -> dict[str, list[int]]:
    """Every parameter view of member k (modules, target, batched layer views) modulo 64."""
    member = learner.members[k]
    out = {}
    for name, net in member.networks.items():
        modules = [net.module] + ([net.target] if net.target is not None else [])
        out[name] = [p.data_ptr() % 64 for m in modules for p in m.parameters()]
        rows: NetworkRows = getattr(learner, name)
        per_row = [t for layer in rows.layers(rows.params.detach()) for t in layer]
        out[f"{name} rows"] = [
            t[k * rows.heads + h].data_ptr() % 64 for t in per_row for h in range(rows.heads)
        ]
    return out


@pytest.mark.parametrize("size", [1, 2, 3, 8])
def test_every_members_layers_sit_where_a_single_runs_do(size):
    single = _addresses(_learner([0]), 0)
    learner = _learner(list(range(size)))
    for k in range(size):
        assert _addresses(learner, k) == single, f"member {k} of {size}"
    for name in ("actor", "critic"):
        rows: NetworkRows = getattr(learner, name)
        blocks = rows.layout.blocks(rows.params.detach())  # [K, heads, size]
        assert rows.layout.stride % ALIGN == 0 and rows.layout.stride >= rows.layout.size
        for k in range(size):
            for h in range(rows.heads):  # every member's row and head block: 64-byte aligned
                assert blocks[k, h].data_ptr() % 64 == 0, (name, k, h)


@pytest.mark.parametrize("size", [2, 3, 8])
def test_a_members_batch1_forward_is_the_single_runs_bit_for_bit(size):
    """Acting and evaluation take one state at a time: the actor's mean and sample and both
    critics on a single row equal the single run's of the same seed, member by member."""
    g = torch.Generator().manual_seed(5)
    obs = torch.randn(1, OBS, generator=g)
    act = torch.rand(1, ACT, generator=g) * 2 - 1
    learner = _learner(list(range(size)))
    for k in range(size):
        alone = _learner([k]).members[0]
        member = learner.members[k]
        assert torch.equal(member.actor.module(obs)[0], alone.actor.module(obs)[0])
        for a, b in zip(member.critic.module(obs, act), alone.critic.module(obs, act)):
            assert torch.equal(a, b)
        torch.manual_seed(9)
        sampled = member.act(obs[0].numpy(), deterministic=False)
        torch.manual_seed(9)
        assert (sampled == alone.act(obs[0].numpy(), deterministic=False)).all()


def _padding(rows: NetworkRows) -> list[torch.Tensor]:
    """What lies between and after the head blocks of every row, and of its moments."""
    tensors = [rows.params.detach(), rows.adam.m, rows.adam.v]
    tensors += [rows.target] if rows.target is not None else []
    layout = rows.layout
    return [t.unflatten(-1, (layout.heads, layout.stride))[..., layout.size :] for t in tensors]


def test_updates_leave_the_padding_zero():
    learner = _learner([0, 1, 2])
    g = torch.Generator().manual_seed(2)
    for i in range(6):
        batches = [random_batch(g, 16, OBS, ACT) for _ in range(3)]
        asks = [FisherRequest(True, True)] * 3
        learner.update(batches, asks, update_target=True, measure=i % 2 == 0)
    for name in ("actor", "critic"):
        rows = getattr(learner, name)
        assert rows.layout.width > rows.layout.numel  # there is padding to check
        assert all(not p.any() for p in _padding(rows)), name
        assert rows.params.detach().any()


@pytest.mark.slow
@pytest.mark.parametrize("method", ["fgsf", "gaussian", "shrink-perturb"])
def test_no_method_writes_the_padding_or_reads_it(tmp_path, method):
    """A pack of three trained with a method that writes weights: padding zero throughout;
    the vectors a scrub, the Fisher, a norm and a checkpoint see hold the parameters only."""
    base = TrainConfig(**{**TINY, "out": str(tmp_path), "method": method, "steps": 480})
    cfgs = [dataclasses.replace(base, seed=s) for s in range(3)]
    trainer = Trainer(cfgs, progress=False)
    trainer.run()
    learner = trainer.learner
    assert learner is not None
    for name in ("actor", "critic"):
        rows = getattr(learner, name)
        assert all(not p.any() for p in _padding(rows)), (method, name)
    for run in trainer.runs:
        agent = run.agent
        state = agent.state_dict()
        for name, net in agent.networks.items():
            params = torch.cat([p.detach().reshape(-1) for p in net.module.parameters()])
            assert torch.equal(net.flat.vector(), params)  # what the kernels scrub
            assert torch.equal(state[name], params)  # what a checkpoint keeps
            adam = state[f"{name}_adam"]
            assert adam["m"].shape == adam["v"].shape == params.shape
        batch = run.buffer.sample(16, np.random.default_rng(0), CPU)
        critic_f, actor_f = agent.fisher(batch)
        assert critic_f.numel() == agent.critic.flat.numel
        assert actor_f.numel() == agent.actor.flat.numel
