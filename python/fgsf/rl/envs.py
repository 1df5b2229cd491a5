"""DeepMind Control Suite tasks as flat float32 observations and actions in [-1, 1].

Real MuJoCo physics, no display. Suite episodes end by their time limit (1000 control steps),
which is a truncation, not a termination: the last transition still bootstraps.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

# Training never renders. Without this dm-control probes GLFW (a warning without a display) and
# EGL, whose library crashed the process here as soon as torch loaded triton (Adam's first use).
os.environ.setdefault("MUJOCO_GL", "disable")

__all__ = ["DMCEnv", "Episode", "Step", "evaluate", "task_names"]


@functools.lru_cache(maxsize=1)
def task_names() -> tuple[str, ...]:
    """Every suite task, as ``domain-task`` (e.g. ``cheetah-run``, ``swimmer-swimmer6``)."""
    from dm_control import suite

    return tuple(f"{domain}-{task}" for domain, task in suite.ALL_TASKS)


class Step(NamedTuple):
    obs: np.ndarray
    reward: float
    terminated: bool  # the task ended: no bootstrapping (never in the suite's own tasks)
    truncated: bool  # the time limit ended the episode: bootstrap as usual


class DMCEnv:
    """One suite task, seeded; ``reset``/``step`` in flat float32 arrays.

    Args:
        task: ``domain-task`` name (see :func:`task_names`).
        seed: seeds the task's own random state (initial states, targets).
    """

    def __init__(self, task: str, seed: int) -> None:
        if task not in task_names():
            raise ValueError(f"unknown task {task!r}; valid tasks: {', '.join(task_names())}")
        from dm_control import suite

        domain, name = task.split("-", 1)
        self.task = task
        self._env = suite.load(domain, name, task_kwargs={"random": seed})
        spec = self._env.action_spec()
        self._low, self._high = spec.minimum.astype(np.float64), spec.maximum.astype(np.float64)
        self.act_dim = int(spec.shape[0])
        self.obs_dim = int(
            sum(int(np.prod(s.shape)) for s in self._env.observation_spec().values())
        )
        self.episode_length = int(round(self._env._step_limit))

    @staticmethod
    def _flat(observation: dict) -> np.ndarray:
        return np.concatenate(
            [np.asarray(v, dtype=np.float32).ravel() for v in observation.values()]
        )

    @property
    def random(self) -> np.random.RandomState:
        """The task's random state (what ``reset`` draws initial states and targets from)."""
        return self._env.task.random

    def reset(self) -> np.ndarray:
        return self._flat(self._env.reset().observation)

    def step(self, action: np.ndarray) -> Step:
        """Takes an action in [-1, 1]^act_dim (clipped there, then scaled to the actuators)."""
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        ts = self._env.step(self._low + (a + 1.0) * 0.5 * (self._high - self._low))
        last = ts.last()
        terminated = bool(last and ts.discount == 0.0)
        return Step(
            self._flat(ts.observation),
            float(ts.reward or 0.0),
            terminated,
            bool(last and not terminated),
        )


def evaluate(
    env: DMCEnv, act: Callable[[np.ndarray], np.ndarray], *, episodes: int, seed: int, index: int
) -> float:
    """The mean return of ``episodes`` episodes of the policy ``act`` in ``env``, reseeded for
    evaluation ``index`` of the run of ``seed``: a fresh, fixed random state per evaluation,
    so there is nothing to checkpoint and training's streams are untouched."""
    env.random.seed(seed * 100_003 + index)
    returns = []
    for _ in range(episodes):
        obs, total, done = env.reset(), 0.0, False
        while not done:
            r = env.step(act(obs))
            obs, total, done = r.obs, total + r.reward, r.terminated or r.truncated
        returns.append(total)
    return float(np.mean(returns))


class Episode:
    """The episode in progress on ``env``, kept so that a checkpoint can recreate it exactly:
    the task's random state at its reset and the actions taken since. Restoring resets from
    that state and replays the actions, which recreates the physics."""

    def __init__(self, env: DMCEnv) -> None:
        self.env = env
        self.start()

    def start(self) -> None:
        self.start_state: Any = self.env.random.get_state()
        self.actions: list[np.ndarray] = []
        self.obs = self.env.reset()

    def step(self, action: np.ndarray) -> Step:
        result = self.env.step(action)
        self.actions.append(action)
        self.obs = result.obs
        return result

    def state_dict(self) -> dict[str, Any]:
        import torch

        name, keys, pos, has_gauss, cached = self.start_state
        return {
            "obs": torch.from_numpy(self.obs.copy()),
            "episode_actions": torch.from_numpy(
                np.array(self.actions, dtype=np.float32).reshape(-1, self.env.act_dim)
            ),
            "episode_start_state": {
                "name": name,
                "keys": torch.from_numpy(keys.astype(np.int64)),
                "pos": int(pos),
                "has_gauss": int(has_gauss),
                "cached": float(cached),
            },
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Recreates the saved episode; ``ValueError`` when replaying it does not reproduce
        the saved observation."""
        d = state["episode_start_state"]
        self.env.random.set_state(
            (d["name"], d["keys"].numpy().astype(np.uint32), d["pos"], d["has_gauss"], d["cached"])
        )
        self.start()
        for action in state["episode_actions"].numpy():
            self.step(action)
        if not np.array_equal(self.obs, state["obs"].numpy()):
            raise ValueError(
                "replaying the episode in progress did not reproduce the saved "
                "observation (different MuJoCo build?)"
            )
