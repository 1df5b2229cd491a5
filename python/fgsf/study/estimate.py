"""What a study will cost, measured on this machine before it runs (``fgsf study --dry-run``).

For every distinct (task, network, batch, threads) the real parts are timed for a moment:
200 environment steps, 50 policy actions; and for every distinct method with its settings, a
cycle of 20 SAC updates with what the method adds to each (the Fisher tapes it asks for, its
``after_update``: FGSF's scrubs every 10 updates, say). A run's time is then

    steps · (t_env + t_act) + (updates + priming updates) · t_update
        + evaluations · episodes · T · (t_env + t_act)

with T the task's episode length (a run stopped at the priming step counts all its priming
updates as left), plus its checkpoints' writes (each the replay buffer's filled part and the
agent, at :data:`CHECKPOINT_BYTES_PER_S`). The diagnostics of a metrics row add about 1% on
top (benches/README.md, "What a run costs", where this is checked against trained runs).

**Calibration.** The parts are timed one process at a time, but a study's workers run side by
side, and a one-thread run beside another on the other core is slower than alone (memory
bandwidth, shared caches, the boost clock): against results/thesis's parts whose estimate was
taken on idle cores (parts 6, 7 and 8: 1.2, 1.3 and 1.2 h estimated, 1.6, 2.0 and 1.7 h
measured, AMD EPYC, two workers), the estimate read 25–35% low (part 7's 2.0 h had a session's
checks on its cores). So with two or more workers every run's time is multiplied by
:data:`SIDE_BY_SIDE`, which puts parts 6 and 8 within 6% and part 7 within 10%. Timed on busy
cores the parts read high instead (parts 3 and 4: 20–57%), and ``--dry-run`` warns.

Memory is the replay buffer's filled part (numpy touches its pages only as it fills) plus the
process's own footprint (PyTorch, MuJoCo, networks), measured at about 0.75 GB here.
"""

from __future__ import annotations

import dataclasses
import heapq
import json
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from fgsf.rl.config import TrainConfig
from fgsf.study.spec import Run

__all__ = ["Cost", "Rates", "busy", "estimate", "makespan", "rates"]

PROCESS_BYTES = 750 * 2**20  # maxrss of a hidden-256 walker run less its buffer, measured here
SIDE_BY_SIDE = 1.4  # a one-thread run beside another on the other core, over its time alone
# benches/bench_checkpoint.py: a 10^6-transition quadruped-walk checkpoint (652 MiB) writes in
# 9.3 s (atomic, fsynced, hashed) on the Intel Xeon, beside two training runs.
CHECKPOINT_BYTES_PER_S = 70 * 2**20


@dataclass(frozen=True)
class Cost:
    seconds: float
    bytes: int


@dataclass(frozen=True)
class _Unit:
    env: float
    act: float
    episode_length: int
    transition_bytes: int
    obs_dim: int
    act_dim: int


@dataclass(frozen=True)
class Rates:
    """What one run's parts take on this machine, timed alone: an environment step, a policy
    action and one update of its method (seconds); its task's episode length, and the bytes a
    transition holds in its replay buffer. Kept (``dataclasses.asdict``) where a study starts,
    it prices any stretch of the run afterwards (``benches/estimate_check.py``)."""

    env: float
    act: float
    update: float
    episode_length: int
    transition_bytes: int

    def seconds(
        self,
        cfg: TrainConfig,
        start: int,
        stop: int | None = None,
        workers: int = 1,
        *,
        checkpoints: bool = True,
    ) -> float:
        """The run's time from step ``start`` to ``stop`` (its end by default) among
        ``workers`` side by side, with its checkpoint writes unless ``checkpoints`` is False
        (what a run's own ``time_total`` leaves out)."""
        stop = cfg.steps if stop is None else stop
        crowd = SIDE_BY_SIDE if workers > 1 else 1.0
        learning = max(0, stop - max(start, cfg.learning_starts))
        evals = stop // cfg.eval_every - start // cfg.eval_every
        priming = cfg.prime_updates if start <= cfg.learning_starts < stop else 0
        compute = crowd * (
            (stop - start) * self.env
            + learning * (self.act + cfg.replay_ratio * self.update)
            + priming * self.update
            + evals * cfg.eval_episodes * self.episode_length * (self.env + self.act)
        )
        writes = _checkpoint_seconds(cfg, start, self.transition_bytes, stop) if checkpoints else 0
        return compute + writes


# Updates timed per method: two of FGSF's scrub cycles (every 10), after one warm-up update.
UPDATES = 20


def _environment(cfg: TrainConfig) -> tuple[_Unit, Any]:
    """The task's step and the policy's action, timed; and a replay buffer of 200 steps."""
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
    unit = _Unit(
        t_env,
        t_act,
        env.episode_length,
        ReplayBuffer.bytes_per_transition(env.obs_dim, env.act_dim),
        env.obs_dim,
        env.act_dim,
    )
    return unit, buffer


def _update(cfg: TrainConfig, unit: _Unit, buffer: Any) -> float:
    """One update of ``cfg``'s method, timed over :data:`UPDATES`: SAC's step with the Fisher
    tapes the method asks for, then the method's own work after it."""
    import torch

    from fgsf.rl.sac import SAC

    torch.set_num_threads(cfg.torch_threads)
    rng, device = np.random.default_rng(1), torch.device("cpu")
    agent = SAC(unit.obs_dim, unit.act_dim, cfg.agent_config(), device)
    method = cfg.intervention()
    method.bind(lambda size: buffer.sample(size, rng, device))

    def update(i: int) -> None:
        ask = method.wants_fisher(i)
        batch = buffer.sample(cfg.batch_size, rng, device)
        result = agent.update(batch, update_target=True, fisher=ask)
        method.after_update(agent, result, method.fisher(agent, result), i)

    update(0)  # a warm-up at an index every periodic method acts on: first calls cost more
    t0 = time.perf_counter()
    for i in range(1, UPDATES + 1):
        update(i)
    return (time.perf_counter() - t0) / UPDATES


def _checkpoint_seconds(
    cfg: TrainConfig, start: int, transition_bytes: int, stop: int | None = None
) -> float:
    """The writes of the checkpoints a run takes after step ``start`` up to ``stop`` (its end
    by default, where it writes its last one), each its replay buffer's filled part."""
    stop = cfg.steps if stop is None else stop
    at = [
        s for s in range(cfg.checkpoint_every, cfg.steps, cfg.checkpoint_every) if start < s <= stop
    ]
    if stop >= cfg.steps > start:
        at.append(cfg.steps)
    return sum(min(s, cfg.buffer_size) for s in at) * transition_bytes / CHECKPOINT_BYTES_PER_S


def rates(runs: list[Run]) -> dict[str, Rates]:
    """Each run's :class:`Rates`, timed here: once per (task, network, batch, threads) and once
    per method with its settings, shared by the runs that have them in common."""
    units: dict[tuple[object, ...], tuple[_Unit, Any]] = {}
    updates: dict[tuple[object, ...], float] = {}
    out = {}
    for run in runs:
        cfg = run.config
        key = (cfg.task, cfg.hidden, cfg.batch_size, cfg.torch_threads)
        if key not in units:
            units[key] = _environment(dataclasses.replace(cfg, method="sac"))
        u, buffer = units[key]
        method = (*key, cfg.method, json.dumps(cfg.options, sort_keys=True), cfg.fisher)
        if method not in updates:
            updates[method] = _update(cfg, u, buffer)
        out[run.name] = Rates(u.env, u.act, updates[method], u.episode_length, u.transition_bytes)
    return out


def estimate(runs: list[Run], done_steps: dict[str, int], workers: int = 1) -> dict[str, Cost]:
    """Remaining time and peak memory of each run, from ``done_steps`` already trained, as it
    runs among ``workers`` side by side (:data:`SIDE_BY_SIDE` from two on)."""
    measured = rates(runs)
    return {
        run.name: Cost(
            measured[run.name].seconds(run.config, done_steps.get(run.name, 0), workers=workers),
            PROCESS_BYTES
            + min(run.config.buffer_size, run.config.steps) * measured[run.name].transition_bytes,
        )
        for run in runs
    }


def busy(load: float, cores: int, threads: int) -> str | None:
    """A warning when other work holds the cores the timings need: they are measured live, so
    under load they read high (beside two one-thread runs on two cores, 2-3x the quiet
    times). ``load`` is the 1-minute load average taken before the timing starts."""
    if load <= cores - threads:
        return None
    return (
        f"warning: the CPU is busy (load {load:.1f} on {cores} cores): the times above were "
        "measured under contention and read high; rerun --dry-run on idle cores"
    )


def makespan(seconds: list[float], workers: int) -> float:
    """Wall time of runs of these durations taken in order by ``workers`` workers, each run
    going to the first worker free (as the study's workers take them): 3 runs of an hour on
    2 workers take 2 hours, not 1.5."""
    free = [0.0] * max(1, workers)
    for s in seconds:
        heapq.heapreplace(free, free[0] + s)
    return max(free)
