"""FGSF in anyone's training loop, in three lines::

    scrubber = fgsf.Scrubber([actor, critic], lam=5e-7, every=10, seed=0)
    ...
    optimizer.step()
    scrubber.step()  # after each optimiser step: books the Fisher, scrubs every 10th

What it does, and what it leaves alone on purpose:

- It flattens each module's parameters once (:func:`fgsf.flatten_parameters`, which keeps the
  ``nn.Parameter`` objects, so an optimiser made before or after steps the same ones).
- Each :meth:`Scrubber.step` adds the square of the gradient now in ``.grad`` to a running
  mean (the batch-mean gradient's square: a cheap empirical Fisher; the relative law reads
  its shape, not its scale), or the squared per-sample gradients given to it
  (``grads_sq``, e.g. from :func:`fgsf.fisher.sum_grad_squared`). Every ``every`` steps it
  scrubs each module with the mean since the last scrub, by the recommended law (relative,
  per parameter tensor), and starts a new mean.
- Its noise comes from a stream of its own, seeded by ``seed`` and the scrub's number, so it
  draws nothing from torch's or the package's generators, and two scrubbers in two threads
  give the same numbers in any order.
- It does not touch the optimiser's state: Adam's moments describe the loss surface, which
  the noise does not change, and resetting them would be a second intervention (the
  thesis's FGSF does not). Nor target networks: they trail the online network by Polyak
  averaging and take the noise in slowly, rather than at once into the bootstrap targets.
  Pass only the online networks.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Unpack

import numpy as np
import torch
from torch import nn

from fgsf.flat import FlatParameters, flatten_parameters
from fgsf.kernels import LawKeywords, ScrubOptions, ScrubStats, scrub_

__all__ = ["Scrubber"]


def _gradient(flat: FlatParameters, module: nn.Module) -> torch.Tensor:
    """The module's gradient as one vector: the flat buffer itself while every ``.grad`` is a
    view of it, else gathered (after ``zero_grad()``'s default replaced them; no grad: 0)."""
    try:
        return flat.grads.reshape(-1)
    except RuntimeError:
        return torch.cat(
            [
                torch.zeros(p.numel(), device=p.device)
                if p.grad is None
                else p.grad.detach().reshape(-1)
                for p in module.parameters()
            ]
        )


class Scrubber:
    """Scrubs ``modules`` every ``every`` calls of :meth:`step` with strength ``lam``.

    Args:
        modules: the networks to scrub (one module or several; the online ones only).
        lam: forgetting strength, >= 0; 5e-7 is the thesis's.
        every: optimiser steps between two scrubs, >= 1.
        seed: the scrubber's own noise stream.
        **law: the noise law's constants (:class:`fgsf.ScrubOptions`); the defaults are the
            recommended law. ``segments`` is set per module (each parameter tensor apart).

    Raises:
        ValueError: naming a bad ``lam``, ``every`` or law constant, before anything changes.
    """

    def __init__(
        self,
        modules: nn.Module | Sequence[nn.Module],
        *,
        lam: float = 5e-7,
        every: int = 10,
        seed: int = 0,
        **law: Unpack[LawKeywords],
    ) -> None:
        self.modules = [modules] if isinstance(modules, nn.Module) else list(modules)
        if not self.modules:
            raise ValueError("a Scrubber needs at least one module")
        if isinstance(every, bool) or not isinstance(every, int) or every < 1:
            raise ValueError(f"every must be an int >= 1, got {every!r}")
        ScrubOptions(**law).check(lam)
        self.lam, self.every, self.seed, self.law = float(lam), every, int(seed), law
        self.flats = [flatten_parameters(m) for m in self.modules]
        self.sums = [torch.zeros(f.numel, device=f.params.device) for f in self.flats]
        self.steps = 0  # calls of step()
        self.booked = 0  # Fisher batches in the current mean

    def step(self, grads_sq: Sequence[torch.Tensor] | None = None) -> list[ScrubStats] | None:
        """Books this step's Fisher (from ``.grad``, or ``grads_sq``: one flat squared-gradient
        vector per module), and on every ``every``-th call scrubs; returns each module's
        :class:`fgsf.ScrubStats` when it scrubbed, else None."""
        if grads_sq is not None and len(grads_sq) != len(self.flats):
            raise ValueError(f"grads_sq has {len(grads_sq)} entries for {len(self.flats)} modules")
        with torch.no_grad():
            for k, (flat, module) in enumerate(zip(self.flats, self.modules)):
                if grads_sq is None:
                    self.sums[k].addcmul_(g := _gradient(flat, module), g)
                elif grads_sq[k].shape != (flat.numel,):
                    raise ValueError(
                        f"grads_sq[{k}] has shape {tuple(grads_sq[k].shape)}; module {k} has "
                        f"{flat.numel} parameters"
                    )
                else:
                    self.sums[k].add_(grads_sq[k])
        self.booked += 1
        self.steps += 1
        if self.steps % self.every:
            return None
        scrub = self.steps // self.every
        out = []
        for k, flat in enumerate(self.flats):
            stream = int(np.random.SeedSequence([self.seed, scrub, k]).generate_state(1)[0])
            fisher = self.sums[k].div_(self.booked)
            with flat.editing() as params:
                out.append(
                    scrub_(
                        params,
                        fisher,
                        self.lam,
                        segments=flat.segments(),
                        seed=stream,
                        stats=True,
                        **self.law,
                    )
                )
            fisher.zero_()
        self.booked = 0
        return out

    def state_dict(self) -> dict[str, Any]:
        """What a checkpoint of the user's needs to resume the scrubber exactly."""
        return {"steps": self.steps, "booked": self.booked, "sums": [s.clone() for s in self.sums]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        sums = state["sums"]
        if len(sums) != len(self.sums) or any(s.shape != t.shape for s, t in zip(sums, self.sums)):
            raise ValueError("the state is of a scrubber of other modules")
        self.steps, self.booked = int(state["steps"]), int(state["booked"])
        for mine, saved in zip(self.sums, sums):
            mine.copy_(saved)
