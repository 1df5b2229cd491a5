"""The relative noise law, the scrub statistics and the matched Gaussian control, against
direct numpy computations.

Tolerances: quantiles come from a histogram whose bins are 2^(1/16) ≈ 4.4% wide, so they agree
with numpy's to that width; sample variances of m normal draws are within 5·√(2/m) relative
with probability above 1 - 1e-6 (fixed seeds).
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

import fgsf
from fgsf.kernels import scrub_torch_
from fgsf.rl.config import TrainConfig
from fgsf.rl.sac import SAC, NetworkUpdate, UpdateResult

BIN = 2 ** (1 / 16)


def critic_like_fisher(seed: int = 0, n: int = 50_000) -> tuple[np.ndarray, list[int]]:
    """Heavy-tailed entries over decades, 5% exact zeros, in four layers of different scales."""
    rng = np.random.default_rng(seed)
    ends = [2_000, 2_100, 40_000, n]
    f = (rng.lognormal(-5, 2.5, n) * np.repeat([1.0, 30.0, 1e-2, 1e3], np.diff([0, *ends]))).astype(
        np.float32
    )
    f[rng.random(n) < 0.05] = 0
    return f, ends


def relative_stds(
    f: np.ndarray,
    ends: list[int],
    lam: float,
    floor: float,
    samples: float,
    max_std: float | None = None,
) -> np.ndarray:
    out = []
    for seg in np.split(f.astype(np.float64), ends[:-1]):
        rel = seg / seg.mean() if seg.mean() > 0 else np.zeros_like(seg)
        out.append(lam**0.25 * (samples * np.maximum(rel, floor)) ** -0.25)
    s = np.concatenate(out)
    return s if max_std is None else np.minimum(s, max_std)


def assert_stats_match(stats: fgsf.ScrubStats, stds: np.ndarray, f: np.ndarray) -> None:
    assert stats.numel == stds.size
    assert stats.trace == pytest.approx(f.astype(np.float64).sum(), rel=1e-9)
    assert stats.energy == pytest.approx(np.sum(stds**2), rel=1e-5)
    assert stats.capped == np.sum(stds >= stds.max() * (1 - 1e-6))
    for q in (0.1, 0.5, 0.9):
        want = np.quantile(stds, q)
        assert want / BIN <= stats.std_quantile(q) <= want * BIN, q


@pytest.mark.parametrize("path", ["native", "torch"])
def test_relative_law_statistics_match_numpy(path: str) -> None:
    f, ends = critic_like_fisher()
    kw = dict(law="relative", floor=1e-3, samples=1e7, segments=ends)
    if path == "native":
        stats = fgsf.scrub_stats(f, 5e-7, **kw)
    else:  # the CUDA path's code, run on CPU tensors
        stats = scrub_torch_(None, torch.from_numpy(f), 5e-7, stats=True, **kw)
    assert_stats_match(stats, relative_stds(f, ends, 5e-7, 1e-3, 1e7), f)
    # The per-layer normalisation: scaling one layer's Fisher by 1e4 changes no std.
    g = f.copy()
    g[2_100:40_000] *= 1e4
    assert fgsf.scrub_stats(g, 5e-7, **kw).energy == pytest.approx(stats.energy, rel=1e-5)


def test_capped_absolute_law_statistics_match_numpy() -> None:
    f, _ = critic_like_fisher(1)
    stats = fgsf.scrub_stats(f, 5e-7, law="absolute", max_std=1e-3)
    stds = np.minimum(5e-7**0.25 * (f.astype(np.float64) + 1e-8) ** -0.25, 1e-3)
    assert_stats_match(stats, stds, f)
    assert stats.capped_fraction > 0.9  # the problem the relative law fixes


def test_scrub_with_stats_adds_the_same_noise_and_the_stds_it_reports() -> None:
    f, ends = critic_like_fisher(2)
    kw = dict(law="relative", floor=1e-3, samples=1e6, segments=ends, seed=4)
    plain, counted = np.zeros_like(f), np.zeros_like(f)
    fgsf.scrub_(plain, f, 5e-6, **kw)
    stats = fgsf.scrub_(counted, f, 5e-6, stats=True, **kw)
    np.testing.assert_array_equal(plain, counted)
    # The noise really has the stds the law gives: within each std level, var = std².
    stds = relative_stds(f, ends, 5e-6, 1e-3, 1e6)
    at_floor = stds >= stds.max() * (1 - 1e-6)
    m = at_floor.sum()
    assert np.mean(plain[at_floor].astype(np.float64) ** 2) / stds.max() ** 2 == pytest.approx(
        1, abs=5 * math.sqrt(2 / m)
    )
    z = plain / stds
    assert np.var(z) == pytest.approx(1, abs=5 * math.sqrt(2 / z.size))
    assert stats.energy == pytest.approx(np.sum(stds**2), rel=1e-5)


def test_scrub_stats_writes_nothing_and_draws_no_stream() -> None:
    f, ends = critic_like_fisher(3)
    fgsf.manual_seed(1)
    state = fgsf.get_rng_state()
    before = f.copy()
    fgsf.scrub_stats(f, 5e-7, law="relative", segments=ends)
    assert fgsf.get_rng_state() == state
    np.testing.assert_array_equal(f, before)


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"law": "sqrt"}, "law must be one of absolute, relative"),
        ({"law": "relative", "floor": -1.0}, "floor must be finite and >= 0"),
        ({"law": "relative", "samples": 0.0}, "samples must be finite, > 0"),
        ({"law": "relative", "segments": [10, 5, 20]}, "segments must not decrease"),
        ({"law": "relative", "segments": [10]}, "segments must end at the buffer's length 20"),
        ({"law": "relative", "floor": 0.0}, "floor must be large enough"),
        ({"law": "absolute", "damping": 0.0}, "damping must be large enough"),
    ],
)
@pytest.mark.parametrize("path", ["native", "torch"])
def test_bad_law_arguments_are_refused_and_nothing_changes(
    kw: dict, message: str, path: str
) -> None:
    f = np.ones(20, np.float32)
    f[3] = 0.0  # a zero entry: infinite noise where nothing bounds it
    params = torch.full((20,), 0.5)
    with pytest.raises(ValueError, match=message):
        if path == "native":
            fgsf.scrub_(params, torch.from_numpy(f), 1e-3, seed=0, **kw)
        else:
            scrub_torch_(params, torch.from_numpy(f), 1e-3, seed=0, **kw)
    assert torch.equal(params, torch.full((20,), 0.5))


def test_diagonal_fisher_scrubs_with_the_relative_law_from_the_updated_estimate() -> None:
    f, ends = critic_like_fisher(4)
    est = fgsf.DiagonalFisher(f.size, decay=0.5)
    est.update_(torch.from_numpy(f))
    g = torch.from_numpy(np.roll(f, 7).copy())
    params = torch.zeros(f.size)
    stats = est.update_scrub_(
        g, params, 5e-7, law="relative", samples=1e6, segments=ends, stats=True, seed=2
    )
    assert isinstance(stats, fgsf.ScrubStats)
    updated = (0.5 * f + 0.5 * g.numpy()).astype(np.float32)
    np.testing.assert_allclose(est.fisher.numpy(), updated, rtol=1e-6)
    assert_stats_match(stats, relative_stds(updated, ends, 5e-7, 1e-3, 1e6), updated)


def _agent_and_result(cfg: TrainConfig) -> tuple[SAC, UpdateResult, dict[str, torch.Tensor]]:
    torch.manual_seed(0)
    agent = SAC(5, 2, cfg.agent_config(), torch.device("cpu"))
    rng = np.random.default_rng(0)
    fishers = {
        name: torch.from_numpy(rng.lognormal(-5, 2, net.flat.numel).astype(np.float32))
        for name, net in agent.networks.items()
    }
    return agent, UpdateResult(NetworkUpdate(0.0, 2.0), NetworkUpdate(0.0, 0.5), 1.0), fishers


def test_scrub_metrics_are_the_last_scrubs_figures_and_the_energy_ratio() -> None:
    cfg = TrainConfig(method="fgsf", hidden=(32, 32), scrub_every=1)
    agent, result, fishers = _agent_and_result(cfg)
    fisherscrub = cfg.intervention()
    for update in (1, 2):
        fisherscrub.after_update(agent, result, fishers, update)
    row = fisherscrub.metrics({"critic": 4.0, "actor": 1.0})
    for net, fisher, flat, step_sq in (
        ("critic", fishers["critic"], agent.critic.flat, 4.0),
        ("actor", fishers["actor"], agent.actor.flat, 1.0),
    ):
        assert fisher is not None
        stds = relative_stds(
            fisher.numpy(),
            flat.segments(),
            cfg.options["lam"],
            cfg.options["floor"],
            cfg.options["samples"],
        )
        assert row[f"scrub_capped_{net}"] == pytest.approx(np.mean(stds >= stds.max() * (1 - 1e-6)))
        for q in (10, 50, 90):
            want = np.percentile(stds, q)
            assert want / BIN <= row[f"scrub_std_p{q}_{net}"] <= want * BIN
        # Two scrubs since the last row, over the optimiser's Σ‖Δθ‖² of the same updates.
        assert row[f"scrub_energy_{net}"] == pytest.approx(2 * np.sum(stds**2) / step_sq, rel=1e-5)
    # A method without noise records no scrub figures (an open metrics schema).
    assert TrainConfig(method="sac").intervention().metrics({"critic": 1.0, "actor": 1.0}) == {}


def test_matched_gaussian_adds_exactly_the_energy_fgsf_would() -> None:
    cfg = TrainConfig(method="gaussian", noise_match="fgsf", hidden=(32, 32), scrub_every=1)
    agent, result, fishers = _agent_and_result(cfg)
    control = cfg.intervention()
    assert control.wants_fisher(1) == (True, True) and control.wants_fisher(2) == (True, True)
    before = agent.critic.flat.params.clone()
    control.after_update(agent, result, fishers, 1)
    fgsf_cfg = TrainConfig(method="fgsf", hidden=(32, 32), scrub_every=1)
    fisherscrub = fgsf_cfg.intervention()
    agent2, _, _ = _agent_and_result(fgsf_cfg)
    fisherscrub.after_update(agent2, result, fishers, 1)
    for net in ("critic", "actor"):
        assert control.energy[net] == pytest.approx(fisherscrub.energy[net], rel=1e-6)
        assert control.last[net]["capped"] == 1.0  # isotropic: every weight at the one std
    noise = (agent.critic.flat.params - before).double()
    assert float(noise.square().sum()) == pytest.approx(
        control.energy["critic"], rel=5 * math.sqrt(2 / noise.numel())
    )
    with pytest.raises(ValueError, match="noise-std must be none with --noise-match fgsf"):
        TrainConfig(method="gaussian", noise_match="fgsf", noise_std=0.1).validate()


def test_old_configs_keep_the_absolute_law() -> None:
    new = json.loads(TrainConfig(method="fgsf", max_std=1e-3).to_json())
    old = {**{k: v for k, v in new.items() if k != "options"}, **new["options"]}  # were flat
    del old["law"]
    assert TrainConfig.from_json(json.dumps(old)).options["law"] == "absolute"
    assert TrainConfig.from_json(json.dumps(old)).options["max_std"] == 1e-3
    fresh = TrainConfig(method="fgsf")
    assert fresh.options["law"] == "relative" and fresh.options["max_std"] is None


def test_the_law_keywords_are_one_record() -> None:
    """Every scrub call reads its law through ScrubOptions: the defaults given explicitly scrub
    bit for bit as the implicit ones, and an unknown keyword is refused by name, untouched."""
    rng = np.random.default_rng(1)
    f = rng.lognormal(-5, 2, 500).astype(np.float32)
    implicit, explicit = np.zeros(500, np.float32), np.zeros(500, np.float32)
    fgsf.scrub_(implicit, f, 1e-4, seed=3)
    defaults = dataclasses.asdict(fgsf.ScrubOptions())
    fgsf.scrub_(explicit, f, 1e-4, seed=3, **defaults)
    assert np.array_equal(implicit, explicit) and implicit.any()
    with pytest.raises(TypeError, match="bogus"):
        fgsf.scrub_(explicit, f, 1e-4, bogus=1.0)
    assert np.array_equal(implicit, explicit)
    with pytest.raises(ValueError, match="law must be one of absolute, relative"):
        fgsf.ScrubOptions(law="sqrt")
