"""What the two noise methods share (``fgsf`` and its ``gaussian`` control): their settings
record :class:`NoiseOptions` (when, where, how much, and the noise law, whose energy the
energy-matched Gaussian computes too) and their base :class:`PeriodicNoise`.

An injection is one draw of noise onto a network; FGSF's is a scrub (Fisher-shaped), the
Gaussian's is not, though both keep the ``--scrub-*`` flags and ``scrub_*`` columns they share.
By default the noise only adds: nothing pulls the weights back, so ‖θ‖ grows with the count of
injections. With ``scrub_shrink`` each injection first scales the network's weights by
√(1 − E/‖θ‖²), E the injection's expected energy, so that the noise replaces weight energy
instead of piling onto it: E‖θ‖² stays what it was, and the dose per injection is about E/‖θ‖².

Both noise methods record the statistics of their last injection into each network and the
noise energy since the previous metrics row (:meth:`PeriodicNoise.metrics`; FGSF its λ too).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, TypeVar

import torch

from fgsf.kernels import LAWS, LawKeywords, ScrubOptions, ScrubStats
from fgsf.rl.methods.base import SCRUB_TARGETS, Fishers, Intervention, RunContext, targeted
from fgsf.rl.metrics import NETWORKS
from fgsf.rl.networks import Network
from fgsf.rl.options import Options, at_least, positive, setting
from fgsf.rl.sac import Agent, FisherRequest, UpdateResult

__all__ = ["NOISE_LINE_NAMES", "NoiseOptions", "PeriodicNoise"]

# How a dose figure's line names the noise methods' shared settings (Method.line_names).
NOISE_LINE_NAMES = {"scrub_shrink": lambda on: "shrink" if on else None}

# The noise law and its constants are the kernel's defaults (fgsf.ScrubOptions), the law the
# research notes chose; the absolute law's damping is Golatkar et al.'s.
_KERNEL = ScrubOptions()
_FIGURES = ("capped", "std_p10", "std_p50", "std_p90")


@dataclass(frozen=True)
class NoiseOptions(Options):
    """What both noise methods (FGSF and its Gaussian control) share: when, where, how much,
    and the noise law (the Gaussian's energy-matched control computes FGSF's energy)."""

    scrub_every: int = setting(10, "updates between two noise injections", check=at_least(1))
    scrub: str = setting(
        "both", "networks to scrub: " + ", ".join(SCRUB_TARGETS), choices=SCRUB_TARGETS
    )
    lam: float = setting(5e-7, "forgetting strength lambda")
    sigma: float = setting(1.0, "sigma of the scrub, enters as (lam sigma^2)^(1/4)")
    law: str = setting(
        _KERNEL.law,
        "noise law: relative, std = c (samples max(F / layer mean of F, floor))^(-1/4), or "
        "absolute, the thesis's c (F + damping)^(-1/4); c = (lam sigma^2)^(1/4)",
        choices=LAWS,
    )
    floor: float = setting(
        _KERNEL.floor,
        "law relative: lower bound on F / (the layer's mean F); the largest std is "
        "floor^(-1/4) times that at mean F",
    )
    samples: float = setting(
        _KERNEL.samples,
        "law relative: the layer-mean Fisher counts as that of this many samples: a weight of "
        "mean F gets std c samples^(-1/4)",
    )
    damping: float = setting(
        _KERNEL.damping,
        "law absolute: added to every Fisher entry (kfac: split between the two factors)",
    )
    max_std: float | None = setting(
        None, "cap on the per-weight noise std (none: no cap)", check=positive
    )
    scrub_shrink: bool = setting(
        False,
        "before each scrub, shrink the network's weights by sqrt(1 - E / |theta|^2), E the "
        "scrub's expected energy, so that the noise replaces weight energy instead of adding "
        "to it (diag Fisher only)",
    )

    def law_options(self) -> LawKeywords:
        """The keywords of :func:`fgsf.scrub_` that this noise law takes."""
        return {
            "sigma": self.sigma,
            "damping": self.damping,
            "max_std": self.max_std,
            "law": self.law,
            "floor": self.floor,
            "samples": self.samples,
        }

    def check(self) -> list[str]:
        try:
            ScrubOptions(**self.law_options()).check(self.lam)
        except ValueError as e:
            return [f"scrub settings: {e}"]
        return []


N = TypeVar("N", bound=NoiseOptions)


class PeriodicNoise(Intervention[N]):
    """Noise on the networks named by ``--scrub`` every ``scrub_every`` updates."""

    wants_step_norms = True  # the energy columns divide by them

    def __init__(self, context: RunContext, opts: N) -> None:
        super().__init__(context, opts)
        # Per network: the figures of its last scrub, and the noise energy since the last row.
        self.last: dict[str, dict[str, float]] = {}
        self.energy = dict.fromkeys(NETWORKS, 0.0)

    def _networks(self, agent: Agent) -> dict[str, Network]:
        return targeted(agent, self.opts.scrub)

    def fisher(self, agent: Agent, result: UpdateResult) -> Fishers:
        """The diagonal Fisher (batch mean) of every network the update taped."""
        return {
            name: agent.networks[name].diagonal_fisher(update.layers)
            for name, update in result.networks.items()
            if update.layers is not None
        }

    def _request(self, due: bool) -> FisherRequest:
        scrub = self.opts.scrub
        return FisherRequest(due and scrub != "actor", due and scrub != "critic")

    def _due(self, update_index: int) -> bool:
        return update_index % self.opts.scrub_every == 0

    def _shrink(self, params: torch.Tensor, energy: float) -> None:
        """With ``scrub_shrink``: scales ``params`` so that, after noise of expected energy
        ``energy``, E‖θ‖² is what it was (all weights zeroed where the noise outweighs them).
        Without it, noise only adds, and ‖θ‖ grows as the root of the injections' count
        (measured in ``results/dose/README.md``)."""
        if self.opts.scrub_shrink:
            norm_sq = float(params.pow(2).sum(dtype=torch.float64))
            params.mul_(math.sqrt(max(0.0, 1.0 - energy / norm_sq)) if norm_sq > 0 else 0.0)

    def _record(self, network: str, stats: ScrubStats) -> None:
        self.last[network] = {
            "capped": stats.capped_fraction,
            "std_p10": stats.std_quantile(0.1),
            "std_p50": stats.std_quantile(0.5),
            "std_p90": stats.std_quantile(0.9),
        }
        self.energy[network] += stats.energy

    def metrics(self, step_sq: dict[str, float]) -> dict[str, float]:
        """The ``scrub_*`` figures of each network's last scrub, and its noise energy since the
        previous row over its optimiser steps' (NaN before its first scrub)."""
        row = {}
        for net in NETWORKS:
            last = self.last.get(net, {})
            for k in _FIGURES:
                row[f"scrub_{k}_{net}"] = last.get(k, math.nan)
            scrubbed = net in self.last
            row[f"scrub_energy_{net}"] = (
                self.energy[net] / step_sq[net] if scrubbed and step_sq[net] > 0 else math.nan
            )
        self.energy = dict.fromkeys(NETWORKS, 0.0)
        return row

    def state_dict(self) -> dict[str, Any]:
        return {"last": self.last, "energy": self.energy}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state:
            self.last = dict(state["last"])
            self.energy = dict(state["energy"])
