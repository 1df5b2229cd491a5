"""K runs trained in one process as one :class:`~fgsf.rl.ensemble.EnsembleSAC`.

Each member is a :class:`~fgsf.rl.train.Trainer` of its own — environment, replay buffer,
generators, intervention, diagnostics, and its own run directory (``config.json``,
``metrics.csv``, checkpoints, ``summary.json``, the format ``fgsf report`` and ``fgsf plot``
read) — whose agent is a :class:`~fgsf.rl.ensemble.MemberAgent`. The ensemble steps the
members in lockstep, stacks their replay batches into one batched update, and gives each member
its own torch and scrub-kernel generators around everything it does (acting, interventions,
resets, checkpoints), so that what one member draws never moves another's streams: a reset or a
divergence in member k leaves the others bit-identical. A member whose loss or weights stop
being finite is stopped and reported; the others go on.

Members checkpoint together, each into its own run directory; resuming loads every member at
the newest step all of them hold (each keeps two), so a SIGKILL in the middle of writing
them loses nothing, and on the CPU every member's ``metrics.csv`` comes out as an uninterrupted
ensemble's.
"""

from __future__ import annotations

import signal
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch

import fgsf
from fgsf.rl import checkpoint
from fgsf.rl.config import TrainConfig
from fgsf.rl.ensemble import EnsembleSAC
from fgsf.rl.replay import Batch
from fgsf.rl.sac import Agent, FisherRequest
from fgsf.rl.train import Trainer, TrainingDiverged, resolve_device

__all__ = ["SHARED", "EnsembleInterrupted", "EnsembleTrainer", "compatible", "resume_step"]

# The settings every member of an ensemble must share: the architecture and optimiser (one
# batched model) and the step schedule (members move in lockstep). Seeds, methods and their
# settings, buffer sizes, evaluation episodes and output folders may differ.
SHARED = (
    "task",
    "steps",
    "replay_ratio",
    "lr",
    "gamma",
    "tau",
    "batch_size",
    "hidden",
    "learning_starts",
    "fisher",
    "eval_every",
    "log_every",
    "checkpoint_every",
    "device",
    "torch_threads",
)


class EnsembleInterrupted(Exception):
    """SIGINT or SIGTERM arrived; every member's checkpoint of the current step was written."""


def compatible(cfgs: list[TrainConfig]) -> None:
    """``ValueError`` naming what keeps ``cfgs`` from training as one ensemble."""
    if not cfgs:
        raise ValueError("an ensemble needs at least one member")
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
    primed = [str(cfg.run_dir()) for cfg in cfgs if cfg.prime_updates]
    if primed:
        raise ValueError(
            f"priming is not supported in ensembles ({', '.join(primed)}); train primed runs "
            "with fgsf train"
        )


def resume_step(cfgs: list[TrainConfig]) -> int | None:
    """The step every member resumes from (the newest checkpoint all of them hold), or None
    when none has a checkpoint; ``ValueError`` when only some have one."""
    held = [set(checkpoint.steps(cfg.run_dir())) for cfg in cfgs]
    if not any(held):
        return None
    if not all(held):
        fresh = [str(c.run_dir()) for c, h in zip(cfgs, held, strict=True) if not h]
        raise ValueError(
            f"some members have no checkpoint ({', '.join(fresh)}) while others do; an "
            "ensemble resumes only members that were trained together"
        )
    common = set.intersection(*held)
    if not common:
        detail = ", ".join(f"{c.run_dir()}: {sorted(h)}" for c, h in zip(cfgs, held, strict=True))
        raise ValueError(f"the members hold no checkpoint of a common step ({detail})")
    return max(common)


class RngState(NamedTuple):
    torch: torch.Tensor
    fgsf: tuple[int, int]
    cuda: torch.Tensor | None


class Generators:
    """Torch's and the scrub kernel's generator states of one member (or of the ensemble's
    update): in place for the length of a ``with`` block, kept when it ends, and the states
    outside the block put back."""

    def __init__(self, device: torch.device) -> None:
        self.cuda = device.type == "cuda"
        self.state = self._current()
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


class Member(Trainer):
    """One member's trainer: a :class:`Trainer` whose agent is row ``k`` of the ensemble."""

    def __init__(
        self,
        cfg: TrainConfig,
        k: int,
        ensemble: Callable[[int, int], EnsembleSAC],
        step: int | None,
    ) -> None:
        self.k, self._ensemble, self._step = k, ensemble, step
        self.shared: Generators | None = None  # the ensemble update's, saved with each member
        super().__init__(cfg, resume=step is not None, progress=False)
        self.generators = Generators(self.device)  # as seeded, or restored, for this member

    def _make_agent(self) -> Agent:
        return self._ensemble(self.env.obs_dim, self.env.act_dim).member(self.k)

    def _load(self) -> dict[str, Any]:
        """The checkpoint of the step every member resumes from."""
        saved = checkpoint.load_latest(self.run_dir, map_location=self.device, step=self._step)
        if "ensemble_rng" not in saved:
            raise checkpoint.CheckpointError(
                f"{self.run_dir} was trained as a single run; resume it with "
                f"fgsf train --resume {self.run_dir}"
            )
        self.saved_ensemble_rng = saved["ensemble_rng"]
        return saved

    def _payload(self) -> dict[str, Any]:
        assert self.shared is not None
        return {**super()._payload(), "ensemble_rng": self.shared.state.torch}


class EnsembleTrainer:
    """Sets up (or resumes) the members ``cfgs`` and trains them together to their steps."""

    def __init__(self, cfgs: list[TrainConfig], *, progress: bool | None = None) -> None:
        for cfg in cfgs:
            cfg.validate()
        compatible(cfgs)
        step = resume_step(cfgs)
        self.cfg, self.progress = cfgs[0], progress
        self.device = resolve_device(self.cfg.device)
        self.size = len(cfgs)
        self.sac: EnsembleSAC | None = None
        self.members: list[Member] = []
        try:
            for k, cfg in enumerate(cfgs):
                self.members.append(Member(cfg, k, self._build, step))
        except BaseException:
            for m in self.members:
                m.close()
            raise
        self.generators = Generators(self.device)
        if step is None:  # the update's own stream, from every member's seed
            seed = np.random.SeedSequence([c.seed for c in cfgs]).generate_state(1)[0]
            with self.generators:
                torch.manual_seed(int(seed))
        else:
            saved = self.members[0].saved_ensemble_rng
            self.generators.state = self.generators.state._replace(torch=saved)
        for m in self.members:
            m.shared = self.generators
        self.live = list(self.members)
        self.diverged: dict[Path, str] = {}
        self._stop_signal: int | None = None

    def _build(self, obs_dim: int, act_dim: int) -> EnsembleSAC:
        """The ensemble model, made when member 0 sets up (it knows the task's dimensions)."""
        if self.sac is None:
            cfg = self.cfg.agent_config()
            self.sac = EnsembleSAC(self.size, obs_dim, act_dim, cfg, self.device)
        return self.sac

    # --- the loop -------------------------------------------------------------------------

    def _stop(self, member: Member, error: TrainingDiverged) -> None:
        """Stops a diverged member: its directory keeps its last good checkpoint."""
        self.live.remove(member)
        self.diverged[member.run_dir] = str(error)
        member.close()

    def _update(self, *, logged: bool) -> None:
        """One batched update of every member, then each live member's intervention."""
        assert self.sac is not None
        requests = []
        for m in self.members:
            m.state.updates += 1
            live = m in self.live
            requests.append(
                m.intervention.wants_fisher(m.state.updates) if live else FisherRequest()
            )
        t0 = time.perf_counter()
        batch = Batch(*(torch.stack(f) for f in zip(*(m._sample() for m in self.members))))
        with self.generators:
            results = self.sac.update(
                batch,
                update_target=self.members[0]._target_due(),
                fisher=requests,
                measure_kl=logged,
            )
        share = (time.perf_counter() - t0) / self.size
        for m, result in zip(self.members, results, strict=True):
            if m in self.live:
                with m.generators:
                    try:
                        m._after_update(result, logged=logged, seconds=share)
                    except TrainingDiverged as e:
                        self._stop(m, e)

    def _checkpoint(self) -> None:
        for m in self.live:
            with m.generators:
                m._checkpoint()
        if self._stop_signal is not None:
            raise EnsembleInterrupted(
                f"stopped by {signal.Signals(self._stop_signal).name} at step "
                f"{self.members[0].state.step}; run the same command again to resume"
            )

    def _on_signal(self, signum: int, _frame: object) -> None:
        self._stop_signal = signum

    def run(self) -> dict[Path, dict[str, Any]]:
        """Trains every member to the steps; returns (and writes) each finished member's
        summary by run directory. Diverged members are in :attr:`diverged`."""
        from tqdm import tqdm

        cfg = self.cfg
        handlers = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        bar = tqdm(
            total=cfg.steps,
            initial=self.members[0].state.step,
            unit="step",
            desc=f"{cfg.task} ensemble of {self.size}",
            disable=None if self.progress is None else not self.progress,
            dynamic_ncols=True,
        )
        try:
            # The live members' step counts are the same at every moment.
            while self.live and self.live[0].state.step < cfg.steps:
                for m in self.live:
                    with m.generators:
                        m._env_step()
                for flags in zip(*(m._updates_due() for m in self.live), strict=True):
                    self._update(logged=flags[0])
                for m in list(self.live):
                    with m.generators:
                        m._end_step(bar)
                bar.update(1)
                if not self.live:
                    break
                if self.live[0]._checkpoint_due() or self._stop_signal is not None:
                    self._checkpoint()
            summaries = {}
            for m in self.live:
                with m.generators:
                    summaries[m.run_dir] = m._finish()
            return summaries
        finally:
            bar.close()
            for m in self.live:
                m.close()
            for s, h in handlers.items():
                signal.signal(s, h)
