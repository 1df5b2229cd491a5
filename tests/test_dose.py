"""The dose axis and the plasticity diagnostics: each against a direct computation, and every
method's applications counted in a real run."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from fgsf.rl import methods
from fgsf.rl.diagnostics import Diagnostics
from fgsf.rl.dose import DoseMeter
from fgsf.rl.metrics import COLUMNS, feature_ranks, last_hidden, read_metrics, relu_outputs
from fgsf.rl.networks import TwinCritic
from fgsf.rl.replay import ReplayBuffer
from fgsf.rl.sac import SAC, SACConfig
from fgsf.rl.train import Trainer


def _agent() -> SAC:
    torch.manual_seed(0)
    return SAC(3, 1, SACConfig(hidden=(16, 8)), torch.device("cpu"))


def test_feature_ranks_are_those_of_the_singular_values() -> None:
    # Orthogonal factors around singular values 3, 2, 1, 0.
    q1, _ = torch.linalg.qr(torch.randn(6, 6, generator=torch.Generator().manual_seed(1)))
    q2, _ = torch.linalg.qr(torch.randn(4, 4, generator=torch.Generator().manual_seed(2)))
    features = q1[:, :4] @ torch.diag(torch.tensor([3.0, 2.0, 1.0, 0.0])) @ q2.T
    p = np.array([3, 2, 1]) / 6
    effective, stable = feature_ranks(features)
    assert effective == pytest.approx(math.exp(-(p * np.log(p)).sum()), rel=1e-6)
    assert stable == pytest.approx((9 + 4 + 1) / 9, rel=1e-6)
    assert feature_ranks(torch.ones(5, 3)) == pytest.approx((1.0, 1.0))
    assert feature_ranks(torch.zeros(5, 3)) == (0.0, 0.0)


def test_last_hidden_takes_each_heads_last_relu() -> None:
    torch.manual_seed(0)
    critic = TwinCritic(3, 1, (16, 8))
    obs, act = torch.randn(10, 3), torch.randn(10, 1)
    features = last_hidden(critic, relu_outputs(critic, obs, act))
    x = torch.cat([obs, act], -1)
    assert [f.shape for f in features] == [(10, 8), (10, 8)]
    for head, f in zip((critic.q1, critic.q2), features, strict=True):
        torch.testing.assert_close(f, head[:4](x), rtol=0, atol=0)  # Linear, ReLU, Linear, ReLU


def test_a_dose_is_the_squared_move_over_the_squared_norm_of_what_changed() -> None:
    agent, meter = _agent(), DoseMeter()
    meter.snapshot(agent)
    before = agent.critic.flat.params.detach().clone()
    with torch.no_grad():
        agent.critic.flat.params.mul_(0.5)
        agent.actor.flat.params.add_(1.0)  # changed, but the hook does not name it: not booked
    meter.measure(agent, ["critic"])
    expected = float(((0.5 * before) - before).square().sum() / before.square().sum())
    row = meter.columns()
    assert row["dose_critic"] == pytest.approx(0.25) == pytest.approx(expected)
    assert (row["applied_critic"], row["applied_actor"]) == (1, 0)
    assert math.isnan(row["dose_actor"])
    meter.snapshot(agent)
    meter.measure(agent, ["critic"])  # an application that moved nothing: dose 0, counted
    again = DoseMeter()
    again.load_state_dict(meter.state_dict())
    row = again.columns()
    assert (row["dose_critic"], row["dose_total_critic"], row["applied_critic"]) == (
        0.0,
        pytest.approx(0.25),
        2,
    )


def test_distances_from_the_weights_built_and_the_logged_gradient_norm() -> None:
    agent = _agent()
    buffer = ReplayBuffer(100, 3, 1)
    rng = np.random.default_rng(0)
    for _ in range(50):
        buffer.add(rng.normal(size=3), rng.uniform(-1, 1, 1), 1.0, rng.normal(size=3), False)
    diagnostics = Diagnostics(0, 16, 16, torch.device("cpu"))
    diagnostics.built(agent)
    row = diagnostics.row(agent, buffer)
    assert row["init_distance_critic"] == 0.0 and math.isnan(row["grad_norm_critic"])
    assert row["weight_norm_actor"] == pytest.approx(float(agent.actor.flat.params.norm()))
    start = agent.critic.flat.params.detach().clone()
    batch = buffer.sample(16, rng, torch.device("cpu"))
    result = agent.update(batch, update_target=True, measure=True)
    diagnostics.logged_update(result)
    row = diagnostics.row(agent, buffer)
    moved = float((agent.critic.flat.params - start).norm(dtype=torch.float64))
    assert row["init_distance_critic"] == pytest.approx(moved) and moved > 0
    assert row["grad_norm_critic"] == result.critic.grad_norm > 0
    assert math.isnan(agent.update(batch, update_target=True).critic.grad_norm)
    assert 1 <= row["erank_critic"] <= 8 and 1 <= row["srank_critic"] <= row["erank_critic"]


@pytest.mark.parametrize(
    ("method", "settings", "applications"),
    [
        ("sac", {}, lambda row: 0),
        ("reset", {}, lambda row: 1),  # once, when priming ends
        ("fgsf", {}, lambda row: row["updates"] // 10),
        ("shrink-perturb", {"sp_every": 100}, lambda row: row["sp_applied"]),
        ("redo", {"redo_every": 50}, lambda row: row["updates"] // 50),
        ("gaussian", {"noise_match": "fgsf"}, lambda row: row["updates"] // 10),
    ],
)
@pytest.mark.slow
def test_every_method_books_each_application(tiny_config, method, settings, applications) -> None:
    cfg = tiny_config(method=method, steps=500, prime_updates=100, prime_transitions=50, **settings)
    Trainer(cfg, progress=False).run()
    metrics = read_metrics(cfg.run_dir() / "metrics.csv")
    last = {k: v[-1] for k, v in metrics.items()}
    # Its columns: every run's, then exactly those its record documents.
    names = list(metrics)
    assert names[: len(COLUMNS)] == list(COLUMNS)
    assert sorted(names[len(COLUMNS) :]) == sorted(methods.get(method).columns)
    assert last["applied_critic"] == last["applied_actor"] == applications(last)
    doses = metrics["dose_critic"][np.isfinite(metrics["dose_critic"])]
    if method == "sac":
        assert doses.size == 0 and last["dose_total_critic"] == 0
    else:
        assert (doses >= 0).all() and doses.size > 0
        assert np.isfinite(metrics["erank_critic"]).all()
    if method == "reset":  # a brand-new agent is about as far from the old as two draws are
        assert 1.0 < last["dose_total_critic"] < 3.0
