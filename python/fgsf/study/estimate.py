"""What a study will cost, measured on this machine before it runs (``fgsf study --dry-run``).

For every distinct (task, network, batch, threads) the real parts are timed for a moment:
200 environment steps, 50 policy actions and 5 SAC updates. A run's time is then

    steps · (t_env + t_act) + (updates + priming updates) · t_update
        + evaluations · episodes · T · (t_env + t_act)

with T the task's episode length (a run stopped at the priming step counts all its priming
updates as left). FGSF's Fisher passes and the diagnostics add a few percent on top
(benches/README.md). Memory is the replay buffer's filled part (numpy touches its pages only
as it fills) plus the process's own footprint (PyTorch, MuJoCo, networks), measured at about
0.75 GB here.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from fgsf.rl.config import TrainConfig
from fgsf.study.spec import Run

__all__ = ["Cost", "estimate"]

PROCESS_BYTES = 750 * 2**20  # maxrss of a hidden-256 walker run less its buffer, measured here


@dataclass(frozen=True)
class Cost:
    seconds: float
    bytes: int


@dataclass(frozen=True)
class _Unit:
    env: float
    act: float
    update: float
    episode_length: int
    transition_bytes: int


def _measure(cfg: TrainConfig) -> _Unit:
    import torch

    from fgsf.rl.envs import DMCEnv
    from fgsf.rl.replay import ReplayBuffer
    from fgsf.rl.sac import SAC

    torch.set_num_threads(cfg.torch_threads)
    rng = np.random.default_rng(0)
    env = DMCEnv(cfg.task, 0)
    buffer = ReplayBuffer(max(2 * cfg.batch_size, 200), env.obs_dim, env.act_dim)
    obs = env.reset()
    t0 = time.perf_counter()
    for _ in range(200):
        action = rng.uniform(-1, 1, env.act_dim).astype(np.float32)
        step = env.step(action)
        buffer.add(obs, action, step.reward, step.obs, step.terminated)
        obs = env.reset() if step.truncated or step.terminated else step.obs
    t_env = (time.perf_counter() - t0) / 200
    agent = SAC(env.obs_dim, env.act_dim, cfg.agent_config(), torch.device("cpu"))
    t0 = time.perf_counter()
    for _ in range(50):
        agent.act(obs, deterministic=False)
    t_act = (time.perf_counter() - t0) / 50
    agent.update(buffer.sample(cfg.batch_size, rng, agent.device), update_target=True)  # warm-up
    t0 = time.perf_counter()
    for _ in range(5):
        agent.update(buffer.sample(cfg.batch_size, rng, agent.device), update_target=True)
    t_update = (time.perf_counter() - t0) / 5
    return _Unit(
        t_env,
        t_act,
        t_update,
        env.episode_length,
        ReplayBuffer.bytes_per_transition(env.obs_dim, env.act_dim),
    )


def estimate(runs: list[Run], done_steps: dict[str, int]) -> dict[str, Cost]:
    """Remaining time and peak memory of each run, from ``done_steps`` already trained."""
    units: dict[tuple[object, ...], _Unit] = {}
    costs = {}
    for run in runs:
        cfg = run.config
        key = (cfg.task, cfg.hidden, cfg.batch_size, cfg.torch_threads)
        if key not in units:
            units[key] = _measure(dataclasses.replace(cfg, method="sac"))
        u = units[key]
        start = done_steps.get(run.name, 0)
        steps = cfg.steps - start
        learning = max(0, cfg.steps - max(start, cfg.learning_starts))
        evals = cfg.steps // cfg.eval_every - start // cfg.eval_every
        priming = cfg.prime_updates if start <= cfg.learning_starts else 0
        seconds = (
            steps * u.env
            + learning * (u.act + cfg.replay_ratio * u.update)
            + priming * u.update
            + evals * cfg.eval_episodes * u.episode_length * (u.env + u.act)
        )
        costs[run.name] = Cost(
            seconds, PROCESS_BYTES + min(cfg.buffer_size, cfg.steps) * u.transition_bytes
        )
    return costs
