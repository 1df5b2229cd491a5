"""What a study will cost, measured on this machine before it runs (``fgsf study --dry-run``).

For every distinct (task, network, batch, threads) the real parts are timed for a moment:
200 environment steps, 50 policy actions; and for every distinct method with its settings,
SAC's update with what the method adds to each (the Fisher tapes it asks for, its
``after_update``: FGSF's scrubs every 10 updates, say), over five blocks of 20 updates after
10 warm-up ones, the median block kept. A run's time is then

    steps · (t_env + t_act) + (updates + priming updates) · t_update
        + evaluations · episodes · T · (t_env + t_act)

with T the task's episode length (a run stopped at the priming step counts all its priming
updates as left), plus its checkpoints' writes (each the replay buffer's filled part and the
agent, at :data:`CHECKPOINT_BYTES_PER_S`). The diagnostics of a metrics row add about 1% on
top (benches/README.md, "What a run costs", where this is checked against trained runs).

**Side by side.** A study's workers run together, and a one-thread run beside another may be
slower than alone (memory bandwidth, shared caches, the boost clock) by as much as the machine
makes it: on the AMD EPYC results/thesis's parts 6–8 took 1.25–1.35× their estimate timed
alone; on the Intel Xeon a 10⁶-step quadruped-walk run's update beside another took 12.4 ms,
its probe alone 12.7 ms (results/thesis-1m, part 1). So nothing is assumed: with two or more
workers every part is timed while ``workers − 1`` sibling processes (as many as the cores
allow) do the same SAC updates on the other cores, as the study's other workers will.
Timed on cores busy with other work the parts read high, and ``--dry-run`` warns.

Memory is the replay buffer's filled part (numpy touches its pages only as it fills) plus the
process's own footprint (PyTorch, MuJoCo, networks), measured at about 0.75 GB here.
"""

from __future__ import annotations

import contextlib
import dataclasses
import heapq
import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from fgsf.rl.config import TrainConfig
from fgsf.study.spec import StudyRun

__all__ = ["Cost", "Rates", "busy", "estimate", "makespan", "rates"]

PROCESS_BYTES = 750 * 2**20  # maxrss of a hidden-256 walker run less its buffer, measured here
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
    """What one run's parts take on this machine, timed beside the study's other workers: an
    environment step, a policy action and one update of its method (seconds); its task's
    episode length, and the bytes a transition holds in its replay buffer. Kept
    (``dataclasses.asdict``) where a study starts, it prices any stretch of the run afterwards
    (``benches/estimate_check.py``)."""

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
        *,
        checkpoints: bool = True,
    ) -> float:
        """The run's time from step ``start`` to ``stop`` (its end by default), with its
        checkpoint writes unless ``checkpoints`` is False (what a run's own ``time_total``
        leaves out)."""
        stop = cfg.steps if stop is None else stop
        learning = max(0, stop - max(start, cfg.learning_starts))
        evals = stop // cfg.eval_every - start // cfg.eval_every
        priming = cfg.prime_updates if start <= cfg.learning_starts < stop else 0
        compute = (
            (stop - start) * self.env
            + learning * (self.act + cfg.replay_ratio * self.update)
            + priming * self.update
            + evals * cfg.eval_episodes * self.episode_length * (self.env + self.act)
        )
        writes = _checkpoint_seconds(cfg, start, self.transition_bytes, stop) if checkpoints else 0
        return compute + writes


# Updates timed per method: blocks of two of FGSF's scrub cycles (every 10), the median block
# kept, after warm-up updates (the first ones of a fresh agent cost more).
WARMUP, BLOCK, BLOCKS = 10, 20, 5


def _environment(cfg: TrainConfig) -> tuple[_Unit, Any]:
    """The task's step and the policy's action, timed; and a replay buffer of 200 steps."""
    import torch

    from fgsf.rl.envs import make_env
    from fgsf.rl.replay import ReplayBuffer
    from fgsf.rl.sac import SAC

    torch.set_num_threads(cfg.torch_threads)
    rng = np.random.default_rng(0)
    env = make_env(cfg.task, 0, cfg.task_kwargs)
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
    """One update of ``cfg``'s method, the median of :data:`BLOCKS` blocks of :data:`BLOCK`:
    SAC's step with the Fisher tapes the method asks for, then the method's own work after
    it."""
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
        result = agent.update(
            batch, update_target=True, fisher=ask, step_norms=method.wants_step_norms
        )  # as the training loop asks
        method.after_update(agent, result, method.fisher(agent, result), i)

    for i in range(WARMUP):  # from index 0, which every periodic method acts on
        update(i)
    blocks = []
    for b in range(BLOCKS):
        t0 = time.perf_counter()
        for i in range(BLOCK):
            update(WARMUP + b * BLOCK + i)
        blocks.append((time.perf_counter() - t0) / BLOCK)
    return float(np.median(blocks))


def _sibling() -> None:
    """A study's other worker while the dry-run times its parts: SAC updates of the
    configuration on stdin's first line, one after another, until stdin closes (the dry-run
    is done, or gone)."""
    import torch

    from fgsf.rl.sac import SAC

    cfg = TrainConfig.from_json(sys.stdin.readline())
    unit, buffer = _environment(cfg)
    rng, device = np.random.default_rng(2), torch.device("cpu")
    agent = SAC(unit.obs_dim, unit.act_dim, cfg.agent_config(), device)
    done = threading.Event()

    def wait_for_eof() -> None:
        sys.stdin.read()
        done.set()

    threading.Thread(target=wait_for_eof, daemon=True).start()
    print("ready", flush=True)
    while not done.is_set():  # a SAC worker's update: no step norms (no method asks for them)
        agent.update(
            buffer.sample(cfg.batch_size, rng, device), update_target=True, step_norms=False
        )


@contextlib.contextmanager
def _beside(cfg: TrainConfig, workers: int) -> Iterator[list[subprocess.Popen[str]]]:
    """While inside, ``workers − 1`` sibling processes (as many as the other cores allow) do
    ``cfg``'s SAC updates; yields them."""
    from fgsf.study.runner import usable_cpus

    count = max(0, min(workers, usable_cpus() // max(1, cfg.torch_threads)) - 1)
    threads = str(cfg.torch_threads)
    env = {**os.environ, "OMP_NUM_THREADS": threads, "RAYON_NUM_THREADS": threads}
    code = "from fgsf.study.estimate import _sibling; _sibling()"
    siblings = [
        subprocess.Popen(
            [sys.executable, "-c", code],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env=env,
        )
        for _ in range(count)
    ]
    try:
        for s in siblings:
            assert s.stdin is not None and s.stdout is not None
            s.stdin.write(cfg.to_json().replace("\n", " ") + "\n")
            s.stdin.flush()
            if s.stdout.readline().strip() != "ready":
                raise RuntimeError("the dry-run's sibling process did not start")
        yield siblings
    finally:
        for s in siblings:
            if s.stdin is not None:
                s.stdin.close()
        for s in siblings:
            try:
                s.wait(timeout=30)
            except subprocess.TimeoutExpired:
                s.kill()
                s.wait()
            if s.stdout is not None:
                s.stdout.close()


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


def rates(runs: list[StudyRun], workers: int = 1) -> dict[str, Rates]:
    """Each run's :class:`Rates`, timed here beside ``workers − 1`` siblings: once per (task,
    network, batch, threads) and once per method with its settings, shared by the runs that
    have them in common."""
    if not runs:
        return {}
    with _beside(runs[0].config, workers):
        return _timed(runs)


def _timed(runs: list[StudyRun]) -> dict[str, Rates]:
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


def estimate(runs: list[StudyRun], done_steps: dict[str, int], workers: int = 1) -> dict[str, Cost]:
    """Remaining time and peak memory of each run, from ``done_steps`` already trained, as it
    runs among ``workers`` side by side (timed so)."""
    measured = rates(runs, workers)
    return {
        run.name: Cost(
            measured[run.name].seconds(run.config, done_steps.get(run.name, 0)),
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
