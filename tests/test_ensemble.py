"""One SAC for one run and for K (fgsf.rl.sac.Learner, fgsf.rl.train.Trainer).

The update is SAC written directly, to float32 rounding; a member's numbers are bit-identical
whatever shares its learner: the update, the initial weights and scrub noise, the whole
``metrics.csv`` alone or in packs of two and eight in any position; nothing one member does
(a reset, a divergence) reaches another's numbers; exact resume after SIGKILL, and a run's
checkpoints resume alone or in a pack alike.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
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
from fgsf.rl.networks import Actor
from fgsf.rl.replay import Batch, ReplayBuffer
from fgsf.rl.sac import SAC, FisherRequest, Learner, SACConfig
from fgsf.rl.train import Trainer, compatible
from test_train_cli import assert_same_metrics, metrics_of


def _members(tmp_path, methods, **overrides):
    return [
        TrainConfig(**{**TINY, "out": str(tmp_path), "method": m, "seed": s, **overrides})
        for s, m in enumerate(methods)
    ]


def _batch(rng, n, obs_dim, act_dim):
    def t(*tail):
        return torch.as_tensor(rng.standard_normal((n, *tail)), dtype=torch.float32)

    return Batch(t(obs_dim), torch.tanh(t(act_dim)), t(), t(obs_dim), torch.zeros(n))


def _reference_update(
    actor: torch.nn.Module,
    critic: torch.nn.Module,
    target: torch.nn.Module,
    log_alpha: torch.Tensor,
    opts: list[torch.optim.Optimizer],
    batch: Batch,
    next_eps: torch.Tensor,
    eps: torch.Tensor,
    cfg: SACConfig,
) -> tuple[float, float]:
    """SAC's update written directly, on nn.Modules with torch.optim.Adam (Haarnoja et al.
    2018b's losses); the update's noise given."""
    actor_opt, critic_opt, alpha_opt = opts
    with torch.no_grad():
        next_action, next_logp, *_ = Actor.sample_from(*actor(batch.next_obs), next_eps)
        tq1, tq2 = target(batch.next_obs, next_action)
        soft = torch.min(tq1, tq2) - log_alpha.exp() * next_logp
        y = batch.reward + cfg.gamma * (1 - batch.terminated) * soft
    q1, q2 = critic(batch.obs, batch.action)
    critic_loss = 0.5 * ((q1 - y).square().mean() + (q2 - y).square().mean())
    critic_opt.zero_grad()
    critic_loss.backward()
    critic_opt.step()
    action, logp, *_ = Actor.sample_from(*actor(batch.obs), eps)
    qa1, qa2 = critic(batch.obs, action)
    actor_loss = (log_alpha.detach().exp() * logp - torch.min(qa1, qa2)).mean()
    actor_opt.zero_grad()
    actor_loss.backward()
    actor_opt.step()
    alpha_loss = -(log_alpha * (logp.detach() - 2.0)).mean()
    alpha_opt.zero_grad()
    alpha_loss.backward()
    alpha_opt.step()
    with torch.no_grad():
        for t, p in zip(target.parameters(), critic.parameters(), strict=True):
            t.lerp_(p, cfg.tau)
    return critic_loss.item(), actor_loss.item()


def test_the_update_is_sac_written_directly_with_torch_adam():
    """The batched update (twin critics on one critic axis, RowAdam) of a one-member learner
    equals SAC on plain modules and torch.optim.Adam, given the same noise, to float32
    rounding over 5 updates (tolerances: a few ulps of accumulated reduction order)."""
    cfg = SACConfig(hidden=(16, 16))
    torch.manual_seed(3)
    agent = SAC(5, 2, cfg, torch.device("cpu"))
    actor, critic = copy.deepcopy(agent.actor.module), copy.deepcopy(agent.critic.module)
    target = copy.deepcopy(agent.critic.target)
    log_alpha = torch.zeros(1, requires_grad=True)
    opts = [torch.optim.Adam(m.parameters(), lr=cfg.lr) for m in (actor, critic)]
    opts.append(torch.optim.Adam([log_alpha], lr=cfg.lr))
    rng = np.random.default_rng(0)
    for _ in range(5):
        batch = _batch(rng, 32, 5, 2)
        noise = torch.Generator().set_state(agent.noise.get_state())
        next_eps, eps = torch.randn(32, 2, generator=noise), torch.randn(32, 2, generator=noise)
        got = agent.update(batch, update_target=True)
        want = _reference_update(actor, critic, target, log_alpha, opts, batch, next_eps, eps, cfg)
        assert got.critic.loss == pytest.approx(want[0], rel=1e-5)
        assert got.actor.loss == pytest.approx(want[1], rel=1e-5, abs=1e-6)
    for mine, theirs in ((agent.actor.module, actor), (agent.critic.module, critic)):
        for p, q in zip(mine.parameters(), theirs.parameters(), strict=True):
            torch.testing.assert_close(p, q, rtol=0, atol=2e-6)
    assert agent.critic.target is not None
    for p, q in zip(agent.critic.target.parameters(), target.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=0, atol=2e-6)
    assert agent.alpha == pytest.approx(float(log_alpha.detach().exp()), rel=1e-6)


def test_a_members_update_is_bit_identical_in_any_learner():
    """Member seed 0's losses, Fisher tapes, KLs, weights, target and moments over 12 updates
    are the same bits alone, second of four, and first of two."""
    cfg = SACConfig(hidden=(16, 16))

    def train(seeds: list[int]) -> tuple[Learner, list[list]]:
        learner = Learner(len(seeds), 5, 2, cfg, torch.device("cpu"))
        for s in seeds:
            torch.manual_seed(s)
            learner.member(len(learner.members))
        results = []
        for i in range(12):
            ask = FisherRequest(i % 3 == 0, i % 4 == 0)
            batches = [_batch(np.random.default_rng([s, i]), 32, 5, 2) for s in seeds]
            results.append(
                learner.update(batches, [ask] * len(seeds), update_target=True, measure=i % 5 == 0)
            )
        return learner, results

    alone, alone_results = train([0])
    for seeds in ([3, 0, 7, 1], [0, 9]):
        other, results = train(seeds)
        k = seeds.index(0)
        for a, b in zip(alone_results, results, strict=True):
            for name in ("critic", "actor"):
                ua, ub = a[0].networks[name], b[k].networks[name]
                assert (ua.loss, ua.step_sq) == (ub.loss, ub.step_sq)
                assert ua.update_kl == ub.update_kl or math.isnan(ua.update_kl)
                for la, lb in zip(ua.layers or [], ub.layers or [], strict=True):
                    assert torch.equal(la.inputs, lb.inputs) and torch.equal(la.delta, lb.delta)
        for rows in ("actor", "critic"):
            ra, rb = getattr(alone, rows), getattr(other, rows)
            assert torch.equal(ra.params[0], rb.params[k])
            assert torch.equal(ra.adam.m[0], rb.adam.m[k])
        assert torch.equal(alone.critic.target[0], other.critic.target[k])


def test_a_member_starts_and_scrubs_as_the_single_run_of_its_seed(tmp_path):
    """Same initial weights; then one scrub through each one's own intervention, with the same
    Fisher, adds the same noise, bit for bit."""
    cfgs = _members(tmp_path / "ens", ["fgsf", "fgsf", "fgsf"])
    ensemble = Trainer(cfgs)
    alone = Trainer(dataclasses.replace(cfgs[1], out=str(tmp_path / "alone"))).runs[0]
    member = ensemble.runs[1]
    try:
        gen = torch.Generator().manual_seed(0)
        fishers = {
            name: torch.rand(net.flat.numel, generator=gen) ** 4
            for name, net in alone.agent.networks.items()
        }
        for name, net in alone.agent.networks.items():
            assert torch.equal(member.agent.networks[name].flat.params, net.flat.params), name
        due = cfgs[1].options["scrub_every"]
        with member.generators:
            member.intervention.after_update(member.agent, None, dict(fishers), due)
        alone.intervention.after_update(alone.agent, None, dict(fishers), due)
        for name, net in alone.agent.networks.items():
            changed = member.agent.networks[name].flat.params
            assert not torch.equal(changed, ensemble.runs[0].agent.networks[name].flat.params)
            assert torch.equal(changed, net.flat.params), name
    finally:
        ensemble.close()
        alone.close()


def _rows(trainer: Trainer, k: int) -> list[torch.Tensor]:
    sac = trainer.learner
    assert sac is not None and sac.critic.target is not None
    return [
        sac.actor.params.detach()[k],
        sac.critic.params.detach()[k],
        sac.critic.target[k],
        sac.log_alpha.detach()[k],
        sac.critic.adam.m[k],
        sac.actor.adam.v[k],
    ]


@pytest.mark.slow
def test_a_reset_or_a_divergence_in_one_member_leaves_the_others_bit_identical(tmp_path):
    plain = Trainer(_members(tmp_path / "plain", ["sac", "sac", "sac"]))
    plain.run()
    reset = Trainer(_members(tmp_path / "reset", ["sac", "reset", "sac"]))
    reset.run()
    assert reset.runs[1].state.resets == 1  # reset_every 500 of 900 steps
    diverging = Trainer(_members(tmp_path / "nan", ["sac", "sac", "sac"]))
    poisoned = diverging.runs[1]

    def poison(agent, result, fishers, update_index):
        if update_index == 50:
            agent.critic.layers[0].weight.data.view(-1)[7] = float("nan")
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
            assert_same_metrics(plain.runs[k].run_dir, other.runs[k].run_dir)
            assert (other.runs[k].run_dir / "summary.json").exists()


def _ensemble_flags(cfgs: list[TrainConfig]) -> list[str]:
    """``fgsf ensemble`` flags for members that differ in method and seed only."""
    flags = to_flags(cfgs[0])
    for name in ("--seed", "--method"):
        i = flags.index(name)
        del flags[i : i + 2]
    methods = sorted({c.method for c in cfgs}, key=[c.method for c in cfgs].index)
    return [*flags, "--methods", *methods, "--seeds", *sorted({str(c.seed) for c in cfgs})]


@pytest.mark.slow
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
    with pytest.raises(ValueError, match="prime_updates 0 vs 10"):  # priming is in lockstep
        compatible([base[0], dataclasses.replace(base[1], prime_updates=10)])
    result = run_cli("ensemble", "--members", str(tmp_path / "x.json"), "--seeds", "1")
    assert result.returncode == 2 and "give no other settings" in result.stderr


@pytest.mark.slow
def test_runs_trained_apart_resume_together_as_if_never_apart(tmp_path):
    """Since a run's numbers do not depend on its pack, a run trained alone resumes in a pack
    (and back) to the metrics of an uninterrupted single run; members of which only some hold
    checkpoints are still refused."""
    straight = _members(tmp_path / "straight", ["sac", "fgsf"], steps=600, checkpoint_every=300)
    for cfg in straight:
        assert run_cli("train", *to_flags(cfg)).returncode == 0
    cfgs = _members(tmp_path / "apart", ["sac", "fgsf"], steps=300, checkpoint_every=300)
    listing = tmp_path / "members.json"

    def members(steps: int) -> str:
        configs = [dataclasses.replace(c, steps=steps).to_dict() for c in cfgs]
        listing.write_text(json.dumps(configs))
        return str(listing)

    assert run_cli("train", *to_flags(cfgs[0])).returncode == 0
    mixed = run_cli("ensemble", "--members", members(300))
    assert mixed.returncode == 2 and "some members have no checkpoint" in mixed.stderr
    assert run_cli("train", *to_flags(cfgs[1])).returncode == 0
    together = run_cli("ensemble", "--members", members(600))
    assert together.returncode == 0, together.stderr
    for a, b in zip(straight, cfgs, strict=True):
        assert_same_metrics(a.run_dir(), b.run_dir())


@pytest.mark.slow
def test_a_runs_metrics_are_the_same_alone_and_in_any_pack(tmp_path):
    """fgsf/seed0, reset/seed1, shrink-perturb/seed4 and redo/seed5, alone, in packs of two
    beside other methods, and in a pack of eight in shuffled positions: every metrics.csv
    column but the wall-clock ones is the same, bit for bit."""
    # S&P every 200 and ReDo every 100 of a run's 600 updates, so that both act.
    acting = {"sp_every": 200, "redo_every": 100}

    def cfg(out: str, method: str, seed: int) -> TrainConfig:
        values = {**TINY, **acting, "out": str(tmp_path / out), "method": method, "seed": seed}
        return TrainConfig(**values)

    checked = (("fgsf", 0), ("reset", 1), ("shrink-perturb", 4), ("redo", 5))
    for method, seed in checked:
        Trainer(cfg("alone", method, seed), progress=False).run()
    partners = (("sac", 3), ("gaussian", 2), ("fgsf", 6), ("sac", 7))
    for (method, seed), partner in zip(checked, partners, strict=True):
        Trainer([cfg("two", *partner), cfg("two", method, seed)], progress=False).run()
    eight = [*checked, ("fgsf", 1), ("reset", 0), ("sac", 0), ("gaussian", 1)]
    random.Random(5).shuffle(eight)
    Trainer([cfg("eight", m, s) for m, s in eight], progress=False).run()
    for method, seed in checked:
        alone = cfg("alone", method, seed).run_dir()
        assert metrics_of(alone)["applied_critic"][-1] > 0, method
        for pack in ("two", "eight"):
            assert_same_metrics(alone, cfg(pack, method, seed).run_dir())


@pytest.mark.slow
def test_members_share_no_generator_with_the_global_one(tmp_path):
    """A member draws only from its own generators: drawing from torch's and the kernel's
    global ones in between changes nothing."""
    runs = []
    for name, disturb in (("a", False), ("b", True)):
        trainer = Trainer(_members(tmp_path / name, ["fgsf", "sac"], steps=600))
        if disturb:
            original = trainer.learner.update

            def update(*args, original=original, **kwargs):
                torch.randn(17)
                fgsf.manual_seed(123)
                return original(*args, **kwargs)

            trainer.learner.update = update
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
    from fgsf.study.spec import StudyRun

    def run(task="cartpole-balance", seed=0, **kw):
        cfg = TrainConfig(**{**TINY, "task": task, "seed": seed, "out": str(tmp_path), **kw})
        return StudyRun("default", cfg)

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
