"""Gymnasium tasks (``--task gym:ENV_ID``): real MuJoCo envs from Gymnasium's registry, and
small envs registered here for what no registered env does (NaN observations, unbounded or
Dict spaces). Terminations do not bootstrap, truncations do; a run is reproducible, resumes
from its portable state alone as if never stopped, and an ensemble's members are the single
runs of their seeds; bad input is refused by name before anything is written."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium import spaces

from conftest import TINY, run_cli
from fgsf.rl import checkpoint, layout, portable
from fgsf.rl.config import TrainConfig
from fgsf.rl.envs import Episode, make_env
from fgsf.rl.replay import Batch, ReplayBuffer
from fgsf.rl.sac import td_target
from fgsf.rl.train import Trainer
from test_portable import carry, same, train_to
from test_train_cli import assert_same_metrics

HOPPER = "gym:Hopper-v5"  # falls within tens of random steps: terminations throughout


class _Toy(gymnasium.Env):
    """Three numbers and a two-dimensional action; NaN from step ``nan_at`` on, if given."""

    def __init__(self, nan_at: int | None = None, dict_obs: bool = False, unbounded=False):
        box = spaces.Box(-np.inf, np.inf, (3,), np.float32)
        self.observation_space = (
            spaces.Dict({"b": spaces.Box(-1, 1, (2,), np.float32), "a": box}) if dict_obs else box
        )
        bound = np.inf if unbounded else 1.0
        self.action_space = spaces.Box(-bound, bound, (2,), np.float32)
        self.nan_at, self.t = nan_at, 0

    def _obs(self):
        x = np.full(3, np.nan if self.nan_at and self.t >= self.nan_at else float(self.t))
        if isinstance(self.observation_space, spaces.Dict):
            return {"b": np.array([-0.5, 0.5], np.float32), "a": x.astype(np.float32)}
        return x.astype(np.float32)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        return self._obs(), float(np.sum(action)), False, False, {}


for name, kwargs in {
    "NaN": {"nan_at": 3},
    "Dict": {"dict_obs": True},
    "Unbounded": {"unbounded": True},
}.items():
    gymnasium.register(f"fgsftest/{name}-v0", entry_point=_Toy, kwargs=kwargs, max_episode_steps=50)


def test_a_terminal_transition_does_not_bootstrap_and_a_truncation_does():
    """Hopper falls (terminated); HalfCheetah under a 5-step limit is cut (truncated). In the
    buffer the first has ``terminated`` 1 and its TD target is the reward alone, the second 0
    and its target bootstraps."""
    hopper, cheetah = (
        make_env(HOPPER, 0),
        make_env("gym:HalfCheetah-v5", 0, '{"max_episode_steps": 5}'),
    )
    ends = {}
    rng = np.random.default_rng(0)
    for env, kind in ((hopper, "terminated"), (cheetah, "truncated")):
        buffer = ReplayBuffer(1000, env.obs_dim, env.act_dim)
        obs = env.reset()
        for _ in range(1000):
            action = rng.uniform(-1, 1, env.act_dim).astype(np.float32)
            step = env.step(action)
            buffer.add(obs, action, step.reward, step.obs, step.terminated)
            if step.terminated or step.truncated:
                break
            obs = step.obs
        assert (step.terminated, step.truncated) == (kind == "terminated", kind == "truncated")
        ends[kind] = (buffer.state_dict(), buffer.size - 1)
    assert ends["truncated"][1] == 4  # the limit's fifth step
    for kind, (data, t) in ends.items():
        batch = Batch(
            *(data[k][t : t + 1] for k in ("obs", "action", "reward", "next_obs", "terminated"))
        )
        q = torch.tensor([7.0])
        target = td_target(batch, q, q, torch.tensor(0.0), torch.tensor([0.0]), gamma=0.99)
        expected = data["reward"][t] + (0.0 if kind == "terminated" else 0.99 * 7.0)
        assert data["terminated"][t].item() == (kind == "terminated")
        assert target.item() == pytest.approx(float(expected), rel=1e-6)


def test_actions_are_rescaled_observations_flattened_in_the_spaces_order_and_seeded_once():
    env = make_env("gym:InvertedPendulum-v5", 3)  # actions in [-3, 3]
    assert (env.act_dim, env.obs_dim, env.episode_length) == (1, 4, 1000)
    raw = env._env
    seen = []
    original = raw.step
    raw.step = lambda a: seen.append(a) or original(a)
    env.reset()
    env.step(np.array([1.0], np.float32))
    env.step(np.array([-0.5], np.float32))
    assert [float(a[0]) for a in seen] == [3.0, -1.5]
    d = make_env("gym:test_gym:fgsftest/Dict-v0", 0)  # Gymnasium's module:ENV_ID form
    # Gymnasium's Dict orders its keys (a, then b), and flatten follows that order.
    assert d.reset().tolist() == [0.0, 0.0, 0.0, -0.5, 0.5] and d.obs_dim == 5
    # Seeded once when made; every later reset draws on from the env's generator.
    a, b = make_env(HOPPER, 5), make_env(HOPPER, 5)
    first = [a.reset(), a.reset()]
    assert np.array_equal(first[0], b.reset()) and np.array_equal(first[1], b.reset())
    assert not np.array_equal(first[0], first[1])


def test_the_envs_generator_goes_through_an_episodes_record_and_back():
    """The reset's random state, kept as an episode keeps the suite's, recreates the episode."""
    env = make_env(HOPPER, 1)
    episode = Episode(env)
    for _ in range(5):
        episode.step(np.full(3, 0.3, np.float32))
    state = episode.state_dict()
    twin = Episode(make_env(HOPPER, 2))
    twin.load_state_dict(state)
    assert np.array_equal(twin.obs, episode.obs) and twin.digests == episode.digests
    assert np.array_equal(twin.env.reset(), env.reset())  # the generator is where it was


@pytest.mark.parametrize(
    ("task", "kwargs", "message"),
    [
        ("gym:NoSuchEnv-v0", "", "NoSuchEnv"),
        ("gym:CartPole-v1", "", "Discrete action space"),
        ("gym:fgsftest/Unbounded-v0", "", "unbounded action space"),
        ("gym:HalfCheetah-v5", '{"no_such_keyword": 1}', "no_such_keyword"),
        ("gym:HalfCheetah-v5", "[1]", "must be a JSON object"),
        ("cheetah-run", '{"x": 1}', "for gym: tasks"),
    ],
)
def test_bad_input_is_refused_by_name_before_anything_is_written(tmp_path, task, kwargs, message):
    cfg = TrainConfig(**{**TINY, "task": task, "task_kwargs": kwargs, "out": str(tmp_path)})
    with pytest.raises(ValueError, match=message):
        cfg.validate()
    with pytest.raises(ValueError, match=message):
        Trainer([cfg])
    assert list(tmp_path.iterdir()) == []


def test_an_env_that_returns_nan_stops_its_run_by_name_and_the_run_keeps_whole_files(tmp_path):
    cfg = TrainConfig(**{**TINY, "task": "gym:fgsftest/NaN-v0", "out": str(tmp_path)})
    trainer = Trainer([cfg])
    trainer.run()
    (error,) = trainer.diverged.values()
    assert "step 3" in error and "'gym:fgsftest/NaN-v0' returned a non-finite observation" in error
    run = cfg.run_dir()
    assert run.name == "seed0" and run.parent.parent.name == "gym:fgsftest+NaN-v0"
    assert TrainConfig.from_json((run / layout.CONFIG).read_text()).task == cfg.task
    assert not (run / layout.SUMMARY).exists()


@pytest.mark.slow
def test_a_gym_run_is_reproducible_and_resumes_from_its_portable_state_alone(tmp_path, monkeypatch):
    """Hopper under FGSF: a run stopped at 1,300 and resumed from its portable state, its
    checkpoints gone, is the run that never stopped; its config and provenance name the task
    and Gymnasium's version."""
    monkeypatch.setattr(portable, "CHUNK_STEPS", 500)
    base = {**TINY, "task": HOPPER, "method": "fgsf", "steps": 2_000, "checkpoint_every": 1_300}
    straight = TrainConfig(**{**base, "out": str(tmp_path / "straight")})
    Trainer([straight]).run()
    cfg = TrainConfig(**{**base, "out": str(tmp_path / "stopped")})
    (replay,) = train_to([cfg], 1_300)
    carry(cfg.run_dir())
    payload, rebuilt = portable.load(cfg.run_dir(), cfg.buffer_size, cfg.task, cfg.seed)
    assert same(payload["replay"], replay) and rebuilt.episodes > 10  # many falls
    resumed = run_cli("train", "--resume", str(cfg.run_dir()), "--no-progress")
    assert resumed.returncode == 0, resumed.stderr
    assert_same_metrics(straight.run_dir(), cfg.run_dir())
    assert same(
        checkpoint.load(straight.run_dir())["agent"], checkpoint.load(cfg.run_dir())["agent"]
    )
    entries = json.loads((cfg.run_dir() / layout.PROVENANCE).read_text())
    assert all(e["gymnasium"] == gymnasium.__version__ for e in entries)


@pytest.mark.slow
def test_an_ensembles_members_are_the_single_runs_of_their_seeds_on_a_gym_task(tmp_path):
    base = {**TINY, "task": HOPPER, "steps": 600}
    alone = [TrainConfig(**{**base, "seed": s, "out": str(tmp_path / "alone")}) for s in (0, 1)]
    for cfg in alone:
        Trainer([cfg]).run()
    members = [TrainConfig(**{**base, "seed": s, "out": str(tmp_path / "pack")}) for s in (0, 1)]
    Trainer(members).run()
    for a, b in zip(alone, members, strict=True):
        assert_same_metrics(a.run_dir(), b.run_dir())


@pytest.mark.slow
def test_a_study_of_a_namespaced_gym_task_runs_reports_and_plots(tmp_path):
    """A Gymnasium id with a namespace and module (``test_gym:fgsftest/Dict-v0``) through
    ``fgsf study``, ``report`` and ``plot``: its runs in one folder each, its return not
    normalised (no maximum), its plasticity figure named by the folder."""
    spec = tmp_path / "gym.toml"
    spec.write_text(
        'name = "gym"\nmethods = ["sac", "fgsf"]\ntasks = ["gym:test_gym:fgsftest/Dict-v0"]\n'
        "seeds = 1\nsteps = 600\n[overrides]\nlearning_starts = 300\neval_every = 300\n"
        "eval_episodes = 1\nlog_every = 150\ncheckpoint_every = 300\nhidden = [16, 16]\n"
        "batch_size = 16\nprobe_size = 32\ntensorboard = false\n"
    )
    out = tmp_path / "out"
    tests = str(Path(__file__).parent)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([tests, os.environ.get("PYTHONPATH", "")])}
    for args in (["study", str(spec), "--out", str(out), "--no-progress"], ["report", str(out)],
                 ["plot", str(out)]):  # fmt: skip
        done = subprocess.run(
            [sys.executable, "-m", "fgsf.cli", *args], capture_output=True, text=True, env=env
        )
        assert done.returncode == 0, done.stderr
    folder = out / "runs" / "default" / "gym:test_gym:fgsftest+Dict-v0"
    assert sorted(p.name for p in folder.iterdir()) == ["fgsf", "sac"]
    report = (out / "report.md").read_text()
    assert "A Gymnasium task has no maximum" in report
    assert "| gym:test_gym:fgsftest/Dict-v0 | sac | 1 |" in report
    assert (out / "figures" / "plasticity_gym:test_gym:fgsftest+Dict-v0.png").exists()
