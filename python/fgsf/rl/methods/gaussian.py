"""``gaussian``, the thesis's ablation of ``fgsf``: isotropic noise at the same frequency on the
same networks, with variance 0.001·|mean of the network's parameters| (§5.4's N(0, 0.001 μ)), or
the std given by ``noise_std``; with ``noise_match = "fgsf"`` the control that isolates the
Fisher's shaping: at each injection, isotropic noise with exactly the expected energy Σ std_i²
the fgsf scrub would add to that network at that update (same Fisher, law and λ). What it shares
with FGSF, ``--scrub-shrink`` included, is :mod:`fgsf.rl.methods.noise`'s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

import fgsf
from fgsf.rl.methods.base import Fishers
from fgsf.rl.methods.noise import NOISE_LINE_NAMES, NoiseOptions, PeriodicNoise
from fgsf.rl.methods.registry import Method, register
from fgsf.rl.metrics import SCRUB_HELP
from fgsf.rl.options import positive, setting
from fgsf.rl.sac import Agent, FisherRequest, UpdateResult

__all__ = ["GaussianNoise", "GaussianOptions"]

NOISE_MATCHES = ("none", "fgsf")


@dataclass(frozen=True)
class GaussianOptions(NoiseOptions):
    noise_std: float | None = setting(
        None, "noise std (none: sqrt(0.001 |mean of the network's parameters|))", check=positive
    )
    noise_match: str = setting(
        "none",
        "none, or fgsf: at each scrub isotropic noise with the energy the fgsf scrub (same "
        "Fisher, law and lam) would add",
        choices=NOISE_MATCHES,
    )

    def check(self) -> list[str]:
        both = self.noise_match != "none" and self.noise_std is not None
        mixed = ["--noise-std must be none with --noise-match fgsf (the match sets the std)"]
        return super().check() + (mixed if both else [])


def _add_isotropic_noise_(params: torch.Tensor, std: float) -> fgsf.ScrubStats:
    """N(0, std²) on every weight, drawn by the kernel's stream: the kernel under power 0 (every
    std is (λσ²)^(1/4) = std, whatever the Fisher), so no Fisher shapes it."""
    return fgsf.scrub_(params, torch.zeros_like(params), std**4, power=0.0, damping=1.0, stats=True)


class GaussianNoise(PeriodicNoise[GaussianOptions]):
    @property
    def matched(self) -> bool:
        return self.opts.noise_match == "fgsf"

    def wants_fisher(self, update_index: int) -> FisherRequest:
        return self._request(self.matched and self._due(update_index))

    def _std(self, name: str, params: torch.Tensor, segments: list[int], fishers: Fishers) -> float:
        if self.matched:  # the fgsf scrub's expected energy, spread evenly over the weights
            assert name in fishers, f"the update has no {name} Fisher"
            would = fgsf.scrub_stats(
                fishers[name], self.opts.lam, segments=segments, **self.opts.law_options()
            )
            return math.sqrt(would.energy / params.numel())
        if self.opts.noise_std is not None:
            return self.opts.noise_std
        return math.sqrt(0.001 * abs(float(params.mean(dtype=torch.float64))))

    def after_update(
        self, agent: Agent, result: UpdateResult, fishers: Fishers, update_index: int
    ) -> list[str]:
        if not self._due(update_index):
            return []
        for name, net in self._networks(agent).items():
            with net.flat.editing() as params:
                std = self._std(name, params, net.flat.segments(), fishers)
                self._shrink(params, std**2 * params.numel())
                stats = _add_isotropic_noise_(params, std)
            self._record(name, stats)
        return list(self._networks(agent))


register(
    Method(
        "gaussian",
        GaussianNoise,
        "isotropic noise every --scrub-every updates (§5.4), "
        "or of FGSF's energy (--noise-match fgsf)",
        options=GaussianOptions,
        perturbs=True,
        colour="#6a3d9a",
        width=1.2,
        columns=SCRUB_HELP,
        knobs={"lam": "λ"},
        line_names={
            **NOISE_LINE_NAMES,
            "noise_match": lambda m: None if m in (None, "none") else f"matched to {m}",
        },
        controls=("noise_match",),
        control_of=lambda o: None if o["noise_match"] == "none" else (o["noise_match"], {}),
    )
)
