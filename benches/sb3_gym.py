"""A task as fgsf sees it (a dm-control task, or a ``gym:`` one with its actions in [-1, 1]) as a
gymnasium environment, and Stable-Baselines3's SAC set up as fgsf's (for the benchmarks that
compare the two; needs ``pip install ".[bench]"``)."""

from __future__ import annotations

import numpy as np

from fgsf.rl.envs import make_env


def make_sb3_sac(task: str, seed: int, learning_starts: int):  # type: ignore[no-untyped-def]
    """SB3's SAC on ``task`` with fgsf's defaults (``TrainConfig``'s): hidden (256, 256),
    batch 256, lr 3e-4, γ 0.99, τ 0.005, a buffer of 10^6, one update per step, automatic
    temperature (target entropy −|A|)."""
    from fgsf.rl.config import TrainConfig

    cfg = TrainConfig()
    import gymnasium as gym
    from stable_baselines3 import SAC

    class DMCGym(gym.Env):
        def __init__(self) -> None:
            self.env = make_env(task, seed)
            self.observation_space = gym.spaces.Box(
                -np.inf, np.inf, (self.env.obs_dim,), np.float32
            )
            self.action_space = gym.spaces.Box(-1.0, 1.0, (self.env.act_dim,), np.float32)

        def reset(self, *, seed=None, options=None):  # type: ignore[no-untyped-def]
            return self.env.reset(), {}

        def step(self, action):  # type: ignore[no-untyped-def]
            s = self.env.step(action)
            return s.obs, s.reward, s.terminated, s.truncated, {}

    return SAC(
        "MlpPolicy",
        DMCGym(),
        learning_rate=cfg.lr,
        buffer_size=cfg.buffer_size,
        learning_starts=learning_starts,
        batch_size=cfg.batch_size,
        tau=cfg.tau,
        gamma=cfg.gamma,
        train_freq=1,
        gradient_steps=1,
        policy_kwargs={"net_arch": list(cfg.hidden)},
        seed=seed,
        device="cpu",
        verbose=0,
    )
