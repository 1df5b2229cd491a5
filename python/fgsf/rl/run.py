"""One run's parts, whichever learner it trains in: its directory, environment and replay, its
generators, intervention, evaluation and diagnostics, metrics log and checkpoints.

A :class:`Run` is driven by :class:`fgsf.rl.train.Trainer` (which also owns the learner that
updates its agent) through public calls only: :meth:`Run.step_env`, :meth:`Run.updates_due`,
:meth:`Run.next_update`, :meth:`Run.after_update`, :meth:`Run.end_step`,
:meth:`Run.checkpoint`, :meth:`Run.finish`. Each call runs with the run's own torch and
scrub-kernel generator states in place (:class:`Generators`), so that what one run draws never
moves another's streams: a run's numbers are a function of its config alone.

The run directory (:mod:`fgsf.rl.layout`) holds ``config.json``, ``metrics.csv``,
``tensorboard/``, ``checkpoints/`` and, at the end, ``summary.json``. Every random draw comes
from a generator seeded from ``--seed`` and saved in each checkpoint (python, numpy, torch, the
task's random state, the scrub kernel's generator, the agent's update noise). A checkpoint taken
mid-episode stores the episode's actions; resuming replays them in a task reset from the saved
random state, which recreates the physics exactly (:class:`fgsf.rl.envs.Episode`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import random
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import torch

import fgsf
from fgsf.rl import checkpoint, layout, portable, provenance
from fgsf.rl.config import TrainConfig
from fgsf.rl.diagnostics import Diagnostics
from fgsf.rl.dose import DoseMeter
from fgsf.rl.envs import EnvError, Episode, evaluate, make_env
from fgsf.rl.metrics import MetricsLog, read_metrics, scrub_summary, segment_phases, training_rows
from fgsf.rl.process import DirectoryLock
from fgsf.rl.replay import Batch, ReplayBuffer
from fgsf.rl.sac import Agent, FisherRequest, UpdateResult

__all__ = ["Generators", "LoopState", "Run", "TrainingDiverged"]

TIMERS = ("env", "update", "fisher", "scrub", "eval", "diagnostics")


def _zero_sums() -> dict[str, float]:
    """What the updates since the last metrics row add up: losses, squared step norms, count."""
    return dict.fromkeys(("critic_loss", "actor_loss", "step_sq_critic", "step_sq_actor", "n"), 0.0)


@dataclass
class LoopState:
    """Where a run stands, saved in every checkpoint as is (plain values and dicts)."""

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
    """A loss or a parameter became NaN or infinite, or the environment returned a non-finite
    observation or reward; the last good checkpoint is kept."""


class RngState(NamedTuple):
    torch: torch.Tensor
    fgsf: tuple[int, int]
    cuda: torch.Tensor | None


class Generators:
    """Torch's and the scrub kernel's generator states of one run (or of its method): in place
    for the length of a ``with`` block, kept when it ends, and the states outside the block put
    back. Made with the states current then, or, given ``seed``, with both seeded from it."""

    def __init__(self, device: torch.device, seed: int | None = None) -> None:
        self.cuda = device.type == "cuda"
        outside = self._current()
        if seed is not None:
            torch.manual_seed(seed)
            fgsf.manual_seed(seed)
        self.state = self._current()
        if seed is not None:
            self._put(outside)
        self._outside: list[RngState] = []

    def _current(self) -> RngState:
        cuda = torch.cuda.get_rng_state() if self.cuda else None
        return RngState(torch.get_rng_state(), fgsf.get_rng_state(), cuda)

    @staticmethod
    def _put(state: RngState) -> None:
        torch.set_rng_state(state.torch)
        fgsf.set_rng_state(state.fgsf)
        if state.cuda is not None:
            torch.cuda.set_rng_state(state.cuda)

    def __enter__(self) -> Generators:
        self._outside.append(self._current())
        self._put(self.state)
        return self

    def __exit__(self, *exc: object) -> None:
        self.state = self._current()
        self._put(self._outside.pop())


def method_seed(seed: int) -> int:
    """The seed of a run's method streams (:attr:`Run.method_generators`), from its ``seed``."""
    words = np.random.SeedSequence([seed, 3]).generate_state(2)
    return (int(words[0]) << 31) ^ int(words[1])  # below 2^63, as torch.manual_seed takes


class Run:
    """Sets up run ``cfg`` (or resumes it from ``saved``, its checkpoint payload) with the agent
    ``make_agent(obs_dim, act_dim)`` returns, drawn from the run's seeded generators."""

    def __init__(
        self,
        cfg: TrainConfig,
        make_agent: Callable[[int, int], Agent],
        device: torch.device,
        *,
        saved: dict[str, Any] | None = None,
    ) -> None:
        self.cfg, self.run_dir, self.device = cfg, cfg.run_dir(), device
        # One writer per run directory: a second fgsf train (or a study) on it is refused.
        self.lock = DirectoryLock(self.run_dir, "run directory")
        try:
            self._setup(make_agent, saved)
        except BaseException:
            self.lock.release()
            raise

    def _setup(self, make_agent: Callable[[int, int], Agent], saved: dict[str, Any] | None) -> None:
        cfg = self.cfg
        random.seed(cfg.seed)
        torch.manual_seed(cfg.seed)
        fgsf.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)  # exploration and replay sampling
        self.env = make_env(cfg.task, cfg.seed, cfg.task_kwargs)
        self.eval_env = make_env(cfg.task, cfg.seed + 1, cfg.task_kwargs)
        self.buffer = ReplayBuffer(cfg.buffer_size, self.env.obs_dim, self.env.act_dim)
        self.experience = portable.Experience(self.env.act_dim, len(self.env.physics_state()))
        self.agent = make_agent(self.env.obs_dim, self.env.act_dim)
        self.intervention = cfg.intervention()
        # The intervention's own replay draws (ReDo's probe, say), apart from training's, and
        # its own torch and scrub-kernel streams (fresh weights, shuffles, a Fisher's samples,
        # noise), so that every method leaves SAC's exploration and updates as SAC's.
        self.intervention_rng = np.random.default_rng([cfg.seed, 2])
        self.method_generators = Generators(self.device, method_seed(cfg.seed))
        self.intervention.bind(
            lambda size: self.buffer.sample(size, self.intervention_rng, self.device)
        )
        self.diagnostics = Diagnostics(cfg.seed, cfg.probe_size, cfg.batch_size, self.device)
        self.dose = DoseMeter()
        self.target_every = max(1, round(cfg.replay_ratio))
        self.state = LoopState()
        # Whether its checkpoints write the portable state beside them: not where the env's
        # physics cannot be set to a stored state (a Gymnasium env without MuJoCo).
        self.portable = self.env.settable
        if saved is None:
            self._start()
        else:
            self._restore(saved)
        self.generators = Generators(self.device)  # as seeded, or restored, for this run

    @property
    def label(self) -> str:
        """The run's name on a progress bar."""
        return f"{self.cfg.task} {self.cfg.method} seed{self.cfg.seed}"

    # --- setup and checkpoints ------------------------------------------------------------

    def _start(self) -> None:
        if (self.run_dir / layout.CONFIG).exists():
            raise FileExistsError(
                f"{self.run_dir} already holds a run; resume it with "
                f"fgsf train --resume {self.run_dir}, or choose another --out"
            )
        (self.run_dir / layout.CONFIG).write_text(self.cfg.to_json())
        provenance.record(self.run_dir, 0, self.cfg.task)
        self.metrics = MetricsLog(self.run_dir, tensorboard=self.cfg.tensorboard)
        self.episode = Episode(self.env)
        self.diagnostics.built(self.agent)

    def _generators(self) -> dict[str, np.random.Generator]:
        return {
            "numpy": self.rng,
            "diag": self.diagnostics.rng,
            "intervention": self.intervention_rng,
        }

    def _restore(self, saved: dict[str, Any]) -> None:
        rebuilt = saved.pop("rebuilt", None)  # from a portable state: what its rebuild found
        self.agent.load_state_dict(saved["agent"])
        self.experience.load_state_dict(saved["experience"])
        self.portable = self.env.settable and self.experience.chunks_in(self.run_dir / portable.DIR)
        if self.env.settable and not self.portable:
            print(
                f"fgsf: {self.run_dir}: the chunks of its portable state were removed when it "
                "finished, so it writes none as it goes on; make one with "
                f"fgsf portable {self.run_dir}",
                file=sys.stderr,
            )
        self.intervention.load_state_dict(saved.get("intervention", {}))
        self.dose.load_state_dict(saved.get("dose", {}))
        self.buffer.load_state_dict(saved["replay"])
        self.state = LoopState(**{f.name: saved[f.name] for f in dataclasses.fields(LoopState)})
        self.diagnostics.load_state_dict(saved)
        checkpoint.restore_rng(saved["rng"], self._generators())
        method = saved["method_rng"]
        self.method_generators.state = RngState(
            method["torch"], tuple(method["fgsf"]), method.get("cuda")
        )
        self.episode = Episode(self.env)
        try:
            self.episode.load_state_dict(saved)
        except ValueError as e:
            raise checkpoint.CheckpointError(f"{self.run_dir}: {e}") from None
        self.metrics = MetricsLog(
            self.run_dir,
            rows=int(saved["metrics_rows"]),
            tensorboard=self.cfg.tensorboard,
        )
        # Only once restored, and with steps (or priming) left: a resume that fails or trains
        # nothing made no part of the run.
        if self.state.step < self.cfg.steps or self.priming_due():
            provenance.record(self.run_dir, self.state.step, self.cfg.task, rebuilt)

    def _payload(self) -> dict[str, Any]:
        return {
            "format": checkpoint.FORMAT,
            "config": self.cfg.portable(),
            "agent": self.agent.state_dict(),
            "intervention": self.intervention.state_dict(),
            "dose": self.dose.state_dict(),
            "replay": self.buffer.state_dict(),
            **dataclasses.asdict(self.state),  # copies: later steps do not reach the payload
            **self.diagnostics.state_dict(),
            "metrics_rows": self.metrics.rows,
            **self.episode.state_dict(),
            "rng": checkpoint.capture_rng(self._generators()),
            "method_rng": self.method_generators.state._asdict(),
            "experience": self.experience.state_dict(),
        }

    def checkpoint(self, *, primed: int | None = None) -> None:
        """Saves a checkpoint of the current step (``primed``: of that many priming updates),
        and the portable state of the same step beside it."""
        with self.generators:
            if self.portable:
                self.experience.flush(self.run_dir / portable.DIR)
            payload = self._payload()
            checkpoint.save(self.run_dir, self.state.step, payload, primed=primed)
            if self.portable:
                portable.write(self.run_dir, payload)

    def checkpoint_due(self) -> bool:
        return self.state.step % self.cfg.checkpoint_every == 0

    # --- the parts of a step --------------------------------------------------------------

    @contextmanager
    def _timed(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.state.timers[name] += time.perf_counter() - t0

    def step_env(self) -> None:
        """One environment step: a uniform random action before learning starts, else the
        policy's sample; the transition goes to the replay buffer."""
        st = self.state
        with self.generators, self._timed("env"):
            if st.step < self.cfg.learning_starts:
                action = self.rng.uniform(-1.0, 1.0, self.env.act_dim).astype(np.float32)
            else:
                action = self.agent.act(self.episode.obs, deterministic=False)
            obs = self.episode.obs
            try:
                result = self.experience.step(self.episode, action, st.step + 1)
            except EnvError as e:
                raise TrainingDiverged(f"step {st.step + 1}: {e}") from None
            self.buffer.add(obs, action, result.reward, result.obs, result.terminated)
            st.episode_return += result.reward
            st.step += 1
            if result.terminated or result.truncated:
                st.last_return, st.episode_return = st.episode_return, 0.0

    def updates_due(self) -> list[bool]:
        """One item per update the replay ratio owes after this step: whether a metrics row
        reports it (the last update of a logged step)."""
        cfg, st = self.cfg, self.state
        if st.step <= cfg.learning_starts:
            return []
        due = []
        st.update_credit += cfg.replay_ratio
        while st.update_credit >= 1.0:
            st.update_credit -= 1.0
            due.append(st.step % cfg.log_every == 0 and st.update_credit < 1.0)
        return due

    def next_update(self, first: int | None = None) -> tuple[Batch, FisherRequest, bool]:
        """Counts the next update and returns what it needs: the run's replay batch (of the
        first ``first`` transitions only, when priming), the networks whose Fisher the
        intervention wants taped, and whether the target critic takes its Polyak step."""
        st = self.state
        st.updates += 1
        batch = self.buffer.sample(self.cfg.batch_size, self.rng, self.device, first)
        target_due = st.updates % self.target_every == 0
        return batch, self.intervention.wants_fisher(st.updates), target_due

    def _check_finite(self, what: str, value: float | torch.Tensor, network: str) -> None:
        ok = math.isfinite(value) if isinstance(value, float) else bool(torch.isfinite(value).all())
        if not ok:
            raise TrainingDiverged(
                f"step {self.state.step}: {what} of the {network} is not finite; "
                f"the last good checkpoint in {self.run_dir / 'checkpoints'} is kept"
            )

    def after_update(self, result: UpdateResult, *, logged: bool, seconds: float) -> None:
        """Everything after the agent's step: timers, checks, the intervention, the loss sums;
        ``logged``: the update a metrics row reports; ``seconds``: the run's share of the
        update's time, its Fisher taping included. Raises :class:`TrainingDiverged`."""
        st = self.state
        with self.generators:
            if logged:
                self.diagnostics.logged_update(result)
            st.timers["update"] += seconds - result.fisher_seconds
            st.timers["fisher"] += result.fisher_seconds
            for name, update in result.networks.items():
                self._check_finite("loss", update.loss, name)
            with self.method_generators:
                with self._timed("fisher"):
                    fishers = self.intervention.fisher(self.agent, result)
                with self._timed("scrub"):
                    self.dose.snapshot(self.agent)
                    changed = self.intervention.after_update(
                        self.agent, result, fishers, st.updates
                    )
                    self.dose.measure(self.agent, changed)
            for name in changed:
                self._check_finite("a parameter", self.agent.networks[name].flat.params, name)
            for name, update in result.networks.items():
                st.loss_sums[f"{name}_loss"] += update.loss
                st.loss_sums[f"step_sq_{name}"] += update.step_sq
            st.loss_sums["n"] += 1

    def _evaluate(self) -> float:
        with self._timed("eval"):
            index, self.state.evals = self.state.evals, self.state.evals + 1
            try:
                return evaluate(
                    self.eval_env,
                    lambda obs: self.agent.act(obs, deterministic=True),
                    episodes=self.cfg.eval_episodes,
                    seed=self.cfg.seed,
                    index=index,
                )
            except EnvError as e:
                raise TrainingDiverged(f"evaluation at step {self.state.step}: {e}") from None

    def log(self, *, priming: bool = False) -> dict[str, float]:
        """Writes a metrics row of the current step and returns it."""
        st, sums = self.state, self.state.loss_sums
        n = sums["n"]
        with self.generators:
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
                **self.dose.columns(),
                **self.intervention.metrics(step_sq),
            }
        st.loss_sums = _zero_sums()
        self.metrics.write(row)
        return row

    def end_step(self) -> dict[str, float] | None:
        """Evaluation and metrics row when due, then the intervention's turn after the step;
        returns the row written, if any."""
        cfg, st = self.cfg, self.state
        if st.step % cfg.eval_every == 0:
            with self.generators:
                st.last_eval = self._evaluate()
        row = self.log() if st.step % cfg.log_every == 0 else None
        # After evaluating and logging step s: a reset at s acts on the steps that follow,
        # so an evaluation never measures the brand-new agent of a reset at its own step.
        with self.generators, self._timed("scrub"):
            self._reset_by(self.intervention.after_env_step, st.step)
        return row

    def _reset_by(self, hook: Callable[..., bool], *args: object) -> None:
        """Calls an intervention's hook that may rebuild the agent, and books a rebuild: its
        dose, the count of resets, the weights the diagnostics measure distances from."""
        self.dose.snapshot(self.agent)
        with self.method_generators:
            rebuilt = hook(self.agent, *args)
        if rebuilt:
            self.dose.measure(self.agent, self.agent.networks)
            self.diagnostics.built(self.agent)
            self.state.resets += 1

    def priming_due(self) -> bool:
        """Whether priming updates are owed now: at step ``learning_starts``, until
        ``prime_updates`` of them are done (a run resumed mid-priming finishes it first)."""
        cfg, st = self.cfg, self.state
        return st.step == cfg.learning_starts and st.primed < cfg.prime_updates

    def after_priming(self) -> None:
        """The intervention's reply to the end of priming (a reset's reset)."""
        with self.generators, self._timed("scrub"):
            self._reset_by(self.intervention.after_priming)

    def close(self) -> None:
        """Closes the metrics log and lets go of the run directory's lock."""
        self.metrics.close()
        self.lock.release()

    def finish(self) -> dict[str, Any]:
        """The last checkpoint (unless one of this step exists) and ``summary.json``; the
        portable state goes, since a finished run is read from its records alone."""
        if not checkpoint.has_checkpoint(self.run_dir) or not self.checkpoint_due():
            self.checkpoint()
        summary = self.summary()
        (self.run_dir / layout.SUMMARY).write_text(json.dumps(summary, indent=2))
        portable.remove(self.run_dir)
        return summary

    def summary(self) -> dict[str, Any]:
        """Final evaluation, the primacy-bias phase analysis of both traces, the scrub
        diagnostics after learning starts, overhead fractions."""
        st = self.state
        data = training_rows(read_metrics(self.metrics.path))  # as the report reads the run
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
            "columns": list(self.metrics.columns),
        }
