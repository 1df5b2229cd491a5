"""Reset, FGSF and Gaussian noise act on the right networks at the right times."""

from __future__ import annotations

import math

import pytest
import torch

import fgsf
from fgsf.rl.config import TrainConfig
from fgsf.rl.methods.fgsf import FGSFOptions
from fgsf.rl.replay import Batch
from fgsf.rl.sac import SAC, FisherRequest

CPU = torch.device("cpu")


def setup(**cfg: object) -> tuple[SAC, object, TrainConfig]:
    torch.manual_seed(0)
    config = TrainConfig(hidden=(32, 32), **cfg)
    return SAC(6, 2, config.agent_config(), CPU), config.intervention(), config


def batch(seed: int) -> Batch:
    g = torch.Generator().manual_seed(seed)
    return Batch(
        torch.randn(64, 6, generator=g),
        torch.rand(64, 2, generator=g) * 2 - 1,
        torch.randn(64, generator=g),
        torch.randn(64, 6, generator=g),
        torch.zeros(64),
    )


def run_updates(agent: SAC, intervention, n: int) -> list[list[str]]:
    changed = []
    for i in range(1, n + 1):
        result = agent.update(batch(i), update_target=True, fisher=intervention.wants_fisher(i))
        fishers = intervention.fisher(agent, result)
        changed.append(intervention.after_update(agent, result, fishers, i))
    return changed


def test_sac_does_nothing():
    agent, intervention, _ = setup(method="sac")
    assert all(c == [] for c in run_updates(agent, intervention, 12))
    assert not intervention.after_env_step(agent, 200_000)


def test_reset_builds_a_brand_new_agent_on_schedule():
    agent, intervention, _ = setup(method="reset", reset_every=100)
    run_updates(agent, intervention, 3)
    old = (agent.actor.flat.params.clone(), agent.critic.flat.params.clone(), agent.alpha)
    assert not intervention.after_env_step(agent, 99)
    assert intervention.after_env_step(agent, 100)
    assert not torch.equal(agent.actor.flat.params, old[0])
    assert not torch.equal(agent.critic.flat.params, old[1])
    assert torch.equal(agent.critic.flat.params, agent.critic.target_flat.params)
    assert agent.alpha == 1.0 and old[2] != 1.0
    for adam in (agent.learner.critic.adam, agent.learner.actor.adam, agent.learner.alpha_adam):
        state = adam.state_dict(agent.k)  # optimiser state is gone too: a new optimiser's
        assert state.keys() == {"m", "v", "steps"}
        assert all(not t.any() for t in state.values())


def test_fgsf_scrubs_every_n_updates_only_the_chosen_networks():
    for scrub, networks in (
        ("both", ["critic", "actor"]),
        ("critic", ["critic"]),
        ("actor", ["actor"]),
    ):
        agent, intervention, _ = setup(method="fgsf", scrub=scrub, scrub_every=5, max_std=0.01)
        changed = run_updates(agent, intervention, 10)
        assert [i + 1 for i, c in enumerate(changed) if c] == [5, 10]
        assert changed[4] == networks
        assert intervention.wants_fisher(5) == ("critic" in networks, "actor" in networks)
        assert intervention.wants_fisher(4) == (False, False)


def test_fgsf_noise_is_the_fisher_shaped_scrub():
    agent, intervention, cfg = setup(
        method="fgsf", scrub="critic", scrub_every=1, max_std=0.05, lam=1e-3
    )
    result = agent.update(batch(0), update_target=True, fisher=FisherRequest(critic=True))
    fishers = intervention.fisher(agent, result)
    before = agent.critic.flat.params.clone()
    fgsf.manual_seed(9)
    intervention.after_update(agent, result, fishers, 1)
    delta = agent.critic.flat.params - before
    twin = before.clone()
    fgsf.manual_seed(9)
    # The harness's default law: relative, per weight and bias tensor of the critic.
    fgsf.scrub_(
        twin,
        fishers["critic"],
        cfg.options["lam"],
        segments=agent.critic.flat.segments(),
        **cfg.settings["fgsf"].law_options(),
    )
    assert torch.equal(agent.critic.flat.params, twin)
    assert float(delta.abs().max()) <= 0.05 * 6  # capped std: no draw beyond 6 sigma here
    assert intervention.last["critic"]["capped"] < 1  # the Fisher, not the cap, sets most stds


def test_kfac_scrub_is_the_kronecker_fisher_scrub_at_the_scheduled_lambda():
    import fgsf
    from fgsf.kronecker import KroneckerFisher

    agent, intervention, cfg = setup(
        method="fgsf",
        scrub="critic",
        scrub_every=1,
        fisher_structure="kfac",
        lam=1e-4,
        lam_schedule="adaptive",
        kfac_every=1,
    )
    twin_kf = KroneckerFisher(agent.critic.module, decay=cfg.options["kfac_decay"])
    for i in (1, 2):
        result = agent.update(batch(i), update_target=True, fisher=FisherRequest(critic=True))
        before = agent.critic.flat.params.clone()
        fgsf.manual_seed(i)
        assert intervention.fisher(agent, result) == {}  # K-FAC takes the layers themselves
        assert intervention.after_update(agent, result, {}, i) == ["critic"]
        twin = before.clone()
        twin_kf.update_(result.critic.layers)
        fgsf.manual_seed(i)
        trace = twin_kf.scrub_(twin, intervention.lam, **cfg.settings["fgsf"].law_options())
        assert torch.equal(agent.critic.flat.params, twin)
    assert intervention.schedule.seen == 2 and intervention.schedule.history[-1] == math.log10(
        trace
    )
    state = intervention.state_dict()
    assert set(state) == {"last", "energy", "schedule", "kfac"} and set(state["kfac"]) == {"critic"}


def test_kfac_samples_its_factors_every_kfac_every_scrubs_and_scrubs_every_time():
    agent, intervention, _ = setup(
        method="fgsf", scrub_every=2, fisher_structure="kfac", kfac_every=3
    )
    wanted = [i for i in range(1, 21) if intervention.wants_fisher(i) != (False, False)]
    assert wanted == [2, 8, 14, 20]  # scrubs 1, 4, 7, 10 of those at updates 2, 4, ..., 20
    changed = run_updates(agent, intervention, 20)
    assert [i + 1 for i, c in enumerate(changed) if c] == list(range(2, 21, 2))
    assert intervention.kfac["critic"].count == 4 and intervention.schedule.lam == 5e-7


def test_gaussian_variance_follows_the_parameter_mean():
    agent, intervention, _ = setup(method="gaussian", scrub="critic", scrub_every=1)
    result = agent.update(batch(0), update_target=True)
    before = agent.critic.flat.params.clone()
    intervention.after_update(agent, result, {}, 1)
    delta = agent.critic.flat.params - before
    want_std = math.sqrt(0.001 * abs(float(before.mean(dtype=torch.float64))))
    n = delta.numel()
    # The sample std of n normal draws is within 5 standard errors (std / sqrt(2n)).
    assert abs(float(delta.std()) - want_std) < 5 * want_std / math.sqrt(2 * n)

    agent, intervention, _ = setup(method="gaussian", noise_std=0.02, scrub="actor", scrub_every=1)
    before = agent.actor.flat.params.clone()
    intervention.after_update(agent, agent.update(batch(0), update_target=True), {}, 1)
    delta = agent.actor.flat.params - before
    assert abs(float(delta.std()) - 0.02) < 5 * 0.02 / math.sqrt(2 * delta.numel()) + 1e-3


def _shrinking(method: str, ratio: float, **cfg: object):
    """An agent, its method with ``scrub_shrink`` at the λ whose scrub adds ``ratio`` of the
    critic's weight energy, the Fisher of one update, and that update's result."""
    agent, probe, config = setup(method="fgsf", scrub="critic", scrub_every=1)
    result = agent.update(batch(0), update_target=True, fisher=FisherRequest(critic=True))
    fishers = probe.fisher(agent, result)
    law = FGSFOptions.parse(config.options).law_options()
    segments = agent.critic.flat.segments()
    energy = fgsf.scrub_stats(fishers["critic"], 1.0, segments=segments, **law).energy
    norm_sq = float(agent.critic.flat.params.double().square().sum())
    lam = (ratio * norm_sq / energy) ** 2  # the energy grows as λ^(1/2)
    cfg = {"scrub": "critic", "scrub_every": 1, "lam": lam, "scrub_shrink": True, **cfg}
    _, intervention, _ = setup(method=method, **cfg)
    return agent, intervention, fishers, result, lam


def test_scrub_shrink_scales_the_weights_by_the_energy_the_fgsf_scrub_will_add():
    agent, intervention, fishers, result, lam = _shrinking("fgsf", 0.3)
    before, actor = agent.critic.flat.params.clone(), agent.actor.flat.params.clone()
    fgsf.manual_seed(4)
    intervention.after_update(agent, result, fishers, 1)
    law = intervention.opts.law_options()
    segments = agent.critic.flat.segments()
    twin = before * math.sqrt(1 - 0.3)  # the scrub's expected energy is 0.3 of ‖θ‖²
    fgsf.manual_seed(4)
    fgsf.scrub_(twin, fishers["critic"], lam, segments=segments, **law)
    assert torch.allclose(agent.critic.flat.params, twin, rtol=1e-5, atol=1e-7)
    assert torch.equal(agent.actor.flat.params, actor)  # --scrub critic: the actor is left


def test_scrub_shrink_keeps_the_weight_energy_where_plain_noise_grows_it():
    """50 matched-Gaussian scrubs of 10% of ‖θ‖² each: with the shrink, ‖θ‖² stays near where
    it was (each scrub's draw moves it by about 1.2% on 2,754 weights, so 50 scrubs by about
    8%; the bound is 3.5 of those); without it, ‖θ‖² grows to about 1 + 50 · 0.1 = 6 times."""
    ratios = {}
    for shrink in (True, False):
        agent, intervention, fishers, result, _ = _shrinking(
            "gaussian", 0.1, noise_match="fgsf", scrub_shrink=shrink
        )
        start = float(agent.critic.flat.params.double().square().sum())
        for i in range(1, 51):
            intervention.after_update(agent, result, fishers, i)
        ratios[shrink] = float(agent.critic.flat.params.double().square().sum()) / start
    assert abs(ratios[True] - 1) < 0.3 and ratios[False] > 4


def test_scrub_shrink_zeroes_weights_the_noise_outweighs():
    agent, intervention, fishers, result, _ = _shrinking("gaussian", 2.0, noise_match="fgsf")
    fgsf.manual_seed(2)
    intervention.after_update(agent, result, fishers, 1)
    noise_only = torch.zeros_like(agent.critic.flat.params)
    std = math.sqrt(intervention.energy["critic"] / noise_only.numel())  # its one std
    fgsf.manual_seed(2)
    fgsf.scrub_(noise_only, torch.zeros_like(noise_only), std**4, power=0.0, damping=1.0)
    assert torch.allclose(agent.critic.flat.params, noise_only, rtol=1e-5, atol=1e-8)


def test_scrub_shrink_needs_the_diagonal_fisher():
    with pytest.raises(ValueError, match="--scrub-shrink needs --fisher-structure diag"):
        TrainConfig(method="fgsf", fisher_structure="kfac", scrub_shrink=True).validate()
