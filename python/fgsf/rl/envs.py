"""DeepMind Control Suite tasks as flat float32 observations and actions in [-1, 1], and
:func:`make_env`, which also makes Gymnasium's (``gym:ENV_ID``, :mod:`fgsf.rl.gym_env`).

Real MuJoCo physics, no display. Suite episodes end by their time limit (1000 control steps),
which is a truncation, not a termination: the last transition still bootstraps.
"""

from __future__ import annotations

import functools
import hashlib
import os
import typing
from collections.abc import Callable
from typing import Any

import numpy as np

from fgsf.rl.step import EnvError, Step

if typing.TYPE_CHECKING:
    from fgsf.rl.gym_env import GymEnv

# Training never renders. Without this dm-control probes GLFW (a warning without a display) and
# EGL, whose library crashed the process here as soon as torch loaded triton (Adam's first use).
os.environ.setdefault("MUJOCO_GL", "disable")

__all__ = [
    "MARK_EVERY",
    "DMCEnv",
    "Env",
    "EnvError",
    "Episode",
    "Step",
    "evaluate",
    "make_env",
    "task_names",
]


@functools.lru_cache(maxsize=1)
def task_names() -> tuple[str, ...]:
    """Every suite task, as ``domain-task`` (e.g. ``cheetah-run``, ``swimmer-swimmer6``)."""
    from dm_control import suite

    return tuple(f"{domain}-{task}" for domain, task in suite.ALL_TASKS)


class DMCEnv:
    """One suite task, seeded; ``reset``/``step`` in flat float32 arrays.

    Args:
        task: ``domain-task`` name (see :func:`task_names`).
        seed: seeds the task's own random state (initial states, targets).
    """

    settable = True  # its physics can be set to a stored state (restart_from)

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

    def physics_state(self) -> np.ndarray:
        """MuJoCo's state (positions, velocities, actuator activations), float64, a copy."""
        return np.asarray(self._env.physics.get_state(), dtype=np.float64).copy()

    def restart_from(self, physics: np.ndarray) -> np.ndarray:
        """Sets the physics of the episode just reset to ``physics`` and returns its
        observation: a start recreated from its state, not from the task's random draws."""
        env = self._env
        env.physics.set_state(np.asarray(physics, dtype=np.float64))
        env.physics.forward()
        return self._flat(env.task.get_observation(env.physics))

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


Env = typing.Union[DMCEnv, "GymEnv"]


def make_env(task: str, seed: int, task_kwargs: str = "") -> Env:
    """The environment of ``task``: a suite task (``domain-task``), or a Gymnasium one
    (``gym:ENV_ID``, made with the JSON keywords ``task_kwargs``)."""
    from fgsf.rl import gym_env

    if task.startswith(gym_env.PREFIX):
        return gym_env.GymEnv(task, seed, gym_env.parse_kwargs(task_kwargs))
    if task_kwargs:
        raise ValueError(f"--task-kwargs is for gym: tasks, not the suite's {task!r}")
    return DMCEnv(task, seed)


def evaluate(
    env: Env, act: Callable[[np.ndarray], np.ndarray], *, episodes: int, seed: int, index: int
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


MARK_EVERY = 100  # an episode keeps its physics state every this many steps (Episode.marks)


def _chain(digest: bytes, values: np.ndarray | np.generic) -> bytes:
    """The next link of a running digest: SHA-256 of the last one and ``values``' bytes."""
    return hashlib.sha256(digest + values.tobytes()).digest()


class Episode:
    """The episode in progress on ``env``, kept so that a checkpoint can recreate it exactly
    and a rebuild can verify it: the task's random state at its reset, the physics state the
    reset produced, the actions taken since, running digests of every step's physics state
    (float64), observation (float32) and reward (float64), and the physics state every
    :data:`MARK_EVERY` steps (to say where and by how much two simulations part).

    Restoring resets from the saved random state and replays the actions. On the machine that
    wrote it that recreates the physics bit for bit; elsewhere the reset may come out other
    (the task normalises its random start through a BLAS call whose kernel is chosen at run
    time), so the saved start physics is set instead (:meth:`replay`).
    """

    DIGESTS = ("physics", "obs", "reward")

    def __init__(self, env: Env) -> None:
        self.env = env
        self.start()

    def start(self) -> None:
        self.start_state: Any = self.env.random.get_state()
        self.actions: list[np.ndarray] = []
        self.obs = self.env.reset()
        self.start_physics = self.env.physics_state()
        self.digests = dict.fromkeys(self.DIGESTS, bytes(32))
        self.marks: list[np.ndarray] = []

    def step(self, action: np.ndarray) -> Step:
        result = self.env.step(action)
        self.actions.append(action)
        self.obs = result.obs
        physics = self.env.physics_state()
        d = self.digests
        d["physics"] = _chain(d["physics"], physics)
        d["obs"] = _chain(d["obs"], result.obs)
        d["reward"] = _chain(d["reward"], np.float64(result.reward))
        if len(self.actions) % MARK_EVERY == 0:
            self.marks.append(physics)
        return result

    def replay(
        self,
        start_state: Any,
        start_physics: np.ndarray,
        actions: np.ndarray,
        on_step: Callable[[np.ndarray, np.ndarray, Step], None] | None = None,
    ) -> bool:
        """Recreates an episode from its reset's random state, its start physics and its
        actions, calling ``on_step(obs, action, result)`` for each step; returns whether the
        reset here came out other than ``start_physics`` (which was then set instead)."""
        self.env.random.set_state(start_state)
        self.start()
        moved = not np.array_equal(self.start_physics, start_physics)
        if moved:
            self.obs = self.env.restart_from(start_physics)
            self.start_physics = self.env.physics_state()
        for action in actions:
            obs = self.obs
            result = self.step(action)
            if on_step is not None:
                on_step(obs, action, result)
        return moved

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
            "episode_start_physics": torch.from_numpy(self.start_physics.copy()),
            "episode_digests": {
                k: torch.frombuffer(bytearray(v), dtype=torch.uint8)
                for k, v in self.digests.items()
            },
            "episode_marks": torch.from_numpy(
                np.array(self.marks, dtype=np.float64).reshape(
                    len(self.marks), self.start_physics.size
                )
            ),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Recreates the saved episode; ``ValueError`` when replaying it does not reproduce
        the saved physics (or, without a saved physics digest, the saved observation)."""
        d = state["episode_start_state"]
        start_state = (
            d["name"],
            d["keys"].numpy().astype(np.uint32),
            d["pos"],
            d["has_gauss"],
            d["cached"],
        )
        self.replay(
            start_state, state["episode_start_physics"].numpy(), state["episode_actions"].numpy()
        )
        saved = bytes(state["episode_digests"]["physics"].numpy())
        if self.digests["physics"] != saved:
            raise ValueError(
                f"replaying the episode in progress ({len(self.actions)} steps) did not "
                "reproduce the saved physics (another MuJoCo build?)"
            )
