"""Ensembles: K runs as one batched model (fgsf.rl.ensemble, fgsf.rl.ensemble_train).

Each member must be a single run in all but the update: the same initial weights and scrub
noise as a single run of its seed, bit for bit; the batched update equal to SAC's to float32
rounding; nothing one member does (a reset, a divergence) reaching another's numbers; and
exact resume after SIGKILL.
"""

from __future__ import annotations

import dataclasses
import json
import random
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

import fgsf
from conftest import TINY, run_cli
from fgsf.rl.config import TrainConfig, to_flags
from fgsf.rl.ensemble import EnsembleSAC
from fgsf.rl.ensemble_train import EnsembleTrainer, compatible
from fgsf.rl.replay import Batch, ReplayBuffer
from fgsf.rl.sac import SAC, FisherRequest, SACConfig
from fgsf.rl.train import Trainer
from test_train_cli import assert_same_metrics


def _members(tmp_path, methods, **overrides):
    return [
        TrainConfig(**{**TINY, "out": str(tmp_path), "method": m, "seed": s, **overrides})
        for s, m in enumerate(methods)
    ]


def _batch(rng, n, obs_dim, act_dim):
    def t(*tail):
        return torch.as_tensor(rng.standard_normal((n, *tail)), dtype=torch.float32)

    return Batch(t(obs_dim), torch.tanh(t(act_dim)), t(), t(obs_dim), torch.zeros(n))


def test_one_member_update_equals_the_single_run_update():
    """K = 1 draws the same noise as SAC.update (same shapes, same order), so the batched
    arithmetic must give SAC's losses, steps, weights and per-sample Fisher to rounding."""
    cfg = SACConfig(hidden=(16, 16), critic_fisher="mc")
    cpu = torch.device("cpu")
    torch.manual_seed(3)
    single = SAC(5, 2, cfg, cpu)
    torch.manual_seed(3)
    ens = EnsembleSAC(1, 5, 2, cfg, cpu)
    member = ens.member(0)
    assert torch.equal(member.critic.flat.params, single.critic.flat.params)
    assert torch.equal(member.actor.flat.params, single.actor.flat.params)
    rng = np.random.default_rng(0)
    for i in range(5):
        batch = _batch(rng, 32, 5, 2)
        ask = FisherRequest(critic=True, actor=True)
        torch.manual_seed(100 + i)
        a = single.update(batch, update_target=True, fisher=ask, measure_kl=True)
        torch.manual_seed(100 + i)
        (b,) = ens.update(
            Batch(*(x.unsqueeze(0) for x in batch)),
            update_target=True,
            fisher=[ask],
            measure_kl=True,
        )
        for name in ("critic", "actor"):
            ua, ub = a.networks[name], b.networks[name]
            assert ub.loss == pytest.approx(ua.loss, rel=1e-5)
            assert ub.step_sq == pytest.approx(ua.step_sq, rel=1e-3)
            assert ub.update_kl == pytest.approx(ua.update_kl, rel=1e-2, abs=1e-12)
            fa = single.networks[name].diagonal_fisher(ua.layers)
            fb = member.networks[name].diagonal_fisher(ub.layers)
            torch.testing.assert_close(fb, fa, rtol=1e-4, atol=1e-9)
        assert b.alpha == pytest.approx(a.alpha, rel=1e-6)
    for name in ("critic", "actor"):
        torch.testing.assert_close(
            member.networks[name].flat.params, single.networks[name].flat.params, rtol=0, atol=2e-6
        )
    torch.testing.assert_close(
        member.critic.target_flat.params, single.critic.target_flat.params, rtol=0, atol=2e-6
    )
    assert member.alpha == pytest.approx(single.alpha, rel=1e-6)


def test_a_member_starts_and_scrubs_as_the_single_run_of_its_seed(tmp_path):
    """Same initial weights; then one scrub through each one's own intervention, with the same
    Fisher, adds the same noise, bit for bit."""
    cfgs = _members(tmp_path / "ens", ["fgsf", "fgsf", "fgsf"])
    ensemble = EnsembleTrainer(cfgs)
    alone = Trainer(dataclasses.replace(cfgs[1], out=str(tmp_path / "alone")), progress=False)
    member = ensemble.members[1]
    try:
        gen = torch.Generator().manual_seed(0)
        fishers = {
            name: torch.rand(net.flat.numel, generator=gen) ** 4
            for name, net in alone.agent.networks.items()
        }
        for name, net in alone.agent.networks.items():
            assert torch.equal(member.agent.networks[name].flat.params, net.flat.params), name
        due = cfgs[1].scrub_every
        with member.generators:
            member.intervention.after_update(member.agent, None, dict(fishers), due)
        alone.intervention.after_update(alone.agent, None, dict(fishers), due)
        for name, net in alone.agent.networks.items():
            changed = member.agent.networks[name].flat.params
            assert not torch.equal(changed, ensemble.members[0].agent.networks[name].flat.params)
            assert torch.equal(changed, net.flat.params), name
    finally:
        for trainer in (*ensemble.members, alone):
            trainer.close()


def _rows(trainer: EnsembleTrainer, k: int) -> list[torch.Tensor]:
    sac = trainer.sac
    assert sac is not None and sac.critic.target is not None
    return [
        sac.actor.params.detach()[k],
        sac.critic.params.detach()[k],
        sac.critic.target[k],
        sac.log_alpha.detach()[k],
        sac.critic.adam.m[k],
        sac.actor.adam.v[k],
    ]


def test_a_reset_or_a_divergence_in_one_member_leaves_the_others_bit_identical(tmp_path):
    plain = EnsembleTrainer(_members(tmp_path / "plain", ["sac", "sac", "sac"]))
    plain.run()
    reset = EnsembleTrainer(_members(tmp_path / "reset", ["sac", "reset", "sac"]))
    reset.run()
    assert reset.members[1].state.resets == 1  # reset_every 500 of 900 steps
    diverging = EnsembleTrainer(_members(tmp_path / "nan", ["sac", "sac", "sac"]))
    poisoned = diverging.members[1]

    def poison(agent, result, fishers, update_index):
        if update_index == 50:
            agent.critic.flat.params[7] = float("nan")
            return ["critic"]
        return []

    poisoned.intervention.after_update = poison
    diverging.run()
    assert list(diverging.diverged) == [poisoned.run_dir]
    assert "a parameter of the critic is not finite" in diverging.diverged[poisoned.run_dir]
    assert not (poisoned.run_dir / "summary.json").exists()
    assert (
        json.loads((poisoned.run_dir / "checkpoints" / "LATEST.json").read_text())[0]["step"] == 300
    )  # its last good checkpoint: update 50 came at step 350
    for other in (reset, diverging):
        assert not torch.equal(_rows(other, 1)[0], _rows(plain, 1)[0])
        for k in (0, 2):
            for a, b in zip(_rows(plain, k), _rows(other, k), strict=True):
                assert torch.equal(a, b)
            assert_same_metrics(plain.members[k].run_dir, other.members[k].run_dir)
            assert (other.members[k].run_dir / "summary.json").exists()


def _ensemble_flags(cfgs: list[TrainConfig]) -> list[str]:
    """``fgsf ensemble`` flags for members that differ in method and seed only."""
    flags = to_flags(cfgs[0])
    for name in ("--seed", "--method"):
        i = flags.index(name)
        del flags[i : i + 2]
    methods = sorted({c.method for c in cfgs}, key=[c.method for c in cfgs].index)
    return [*flags, "--methods", *methods, "--seeds", *sorted({str(c.seed) for c in cfgs})]


def test_sigkill_then_resume_equals_an_uninterrupted_ensemble(tmp_path):
    def members(out):
        return [
            TrainConfig(
                **{**TINY, "steps": 1200, "checkpoint_every": 200, "log_every": 100},
                out=str(out),
                method=m,
                seed=s,
                scrub_every=3,
            )
            for m in ("sac", "fgsf")
            for s in (0, 1)
        ]

    straight, killed = members(tmp_path / "straight"), members(tmp_path / "killed")
    done = run_cli("ensemble", *_ensemble_flags(straight))
    assert done.returncode == 0, done.stderr
    proc = subprocess.Popen(
        [sys.executable, "-m", "fgsf.cli", "ensemble", *_ensemble_flags(killed)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    index = killed[-1].run_dir() / "checkpoints" / "LATEST.json"
    deadline = time.monotonic() + 180
    while proc.poll() is None and time.monotonic() < deadline:
        if index.exists() and len(json.loads(index.read_text() or "[]")) == 2:
            break
        time.sleep(0.05)
    time.sleep(random.Random(11).uniform(0.0, 1.0))
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (killed[0].run_dir() / "summary.json").exists()
    # A kill between two members' checkpoints of one step: the last member lacks the newest.
    between = tmp_path / "between"
    shutil.copytree(tmp_path / "killed", between)
    last = [dataclasses.replace(c, out=str(between)) for c in killed]
    entries = json.loads((last[-1].run_dir() / "checkpoints" / "LATEST.json").read_text())
    (last[-1].run_dir() / "checkpoints" / "LATEST.json").write_text(json.dumps(entries[1:]))
    for cfgs in (killed, last):
        resumed = run_cli("ensemble", *_ensemble_flags(cfgs))
        assert resumed.returncode == 0, resumed.stderr
        for a, b in zip(straight, cfgs, strict=True):
            assert_same_metrics(a.run_dir(), b.run_dir())


def test_what_cannot_share_an_ensemble_is_refused(tmp_path):
    base = _members(tmp_path, ["sac", "fgsf"])
    with pytest.raises(ValueError, match=r"hidden \(32, 32\) vs \(64, 64\)"):
        compatible([base[0], dataclasses.replace(base[1], hidden=(64, 64))])
    with pytest.raises(ValueError, match="the same run directory"):
        compatible([base[0], base[0]])
    with pytest.raises(ValueError, match="priming is not supported"):
        compatible([dataclasses.replace(base[0], prime_updates=10)])
    result = run_cli("ensemble", "--members", str(tmp_path / "x.json"), "--seeds", "1")
    assert result.returncode == 2 and "give no other settings" in result.stderr


def test_members_trained_apart_do_not_resume_as_one(tmp_path):
    cfgs = _members(tmp_path, ["sac", "sac"], steps=300, checkpoint_every=300)
    assert run_cli("train", *to_flags(cfgs[0])).returncode == 0
    mixed = run_cli("ensemble", *_ensemble_flags(cfgs))
    assert mixed.returncode == 2 and "some members have no checkpoint" in mixed.stderr
    single = run_cli("ensemble", *_ensemble_flags(cfgs[:1]))
    assert single.returncode == 2 and "trained as a single run" in single.stderr
    EnsembleTrainer(cfgs[1:]).run()
    back = run_cli("train", "--resume", str(cfgs[1].run_dir()), "--steps", "600")
    assert back.returncode == 2 and "was trained in an ensemble" in back.stderr


def test_members_share_no_generator_with_the_global_one(tmp_path):
    """A member draws only from its own generators: drawing from torch's and the kernel's
    global ones in between changes nothing."""
    runs = []
    for name, disturb in (("a", False), ("b", True)):
        trainer = EnsembleTrainer(_members(tmp_path / name, ["fgsf", "sac"], steps=600))
        if disturb:
            original = trainer._update

            def update(*, logged, original=original):
                torch.randn(17)
                fgsf.manual_seed(123)
                original(logged=logged)

            trainer._update = update
        trainer.run()
        runs.append(trainer)
    for k in (0, 1):
        for a, b in zip(_rows(runs[0], k), _rows(runs[1], k), strict=True):
            assert torch.equal(a, b)


def test_replay_of_each_member_is_its_own():
    """The batch rows come from each member's own buffer and generator."""
    buffers = [ReplayBuffer(10, 2, 1) for _ in range(2)]
    for k, b in enumerate(buffers):
        for _ in range(10):
            b.add(np.full(2, k, np.float32), np.zeros(1, np.float32), float(k), np.zeros(2), False)
    rows = [b.sample(4, np.random.default_rng(0), torch.device("cpu")) for b in buffers]
    stacked = Batch(*(torch.stack(f) for f in zip(*rows)))
    assert stacked.obs.shape == (2, 4, 2)
    assert torch.equal(stacked.reward[1], torch.ones(4))


def test_a_study_packs_what_can_share_an_ensemble_evenly(tmp_path):
    from fgsf.study.runner import Pack, pack
    from fgsf.study.spec import Run

    def run(task="cartpole-balance", seed=0, **kw):
        cfg = TrainConfig(**{**TINY, "task": task, "seed": seed, "out": str(tmp_path), **kw})
        return Run("default", cfg)

    runs = [run(seed=s) for s in range(5)]
    runs += [run(task="pendulum-swingup", seed=s) for s in range(2)]
    runs += [run(seed=9, prime_updates=10), run(seed=10, hidden=(64, 64))]
    jobs = pack(runs, 3)
    sizes = [j.size if isinstance(j, Pack) else 1 for j in jobs]
    assert sorted(sizes) == [1, 1, 2, 2, 3]  # 5 → 3 + 2, pendulum 2, primed and 64×64 alone
    assert sum(sizes) == len(runs)
    packed = [r.config.seed for j in jobs if isinstance(j, Pack) for r in j.members][:5]
    assert packed == [0, 1, 2, 3, 4]  # study order
    assert pack(runs, 1) == runs
