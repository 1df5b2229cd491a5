"""Gymnasium tasks (``gym:ENV_ID``) behind the interface of :class:`~fgsf.rl.envs.DMCEnv`.

Any registered id with a bounded continuous ``Box`` action space: actions rescaled from
[-1, 1] to the space's bounds, observations flattened to float32 (a ``Dict`` of ``Box`` spaces
in the space's own key order, as ``gymnasium.spaces.flatten`` orders it). Seeded as Gymnasium
intends: ``reset(seed=...)`` once when made, then every reset from the env's own generator.
``terminated`` (a Hopper that falls) ends the episode without bootstrapping, ``truncated``
(the time limit) with it.

MuJoCo envs (those with ``set_state``) expose their physics (``qpos``, ``qvel``, ``act``), so
their episodes can be verified and restarted from a stored state, and their runs write the
portable resume state; on other envs a run resumes from its full checkpoints only.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

from fgsf.rl.step import EnvError, Step

__all__ = ["PREFIX", "GymEnv", "GymRandom", "check_task", "parse_kwargs"]

PREFIX = "gym:"
_WORDS = 624  # the suite's MT19937 record is 624 uint32 words; PCG64's state fits in 8


def parse_kwargs(text: str) -> dict[str, Any]:
    """``--task-kwargs``: a JSON object of the env's constructor keywords ('' for none)."""
    if not text:
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"--task-kwargs must be a JSON object, got {text!r} ({e})") from None
    if not isinstance(value, dict):
        raise ValueError(f"--task-kwargs must be a JSON object, got {text!r}")
    return value


def _make(task: str, kwargs: dict[str, Any]) -> Any:
    import gymnasium

    env_id = task.removeprefix(PREFIX)
    try:
        return gymnasium.make(env_id, **kwargs)
    except gymnasium.error.Error as e:
        raise ValueError(f"task {task!r}: {e}") from None
    except TypeError as e:  # a keyword the env's constructor does not take
        raise ValueError(f"task {task!r}: --task-kwargs {json.dumps(kwargs)}: {e}") from None


def _check_spaces(task: str, env: Any) -> None:
    from gymnasium import spaces

    act = env.action_space
    if not isinstance(act, spaces.Box):
        raise ValueError(
            f"task {task!r} has a {type(act).__name__} action space; SAC needs a continuous Box"
        )
    if not (np.isfinite(act.low).all() and np.isfinite(act.high).all()):
        raise ValueError(
            f"task {task!r} has an unbounded action space (low {act.low}, high {act.high}); "
            "SAC's squashed actions need finite bounds"
        )
    obs = env.observation_space
    leaves = list(obs.spaces.values()) if isinstance(obs, spaces.Dict) else [obs]
    if not all(isinstance(s, spaces.Box) for s in leaves):
        raise ValueError(
            f"task {task!r} has a {obs} observation space; only a Box, or a Dict of Boxes "
            "(flattened in its key order), is taken"
        )


def check_task(task: str, kwargs: dict[str, Any]) -> str | None:
    """What is wrong with ``task`` for SAC (unknown, its spaces), or None."""
    try:
        env = _make(task, kwargs)
    except ValueError as e:
        return str(e)
    try:
        _check_spaces(task, env)
    except ValueError as e:
        return str(e)
    finally:
        env.close()
    return None


class GymRandom:
    """The env's generator (PCG64) with the interface of the suite's ``RandomState``, in its
    record layout (``("PCG64", 624 uint32 words, pos, has_gauss, cached)``: the state and
    increment in the first eight words, ``has_uint32`` as pos, ``uinteger`` as cached), so that
    episodes and portable chunks keep it as they keep the suite's."""

    def __init__(self, env: Any) -> None:
        self._env = env.unwrapped

    def seed(self, seed: int) -> None:
        from gymnasium.utils import seeding

        self._env.np_random, _ = seeding.np_random(seed)

    def get_state(self) -> tuple[str, np.ndarray, int, int, float]:
        state = self._env.np_random.bit_generator.state
        if state["bit_generator"] != "PCG64":
            raise ValueError(f"the env's generator is {state['bit_generator']}, not PCG64")
        words = np.zeros(_WORDS, dtype=np.uint32)
        for i, big in enumerate((state["state"]["state"], state["state"]["inc"])):
            for j in range(4):
                words[4 * i + j] = (big >> (32 * j)) & 0xFFFFFFFF
        return "PCG64", words, int(state["has_uint32"]), 0, float(state["uinteger"])

    def set_state(self, state: tuple[Any, ...]) -> None:
        _, words, pos, _, cached = state
        w = [int(x) for x in np.asarray(words, dtype=np.uint32)[:8]]
        big = [sum(w[4 * i + j] << (32 * j) for j in range(4)) for i in range(2)]
        generator = np.random.Generator(np.random.PCG64())
        generator.bit_generator.state = {
            "bit_generator": "PCG64",
            "state": {"state": big[0], "inc": big[1]},
            "has_uint32": int(pos),
            "uinteger": int(cached),
        }
        self._env.np_random = generator


class GymEnv:
    """One Gymnasium task, seeded; ``reset``/``step`` in flat float32 arrays, as
    :class:`~fgsf.rl.envs.DMCEnv`.

    Args:
        task: ``gym:ENV_ID``, a registered id.
        seed: passed to the first ``reset``; later resets draw from the env's generator.
        kwargs: the env's constructor keywords (``--task-kwargs``).
    """

    def __init__(self, task: str, seed: int, kwargs: dict[str, Any] | None = None) -> None:
        from gymnasium import spaces

        self.task = task
        self._env = _make(task, kwargs or {})
        _check_spaces(task, self._env)
        self._obs_space = self._env.observation_space
        act = self._env.action_space
        self._low, self._high = act.low.astype(np.float64), act.high.astype(np.float64)
        self._act_dtype = act.dtype
        self.act_dim = int(np.prod(act.shape))
        self.obs_dim = int(spaces.flatdim(self._obs_space))
        limit = self._env.spec.max_episode_steps if self._env.spec is not None else None
        self.episode_length = int(limit) if limit else 1000  # a cost estimate's, without one
        self.random = GymRandom(self._env)
        self._env.reset(seed=seed)
        raw = self._env.unwrapped
        self.settable = hasattr(raw, "set_state") and hasattr(raw, "data")

    def _flat(self, observation: Any) -> np.ndarray:
        from gymnasium import spaces

        obs = np.asarray(spaces.flatten(self._obs_space, observation), dtype=np.float32)
        if not np.isfinite(obs).all():
            raise EnvError(f"task {self.task!r} returned a non-finite observation: {obs}")
        return obs

    def reset(self) -> np.ndarray:
        obs, _ = self._env.reset()
        return self._flat(obs)

    def physics_state(self) -> np.ndarray:
        """MuJoCo's ``qpos``, ``qvel`` and ``act``, float64, a copy; empty on other envs."""
        if not self.settable:
            return np.zeros(0)
        data = self._env.unwrapped.data
        return np.concatenate([data.qpos, data.qvel, data.act]).astype(np.float64)

    def restart_from(self, physics: np.ndarray) -> np.ndarray:
        """Sets the physics of the episode just reset to ``physics`` and returns its
        observation (MuJoCo envs only)."""
        if not self.settable:
            raise ValueError(f"task {self.task!r} cannot be set to a stored state (no MuJoCo)")
        raw = self._env.unwrapped
        nq, nv = raw.model.nq, raw.model.nv
        raw.data.act[:] = physics[nq + nv :]
        raw.set_state(physics[:nq], physics[nq : nq + nv])
        return self._flat(raw._get_obs())

    def step(self, action: np.ndarray) -> Step:
        """Takes an action in [-1, 1]^act_dim (clipped there, then scaled to the bounds)."""
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        scaled = self._low + (a + 1.0) * 0.5 * (self._high - self._low)
        obs, reward, terminated, truncated, _ = self._env.step(scaled.astype(self._act_dtype))
        reward = float(reward)
        if not math.isfinite(reward):
            raise EnvError(f"task {self.task!r} returned a non-finite reward: {reward}")
        return Step(self._flat(obs), reward, bool(terminated), bool(truncated and not terminated))
