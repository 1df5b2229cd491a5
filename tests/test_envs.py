"""The dm-control wrapper on real MuJoCo tasks."""

from __future__ import annotations

import numpy as np
import pytest

from fgsf.rl.envs import DMCEnv, task_names


def test_task_names_cover_the_thesis_domains():
    names = task_names()
    for task in (
        "cheetah-run",
        "walker-walk",
        "quadruped-run",
        "humanoid-run",
        "hopper-hop",
        "finger-spin",
        "reacher-hard",
        "pendulum-swingup",
        "acrobot-swingup",
        "swimmer-swimmer6",
        "fish-swim",
        "cartpole-balance",
    ):
        assert task in names


def test_unknown_task_lists_the_valid_ones():
    with pytest.raises(ValueError, match=r"unknown task 'cheetah-fly'.*cheetah-run.*walker-walk"):
        DMCEnv("cheetah-fly", 0)


@pytest.mark.parametrize(
    "task,obs_dim,act_dim",
    [("cheetah-run", 17, 6), ("reacher-hard", 6, 2), ("quadruped-run", 78, 12)],
)
def test_flat_observations_and_actions(task, obs_dim, act_dim):
    env = DMCEnv(task, 0)
    assert (env.obs_dim, env.act_dim) == (obs_dim, act_dim)
    obs = env.reset()
    assert obs.dtype == np.float32 and obs.shape == (obs_dim,)
    step = env.step(np.full(act_dim, 5.0))  # out of range: clipped to 1
    assert step.obs.shape == (obs_dim,) and np.isfinite(step.reward)


def test_episode_ends_by_time_limit_and_bootstraps():
    env = DMCEnv("pendulum-swingup", 0)
    env.reset()
    for t in range(1, 1001):
        step = env.step(np.zeros(1))
        assert not step.terminated
        assert step.truncated == (t == 1000)
    assert env.episode_length == 1000


def test_seeded_and_replayable():
    a, b = DMCEnv("reacher-hard", 3), DMCEnv("reacher-hard", 3)
    assert np.array_equal(a.reset(), b.reset())
    state = a.random.get_state()
    first = a.reset()
    a.random.set_state(state)
    assert np.array_equal(a.reset(), first)
    actions = np.random.default_rng(0).uniform(-1, 1, (50, 2))
    c, d = DMCEnv("reacher-hard", 4), DMCEnv("reacher-hard", 4)
    c.reset(), d.reset()
    assert all(np.array_equal(c.step(x).obs, d.step(x).obs) for x in actions)
