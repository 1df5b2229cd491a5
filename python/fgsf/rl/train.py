"""One training run: environment → replay → SAC update → intervention → metrics → run directory.

The run directory (:mod:`fgsf.rl.layout`) holds ``config.json``, ``metrics.csv``,
``tensorboard/``, ``checkpoints/`` and, at the end, ``summary.json``. A run stopped by SIGINT
or SIGTERM checkpoints first; one killed outright resumes from its last checkpoint. Either way
``--resume`` continues it exactly: on the CPU, ``metrics.csv`` comes out as an uninterrupted
run's, apart from the wall-clock ``time_*`` columns.

Determinism: every random draw comes from a generator seeded from ``--seed`` and saved in each
checkpoint (python, numpy, torch, the task's random state, the scrub kernel's generator).
A checkpoint taken mid-episode stores the episode's actions; resuming replays them in a task
reset from the saved random state, which recreates the physics exactly
(:class:`fgsf.rl.envs.Episode`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import random
import signal
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

import fgsf
from fgsf.rl import checkpoint, layout, methods
from fgsf.rl.config import TrainConfig
from fgsf.rl.diagnostics import Diagnostics
from fgsf.rl.envs import DMCEnv, Episode, evaluate
from fgsf.rl.metrics import (
    MetricsLog,
    read_metrics,
    scrub_summary,
    segment_phases,
    training_rows,
)
from fgsf.rl.process import DirectoryLock
from fgsf.rl.replay import Batch, ReplayBuffer
from fgsf.rl.sac import SAC, Agent, UpdateResult

__all__ = ["LoopState", "RunInterrupted", "Trainer", "TrainingDiverged", "resolve_device"]

TIMERS = ("env", "update", "fisher", "scrub", "eval", "diagnostics")


def _zero_sums() -> dict[str, float]:
    """What the updates since the last metrics row add up: losses, squared step norms, count."""
    return dict.fromkeys(("critic_loss", "actor_loss", "step_sq_critic", "step_sq_actor", "n"), 0.0)


@dataclass
class LoopState:
    """Where the loop stands, saved in every checkpoint as is (plain values and dicts)."""

    step: int = 0  # environment steps taken
    updates: int = 0  # SAC updates, priming's included
    primed: int = 0  # priming updates done
    resets: int = 0
    evals: int = 0
    update_credit: float = 0.0  # replay ratio's fractional updates owed
    episode_return: float = 0.0
    last_return: float = math.nan
    last_eval: float = math.nan
    timers: dict[str, float] = field(default_factory=lambda: dict.fromkeys(TIMERS, 0.0))
    loss_sums: dict[str, float] = field(default_factory=_zero_sums)


class TrainingDiverged(RuntimeError):
    """A loss or a parameter became NaN or infinite; the last good checkpoint is kept."""


class RunInterrupted(Exception):
    """SIGINT or SIGTERM arrived; a checkpoint of the current step was written."""

    def __init__(self, signum: int, step: int, run_dir: Path) -> None:
        super().__init__(
            f"stopped by {signal.Signals(signum).name} at step {step}; "
            f"resume with: fgsf train --resume {run_dir}"
        )
        self.signum = signum


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device {name}: CUDA is not available on this machine")
    return device


class Trainer:
    """Sets up (or resumes) a run and trains it to ``cfg.steps`` environment steps."""

    def __init__(
        self, cfg: TrainConfig, *, resume: bool = False, progress: bool | None = None
    ) -> None:
        cfg.validate()
        self.cfg, self.run_dir, self.progress = cfg, cfg.run_dir(), progress
        self.device = resolve_device(cfg.device)
        # One writer per run directory: a second fgsf train (or a study) on it is refused.
        self.lock = DirectoryLock(self.run_dir, "run directory")
        try:
            self._setup(resume)
        except BaseException:
            self.lock.release()
            raise

    def _setup(self, resume: bool) -> None:
        cfg = self.cfg
        torch.set_num_threads(cfg.torch_threads)
        fgsf.set_num_threads(cfg.torch_threads)
        random.seed(cfg.seed)
        torch.manual_seed(cfg.seed)
        fgsf.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)  # exploration and replay sampling
        self.env = DMCEnv(cfg.task, cfg.seed)
        self.eval_env = DMCEnv(cfg.task, cfg.seed + 1)
        self.buffer = ReplayBuffer(cfg.buffer_size, self.env.obs_dim, self.env.act_dim)
        self.agent = self._make_agent()
        self.intervention = methods.make_intervention(cfg)
        self.counters = tuple(c for m in methods.parts(cfg.method) for c in m.counters)
        self.diagnostics = Diagnostics(cfg.seed, cfg.probe_size, cfg.batch_size, self.device)
        self.target_every = max(1, round(cfg.replay_ratio))
        self.state = LoopState()
        self._stop_signal: int | None = None
        if resume:
            self._restore()
        else:
            self._start()

    def _make_agent(self) -> Agent:
        """The run's agent, drawn from torch's generator as seeded for the run."""
        return SAC(self.env.obs_dim, self.env.act_dim, self.cfg.agent_config(), self.device)

    @property
    def diag_rng(self) -> np.random.Generator:
        return self.diagnostics.rng

    # --- setup and checkpoints ------------------------------------------------------------

    def _start(self) -> None:
        if (self.run_dir / layout.CONFIG).exists():
            raise FileExistsError(
                f"{self.run_dir} already holds a run; resume it with "
                f"fgsf train --resume {self.run_dir}, or choose another --out"
            )
        (self.run_dir / layout.CONFIG).write_text(self.cfg.to_json())
        self.log = MetricsLog(
            self.run_dir, tensorboard=self.cfg.tensorboard, counters=self.counters
        )
        self.episode = Episode(self.env)

    def _generators(self) -> dict[str, np.random.Generator]:
        return {"numpy": self.rng, "diag": self.diagnostics.rng}

    def _load(self) -> dict[str, Any]:
        """The checkpoint to resume from: the newest."""
        saved = checkpoint.load_latest(self.run_dir, map_location=self.device)
        if "ensemble_rng" in saved:
            raise checkpoint.CheckpointError(
                f"{self.run_dir} was trained in an ensemble; resume it with the fgsf ensemble "
                "command that trained it"
            )
        return saved

    def _restore(self) -> None:
        saved = self._load()
        self.agent.load_state_dict(saved["agent"])
        self.intervention.load_state_dict(saved.get("intervention", {}))
        self.buffer.load_state_dict(saved["replay"])
        self.state = LoopState(**{f.name: saved[f.name] for f in dataclasses.fields(LoopState)})
        self.diagnostics.load_state_dict(saved)
        checkpoint.restore_rng(saved["rng"], self._generators())
        self.episode = Episode(self.env)
        try:
            self.episode.load_state_dict(saved)
        except ValueError as e:
            raise checkpoint.CheckpointError(f"{self.run_dir}: {e}") from None
        self.log = MetricsLog(
            self.run_dir,
            rows=int(saved["metrics_rows"]),
            tensorboard=self.cfg.tensorboard,
            counters=self.counters,
        )

    def _payload(self) -> dict[str, Any]:
        return {
            "format": checkpoint.FORMAT,
            "config": dataclasses.asdict(self.cfg),
            "agent": self.agent.state_dict(),
            "intervention": self.intervention.state_dict(),
            "replay": self.buffer.state_dict(),
            **dataclasses.asdict(self.state),  # copies: later steps do not reach the payload
            **self.diagnostics.state_dict(),
            "metrics_rows": self.log.rows,
            **self.episode.state_dict(),
            "rng": checkpoint.capture_rng(self._generators()),
        }

    def _checkpoint(self, primed: int | None = None) -> None:
        """Saves a checkpoint; raises :class:`RunInterrupted` after it when a signal came."""
        checkpoint.save(self.run_dir, self.state.step, self._payload(), primed=primed)
        if self._stop_signal is not None:
            raise RunInterrupted(self._stop_signal, self.state.step, self.run_dir)

    def _on_signal(self, signum: int, _frame: object) -> None:
        self._stop_signal = signum

    # --- the parts of a step --------------------------------------------------------------

    @contextmanager
    def _timed(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.state.timers[name] += time.perf_counter() - t0

    def _env_step(self) -> None:
        st = self.state
        with self._timed("env"):
            if st.step < self.cfg.learning_starts:
                action = self.rng.uniform(-1.0, 1.0, self.env.act_dim).astype(np.float32)
            else:
                action = self.agent.act(self.episode.obs, deterministic=False)
            obs = self.episode.obs
            result = self.episode.step(action)
            self.buffer.add(obs, action, result.reward, result.obs, result.terminated)
            st.episode_return += result.reward
            st.step += 1
            if result.terminated or result.truncated:
                st.last_return, st.episode_return = st.episode_return, 0.0
                self.episode.start()

    def _check_finite(self, what: str, value: float | torch.Tensor, network: str) -> None:
        ok = math.isfinite(value) if isinstance(value, float) else bool(torch.isfinite(value).all())
        if not ok:
            raise TrainingDiverged(
                f"step {self.state.step}: {what} of the {network} is not finite; "
                f"the last good checkpoint in {self.run_dir / 'checkpoints'} is kept"
            )

    def _update(self, *, logged: bool, first: int | None = None) -> None:
        """One SAC update and the intervention after it; ``logged``: the update a metrics row
        reports; ``first``: sample the first ``first`` transitions only (priming)."""
        assert isinstance(self.agent, SAC), "an ensemble member is updated by its ensemble"
        self.state.updates += 1
        request = self.intervention.wants_fisher(self.state.updates)
        t0 = time.perf_counter()
        result = self.agent.update(
            self._sample(first),
            update_target=self._target_due(),
            fisher=request,
            measure_kl=logged,
        )
        self._after_update(result, logged=logged, seconds=time.perf_counter() - t0)

    def _sample(self, first: int | None = None) -> Batch:
        return self.buffer.sample(self.cfg.batch_size, self.rng, self.device, first)

    def _target_due(self) -> bool:
        return self.state.updates % self.target_every == 0

    def _after_update(self, result: UpdateResult, *, logged: bool, seconds: float) -> None:
        """Everything after the agent's step: timers, checks, the intervention, the loss sums;
        ``seconds``: the update's time, its Fisher taping included."""
        st = self.state
        if logged:
            self.diagnostics.logged_update(result)
        st.timers["update"] += seconds - result.fisher_seconds
        st.timers["fisher"] += result.fisher_seconds
        for name, update in result.networks.items():
            self._check_finite("loss", update.loss, name)
        with self._timed("fisher"):
            fishers = self.intervention.fisher(self.agent, result)
        with self._timed("scrub"):
            changed = self.intervention.after_update(self.agent, result, fishers, st.updates)
        for name in changed:
            self._check_finite("a parameter", self.agent.networks[name].flat.params, name)
        for name, update in result.networks.items():
            st.loss_sums[f"{name}_loss"] += update.loss
            st.loss_sums[f"step_sq_{name}"] += update.step_sq
        st.loss_sums["n"] += 1

    def _evaluate(self) -> float:
        with self._timed("eval"):
            index, self.state.evals = self.state.evals, self.state.evals + 1
            return evaluate(
                self.eval_env,
                lambda obs: self.agent.act(obs, deterministic=True),
                episodes=self.cfg.eval_episodes,
                seed=self.cfg.seed,
                index=index,
            )

    def _log(self, bar: Any, *, priming: bool = False) -> None:
        st, sums = self.state, self.state.loss_sums
        n = sums["n"]
        with self._timed("diagnostics"):
            diagnostics = self.diagnostics.row(self.agent, self.buffer)
        step_sq = {"critic": sums["step_sq_critic"], "actor": sums["step_sq_actor"]}
        row = {
            "step": st.step,
            "updates": st.updates,
            "priming": float(priming),
            "episode_return": st.last_return,
            "eval_return": st.last_eval,
            **diagnostics,
            "alpha": self.agent.alpha,
            "critic_loss": sums["critic_loss"] / n if n else math.nan,
            "actor_loss": sums["actor_loss"] / n if n else math.nan,
            **{f"time_{k}": v for k, v in st.timers.items()},
            "time_total": sum(st.timers.values()),
            "resets": st.resets,
            "lam": self.intervention.lam,
            **self.intervention.scrub_metrics(step_sq),
            **self.intervention.counters(),
        }
        st.loss_sums = _zero_sums()
        self.log.write(row)
        bar.set_postfix(
            ret=f"{row['episode_return']:.1f}",
            eval=f"{row['eval_return']:.1f}",
            trF=f"{row['trace_critic']:.3g}",
            refresh=False,
        )

    @property
    def _label(self) -> str:
        """The progress bar's name of the run."""
        return f"{self.cfg.task} {self.cfg.method} seed{self.cfg.seed}"

    def _prime(self, bar: Any) -> None:
        """Priming, when due: at step ``learning_starts``, the updates left of
        ``prime_updates`` on the first ``prime_transitions`` transitions, a metrics row (marked
        ``priming``) every ``log_every`` of them and at the last, a checkpoint every
        ``checkpoint_every``; then the intervention's reply to priming (a reset's reset)."""
        cfg, st = self.cfg, self.state
        if st.step != cfg.learning_starts or st.primed >= cfg.prime_updates:
            return
        first = cfg.prime_transitions or cfg.learning_starts
        bar.set_description_str(f"{self._label} priming")  # shown now: priming adds no steps
        while st.primed < cfg.prime_updates:
            st.primed += 1
            done = st.primed == cfg.prime_updates
            logged = done or st.primed % cfg.log_every == 0
            self._update(logged=logged, first=first)
            if logged:
                self._log(bar, priming=True)
            if done:
                with self._timed("scrub"):
                    if self.intervention.after_priming(self.agent):
                        st.resets += 1
            if st.primed % cfg.checkpoint_every == 0 or self._stop_signal is not None:
                self._checkpoint(primed=st.primed)
        bar.set_description_str(self._label, refresh=False)

    def _updates_due(self) -> Iterator[bool]:
        """One item per update the replay ratio owes after this step: whether a metrics row
        reports it (the last update of a logged step)."""
        cfg, st = self.cfg, self.state
        if st.step <= cfg.learning_starts:
            return
        st.update_credit += cfg.replay_ratio
        while st.update_credit >= 1.0:
            st.update_credit -= 1.0
            yield st.step % cfg.log_every == 0 and st.update_credit < 1.0

    def _end_step(self, bar: Any) -> None:
        """Evaluation and metrics row when due, then the intervention's turn after the step."""
        cfg, st = self.cfg, self.state
        if st.step % cfg.eval_every == 0:
            st.last_eval = self._evaluate()
        if st.step % cfg.log_every == 0:
            self._log(bar)
        # After evaluating and logging step s: a reset at s acts on the steps that follow,
        # so an evaluation never measures the brand-new agent of a reset at its own step.
        with self._timed("scrub"):
            if self.intervention.after_env_step(self.agent, st.step):
                st.resets += 1

    def _checkpoint_due(self) -> bool:
        return self.state.step % self.cfg.checkpoint_every == 0 or self._stop_signal is not None

    def close(self) -> None:
        """Closes the metrics log and lets go of the run directory's lock."""
        self.log.close()
        self.lock.release()

    def _finish(self) -> dict[str, Any]:
        """The last checkpoint (unless one of this step exists) and ``summary.json``."""
        if (
            not checkpoint.has_checkpoint(self.run_dir)
            or self.state.step % self.cfg.checkpoint_every
        ):
            checkpoint.save(self.run_dir, self.state.step, self._payload())
        summary = self.summary()
        (self.run_dir / layout.SUMMARY).write_text(json.dumps(summary, indent=2))
        return summary

    # --- the loop -------------------------------------------------------------------------

    def run(self) -> dict[str, Any]:
        """Trains to ``cfg.steps``; returns (and writes) the run's summary."""
        from tqdm import tqdm

        cfg, st = self.cfg, self.state
        handlers = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        # progress None: a bar on a terminal only (tqdm's own rule).
        bar = tqdm(
            total=cfg.steps,
            initial=st.step,
            unit="step",
            desc=self._label,
            disable=None if self.progress is None else not self.progress,
            dynamic_ncols=True,
        )
        try:
            self._prime(bar)  # a run resumed in the middle of priming finishes it first
            while st.step < cfg.steps:
                self._env_step()
                for logged in self._updates_due():
                    self._update(logged=logged)
                self._end_step(bar)
                bar.update(1)
                if self._checkpoint_due():
                    self._checkpoint()
                self._prime(bar)
            return self._finish()
        finally:
            bar.close()
            self.close()
            for s, h in handlers.items():
                signal.signal(s, h)

    def summary(self) -> dict[str, Any]:
        """Final evaluation, the primacy-bias phase analysis of both traces, the scrub
        diagnostics after learning starts, overhead fractions."""
        st = self.state
        data = training_rows(read_metrics(self.log.path))  # as the report reads the run
        total = sum(st.timers.values())
        return {
            "task": self.cfg.task,
            "method": self.cfg.method,
            "seed": self.cfg.seed,
            "steps": st.step,
            "updates": st.updates,
            "resets": st.resets,
            "final_eval_return": st.last_eval,
            "phases": segment_phases(data, self.cfg.learning_starts),
            "scrub": scrub_summary(data),
            "time_seconds": dict(st.timers, total=total),
            "overhead_fraction": {
                k: (v / total if total else math.nan) for k, v in st.timers.items()
            },
            "columns": list(self.log.columns),
        }
