"""The one training loop: K runs of one task in lockstep, one :class:`~fgsf.rl.sac.Learner`
updating all their agents at once. ``fgsf train`` is K = 1; ``fgsf ensemble`` and a study's
packs are the same loop with more runs.

Each run (:class:`~fgsf.rl.run.Run`) keeps its own directory, environment, replay buffer,
generators, intervention, diagnostics, metrics and checkpoints; the members' updates are one
batched forward and backward. Since every draw a run makes comes from its own streams, a run's
``metrics.csv`` is the same, apart from the wall-clock ``time_*`` columns, whether it trains
alone or in a pack, in any position (on one thread, on the CPU).

A run whose loss or weights stop being finite is stopped (its directory keeps its last good
checkpoint) and reported in :attr:`Trainer.diverged`; the others go on. SIGINT or SIGTERM
checkpoints every run and raises :class:`RunInterrupted`. Runs checkpoint together; resuming
loads every run at the newest step all of them hold intact (each keeps two), so a SIGKILL in
the middle of writing them, or a corrupted newest checkpoint, loses nothing: on the CPU every
``metrics.csv`` comes out as an uninterrupted run's.
"""

from __future__ import annotations

import signal
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TypeVar

import torch

import fgsf
from fgsf.rl import checkpoint, portable
from fgsf.rl.config import TrainConfig
from fgsf.rl.process import STOPPED_ON_TIME, Deadline
from fgsf.rl.replay import Batch
from fgsf.rl.run import Run, TrainingDiverged
from fgsf.rl.sac import Agent, FisherRequest, Learner

__all__ = [
    "SHARED",
    "RunInterrupted",
    "StoppedOnTime",
    "Trainer",
    "TrainingDiverged",
    "compatible",
    "exit_code",
    "resolve_device",
]

# The settings every run of one learner must share: the architecture and optimiser (one
# batched model) and the step schedule (runs move in lockstep). Seeds, methods and their
# settings, buffer sizes, evaluation episodes and output folders may differ.
SHARED = (
    "task",
    "task_kwargs",
    "steps",
    "replay_ratio",
    "lr",
    "gamma",
    "tau",
    "batch_size",
    "hidden",
    "learning_starts",
    "prime_updates",
    "prime_transitions",
    "fisher",
    "eval_every",
    "log_every",
    "checkpoint_every",
    "device",
    "torch_threads",
)

T = TypeVar("T")


class RunInterrupted(Exception):
    """SIGINT or SIGTERM arrived; every run's checkpoint of the current step was written."""

    def __init__(self, signum: int, step: int, run_dirs: list[Path]) -> None:
        super().__init__(
            f"stopped by {signal.Signals(signum).name} at step {step}; {_again(run_dirs)}"
        )
        self.status = 128 + signum


class StoppedOnTime(RunInterrupted):
    """``--stop-at`` came near; every run's checkpoint and portable state were written."""

    def __init__(self, deadline: Deadline, step: int, run_dirs: list[Path]) -> None:
        Exception.__init__(
            self, f"stopped at step {step} to be done by {deadline}; {_again(run_dirs)}"
        )
        self.status = STOPPED_ON_TIME


def _again(run_dirs: list[Path]) -> str:
    if len(run_dirs) == 1:
        return f"resume with: fgsf train --resume {run_dirs[0]}"
    return "run the same command again to resume"


def exit_code(error: RunInterrupted | None, diverged: bool) -> int:
    """The exit status of ``fgsf train``, ``fgsf ensemble`` and a study's workers alike:
    128 + the signal when stopped by one, 75 when stopped by ``--stop-at``, 1 when a run
    diverged, else 0."""
    if error is not None:
        return error.status
    return 1 if diverged else 0


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device {name}: CUDA is not available on this machine")
    return device


def compatible(cfgs: Sequence[TrainConfig]) -> None:
    """``ValueError`` naming what keeps ``cfgs`` from training in one learner."""
    if not cfgs:
        raise ValueError("a training needs at least one run")
    first = cfgs[0]
    for cfg in cfgs[1:]:
        differ = [k for k in SHARED if getattr(cfg, k) != getattr(first, k)]
        if differ:
            detail = ", ".join(f"{k} {getattr(first, k)!r} vs {getattr(cfg, k)!r}" for k in differ)
            raise ValueError(
                f"{cfg.run_dir()} cannot share an ensemble with {first.run_dir()}: {detail}"
            )
    dirs = [cfg.run_dir() for cfg in cfgs]
    twice = sorted({str(d) for d in dirs if dirs.count(d) > 1})
    if twice:
        raise ValueError(f"two members would write the same run directory: {', '.join(twice)}")


def _held(cfg: TrainConfig) -> set[int]:
    """The steps run ``cfg`` can resume from: its full checkpoints' and its portable state's
    (an unreadable portable state counts only where no full checkpoint is there instead)."""
    held = set(checkpoint.steps(cfg.run_dir()))
    if portable.exists(cfg.run_dir()):
        try:
            held.add(portable.step_of(cfg.run_dir()))
        except portable.PortableError:
            if not held:
                raise
    return held


def resume_steps(cfgs: Sequence[TrainConfig]) -> list[int]:
    """The steps every run holds a checkpoint or portable state of, newest first (empty when
    none holds one); ``ValueError`` when only some runs do, or they hold no step in common."""
    held = [_held(cfg) for cfg in cfgs]
    if not any(held):
        return []
    if not all(held):
        fresh = [str(c.run_dir()) for c, h in zip(cfgs, held, strict=True) if not h]
        raise ValueError(
            f"some members have no checkpoint ({', '.join(fresh)}) while others do; an "
            "ensemble resumes only members that were trained together"
        )
    common = sorted(set.intersection(*held), reverse=True)
    if not common:
        detail = ", ".join(f"{c.run_dir()}: {sorted(h)}" for c, h in zip(cfgs, held, strict=True))
        raise ValueError(f"the members hold no checkpoint of a common step ({detail})")
    return common


def _load(
    cfg: TrainConfig, step: int, device: torch.device, progress: bool | None
) -> dict[str, Any]:
    """Run ``cfg``'s checkpoint of ``step``: the full one where it is there and intact, else
    its portable state's, the replay rebuilt (what the rebuild found under ``"rebuilt"``)."""
    run_dir = cfg.run_dir()
    if step in checkpoint.steps(run_dir):
        try:
            return checkpoint.load(run_dir, map_location=device, step=step)
        except checkpoint.CheckpointError as e:  # damaged, or of the format before
            if not (portable.exists(run_dir) and portable.step_of(run_dir) == step):
                raise
            print(f"fgsf: {e}; rebuilding it from {run_dir / portable.DIR}", file=sys.stderr)
    payload, rebuilt = portable.load(run_dir, cfg.buffer_size, cfg.task, cfg.seed, progress)
    payload["rebuilt"] = rebuilt.as_provenance()
    return payload


def load_checkpoints(
    cfgs: Sequence[TrainConfig], device: torch.device, progress: bool | None = None
) -> list[dict[str, Any]]:
    """Every run's checkpoint of the newest step all of them hold intact, from a full
    checkpoint or a portable state: a corrupted or unreadable one makes every run fall back to
    the previous common step, said on stderr; a checkpoint of another format is refused, not
    fallen back from."""
    candidates = resume_steps(cfgs)
    if not candidates:
        raise checkpoint.CheckpointError(
            f"no checkpoint in {', '.join(str(c.run_dir() / 'checkpoints') for c in cfgs)}"
        )
    for i, step in enumerate(candidates):
        try:
            return [_load(c, step, device, progress) for c in cfgs]
        except checkpoint.CorruptedCheckpoint as e:
            if i + 1 == len(candidates):
                raise
            print(f"fgsf: {e}; resuming from step {candidates[i + 1]} instead", file=sys.stderr)
    raise AssertionError("unreachable: the last candidate raises")


class Trainer:
    """Sets up (or resumes) the runs ``cfgs`` and trains them together to their steps.

    ``resume``: False starts every run (a directory holding one is refused), True resumes
    every run from its checkpoints, None resumes when every run has checkpoints and starts
    when none has. ``stop_at`` (seconds since the epoch): checkpoint every run and raise
    :class:`StoppedOnTime` in time to be done by then.
    """

    def __init__(
        self,
        cfgs: TrainConfig | Sequence[TrainConfig],
        *,
        resume: bool | None = False,
        progress: bool | None = None,
        stop_at: float | None = None,
    ) -> None:
        cfgs = [cfgs] if isinstance(cfgs, TrainConfig) else list(cfgs)
        for cfg in cfgs:
            cfg.validate()
        compatible(cfgs)
        self.cfg, self.progress = cfgs[0], progress
        self.device = resolve_device(self.cfg.device)
        torch.set_num_threads(self.cfg.torch_threads)
        fgsf.set_num_threads(self.cfg.torch_threads)
        saved: list[dict[str, Any] | None] = [None] * len(cfgs)
        if resume or (resume is None and resume_steps(cfgs)):
            saved = list(load_checkpoints(cfgs, self.device, progress))
        self.learner: Learner | None = None
        self.size = len(cfgs)
        self.runs: list[Run] = []
        self.live: list[Run] = []  # the runs still training
        try:
            for cfg, state in zip(cfgs, saved, strict=True):
                self.runs.append(Run(cfg, self._make_agent, self.device, saved=state))
                self.live.append(self.runs[-1])
        except BaseException:
            self.close()
            raise
        self.diverged: dict[Path, str] = {}
        self._batches: dict[int, Batch] = {}  # each run's last batch, which a stopped run keeps
        self._stop_signal: int | None = None
        # 30 s of slack beyond twice the slowest checkpoint of this process.
        self.deadline = Deadline(stop_at, margin=30.0)

    def _make_agent(self, obs_dim: int, act_dim: int) -> Agent:
        """The next run's agent; the learner is made with the first (it knows the task's
        dimensions)."""
        if self.learner is None:
            cfg = self.cfg.agent_config()
            self.learner = Learner(self.size, obs_dim, act_dim, cfg, self.device)
        return self.learner.member(len(self.learner.members))

    @property
    def label(self) -> str:
        """The progress bar's name of the training."""
        if self.size == 1:
            return self.runs[0].label
        return f"{self.cfg.task} ensemble of {self.size}"

    def stop(self, signum: int) -> None:
        """Asks the loop to checkpoint every run and stop, as SIGINT or SIGTERM do."""
        self._stop_signal = signum

    def close(self) -> None:
        """Closes every live run's log and lock (the loop does this itself when it ends)."""
        for r in self.live:
            r.close()
        self.live = []

    # --- the loop -------------------------------------------------------------------------

    def _halt(self, run: Run, error: TrainingDiverged) -> None:
        """Stops a diverged run: its directory keeps its last good checkpoint."""
        self.live.remove(run)
        self.diverged[run.run_dir] = str(error)
        run.close()

    def _each_live(self, call: Callable[[Run], T]) -> list[T]:
        """``call`` on every live run, halting those it finds diverged; what the others gave."""
        out = []
        for r in list(self.live):
            try:
                out.append(call(r))
            except TrainingDiverged as e:
                self._halt(r, e)
        return out

    def _update(self, *, logged: bool, first: int | None = None) -> None:
        """One update of every run's agent, then each live run's intervention."""
        assert self.learner is not None
        requests, target_due = [], False
        for k, r in enumerate(self.runs):
            if r in self.live:
                self._batches[k], request, target_due = r.next_update(first)
            else:  # its row still steps, alone, on its last batch; nobody reads it
                request = FisherRequest()
            requests.append(request)
        batches = [self._batches[k] for k in range(self.size)]
        t0 = time.perf_counter()
        results = self.learner.update(
            batches,
            requests,
            update_target=target_due,
            measure=logged,
            step_norms=any(r.intervention.wants_step_norms for r in self.live),
        )
        share = (time.perf_counter() - t0) / self.size
        for r, result in zip(self.runs, results, strict=True):
            if r in self.live:
                try:
                    r.after_update(result, logged=logged, seconds=share)
                except TrainingDiverged as e:
                    self._halt(r, e)

    def _stopping(self) -> bool:
        return self._stop_signal is not None or self.deadline.due()

    def _checkpoint(self, primed: int | None = None) -> None:
        """Every live run's checkpoint; raises :class:`RunInterrupted` after it when a signal
        came, :class:`StoppedOnTime` when ``stop_at`` is near."""
        t0 = time.monotonic()
        for r in self.live:
            r.checkpoint(primed=primed)
        self.deadline.measured(time.monotonic() - t0)
        step = self.live[0].state.step if self.live else 0
        dirs = [r.run_dir for r in self.runs]
        if self._stop_signal is not None:
            raise RunInterrupted(self._stop_signal, step, dirs)
        if self.deadline.due():
            raise StoppedOnTime(self.deadline, step, dirs)

    def _prime(self, bar: Any) -> None:
        """Priming, when due: at step ``learning_starts``, the updates left of
        ``prime_updates`` on the first ``prime_transitions`` transitions, a metrics row (marked
        ``priming``) every ``log_every`` of them and at the last, a checkpoint every
        ``checkpoint_every``; then the interventions' reply to priming (a reset's reset)."""
        if not self.live or not self.live[0].priming_due():
            return
        cfg = self.cfg
        first = cfg.prime_transitions or cfg.learning_starts
        bar.set_description_str(f"{self.label} priming")  # shown now: priming adds no steps
        while self.live and self.live[0].state.primed < cfg.prime_updates:
            for r in self.live:
                r.state.primed += 1
            primed = self.live[0].state.primed
            done = primed == cfg.prime_updates
            logged = done or primed % cfg.log_every == 0
            self._update(logged=logged, first=first)
            for r in self.live:
                if logged:
                    r.log(priming=True)
                if done:
                    r.after_priming()
            if primed % cfg.checkpoint_every == 0 or self._stopping():
                self._checkpoint(primed=primed)
        bar.set_description_str(self.label, refresh=False)

    def step(self) -> dict[str, float] | None:
        """One environment step of every live run, the updates it owes, its evaluation, metrics
        row and checkpoint when due; returns the first live run's row, if one was written.
        Raises :class:`RunInterrupted` once a stop was asked for or is due, after
        checkpointing."""
        self._each_live(Run.step_env)
        for flags in zip(*(r.updates_due() for r in self.live), strict=True):
            self._update(logged=flags[0])
        rows = self._each_live(Run.end_step)
        if self.live and (self.live[0].checkpoint_due() or self._stopping()):
            self._checkpoint()
        return rows[0] if rows else None

    def run(self) -> dict[Path, dict[str, Any]]:
        """Trains every run to its steps; returns (and writes) each finished run's summary by
        run directory. Diverged runs are in :attr:`diverged`."""
        from tqdm import tqdm

        handlers = {
            s: signal.signal(s, lambda n, _f: self.stop(n)) for s in (signal.SIGINT, signal.SIGTERM)
        }
        # progress None: a bar on a terminal only (tqdm's own rule).
        bar = tqdm(
            total=self.cfg.steps,
            initial=self.runs[0].state.step,
            unit="step",
            desc=self.label,
            disable=None if self.progress is None else not self.progress,
            dynamic_ncols=True,
        )
        try:
            self._prime(bar)  # a run resumed in the middle of priming finishes it first
            # The live runs' step counts are the same at every moment.
            while self.live and self.live[0].state.step < self.cfg.steps:
                row = self.step()
                bar.update(1)
                if row is not None:
                    bar.set_postfix(
                        ret=f"{row['episode_return']:.1f}",
                        eval=f"{row['eval_return']:.1f}",
                        trF=f"{row['trace_critic']:.3g}",
                        refresh=False,
                    )
                self._prime(bar)
            return {r.run_dir: r.finish() for r in self.live}
        finally:
            bar.close()
            self.close()
            for s, h in handlers.items():
                signal.signal(s, h)
