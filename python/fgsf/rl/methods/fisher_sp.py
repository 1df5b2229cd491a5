"""``fisher-sp``: Shrink & Perturb whose strength per weight follows the diagonal Fisher, the
thesis's selective forgetting in the form the field shows to work (beyond both).

Every ``sp_every`` updates each chosen network moves toward a fresh draw θ_fresh (the same
draw :class:`~fgsf.rl.methods.shrink_perturb.ShrinkPerturb` makes) with a strength s_i of its own:

    θ_i ← (α + (1 − s_i)(1 − α)) θ_i + p s_i θ_fresh,i

which is (1 − s_i (1 − α)) θ_i + s_i p θ_fresh,i written so that s_i = 1 gives α and p exactly:
with s ≡ 1 it is ``shrink-perturb`` bit for bit. Within each weight or bias tensor,
s_i ∝ x_i^power with x_i = max(F_i / F̄, floor) (FGSF's relative law: power −1/4 by default,
so the weights the data barely constrains are forgotten most, and the floor bounds dead ones),
normalised to mean 1. Every coefficient stays in [0, 1] when s_i ≤ s_max = min(1 / (1 − α),
1 / p); the clip keeps the mean by water-filling: the values above s_max are set to it and the
rest scaled up until the tensor's mean is 1 again, repeated until none passes s_max (s_max ≥ 1,
so s ≡ 1 is always feasible). The target critic takes the same coefficients and draw.

The Fisher is measured when the method acts, on ``sp_fisher_batch`` replay transitions drawn by
the method's own generator (the harness's per-sample Fisher of the current weights, critic and
actor), not accumulated over the updates before: the method acts every ``sp_every`` (10⁴)
updates, so an accumulated Fisher would need a taped backward pass at every update (FGSF's
15–20% overhead) for one use, and would mix the Fisher of weights long since changed.

Controls, as ``--sp-select``: ``inverse`` (power negated: forget the pinned weights) and
``shuffled`` (the ``fisher`` strengths permuted within each tensor by the method's torch
stream: the same distribution of s, no relation to the Fisher).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from fgsf.rl.methods.base import RunContext, fresh_weights
from fgsf.rl.methods.registry import Method, register
from fgsf.rl.methods.shrink_perturb import ShrinkPerturb, ShrinkPerturbOptions, shrink_perturb
from fgsf.rl.networks import Network
from fgsf.rl.options import at_least, in_range, setting
from fgsf.rl.sac import Agent

__all__ = ["SELECTIONS", "FisherSPOptions", "FisherShrinkPerturb", "s_max", "strengths"]

SELECTIONS = ("fisher", "inverse", "shuffled")


@dataclass(frozen=True)
class FisherSPOptions(ShrinkPerturbOptions):
    sp_select: str = setting(
        "fisher",
        "how each weight's strength s is chosen: fisher (s ∝ (F/F̄)^power), inverse (the power "
        "negated), shuffled (fisher's s permuted within each tensor)",
        choices=SELECTIONS,
    )
    sp_power: float = setting(
        -0.25,
        "exponent of F_i / F̄ in each weight's strength s, in [-1, 1]: FGSF's law's exponents "
        "and their negations (a larger |power| overflows s at the floor)",
        check=in_range(-1.0, 1.0, closed="[]"),
    )
    sp_floor: float = setting(
        1e-3,
        "floor of F_i / F̄ (as FGSF's relative law), in [1e-12, 1] (F / F̄ averages 1): bounds "
        "the s of dead weights, whose F is 0 (no floor would make it infinite)",
        check=in_range(1e-12, 1.0, closed="[]"),
    )
    sp_fisher_batch: int = setting(
        256, "replay transitions the Fisher is measured on, each time the method acts",
        check=at_least(1),
    )  # fmt: skip


def _water_fill(s: torch.Tensor, cap: float) -> torch.Tensor:
    """``s`` (mean 1) clipped to ``cap`` ≥ 1 with its mean kept: the unclipped values scaled."""
    while bool((s > cap).any()):
        over = s >= cap
        s = torch.where(over, torch.full_like(s, cap), s)
        free = s[~over]
        room = s.numel() - cap * int(over.sum())  # what the unclipped values must sum to
        s[~over] = free * (room / float(free.sum())) if free.numel() else free
    return s


def s_max(opts: FisherSPOptions) -> float:
    """The largest strength that keeps both coefficients in [0, 1]: min(1/(1 − α), 1/p)."""
    return min(
        1.0 / (1.0 - opts.sp_alpha) if opts.sp_alpha < 1 else float("inf"),
        1.0 / opts.sp_perturb if opts.sp_perturb > 0 else float("inf"),
    )


@torch.no_grad()
def strengths(fisher: torch.Tensor, segments: list[int], opts: FisherSPOptions) -> torch.Tensor:
    """Each weight's strength s (parameter order): per tensor ``segments`` (each one's end),
    x^power normalised to mean 1 and water-filled to :func:`s_max`; float32."""
    power = opts.sp_power if opts.sp_select != "inverse" else -opts.sp_power
    cap = s_max(opts)
    out = torch.empty_like(fisher)
    start = 0
    for end in segments:
        f = fisher[start:end].double()
        mean = float(f.mean())
        x = (f / mean).clamp_min(opts.sp_floor) if mean > 0 else torch.ones_like(f)
        s = x.pow(power)
        s = _water_fill(s / s.mean(), cap)
        if opts.sp_select == "shuffled":
            s = s[torch.randperm(s.numel())]
        out[start:end] = s.float()
        start = end
    return out


class FisherShrinkPerturb(ShrinkPerturb):
    """``fisher-sp`` (module docstring); ``sp_applied`` and the fraction of weights at s_max."""

    opts: FisherSPOptions

    def __init__(self, context: RunContext, opts: FisherSPOptions) -> None:
        super().__init__(context, opts)
        self.capped = float("nan")  # the fraction of s at s_max, at the last application

    def apply(self, agent: Agent, changed: dict[str, Network[Any]]) -> None:
        drawn = {name: fresh_weights(net) for name, net in changed.items()}  # as S&P draws
        batch = self.sample(self.opts.sp_fisher_batch)
        with torch.enable_grad():  # the per-sample gradients (S&P acts under no_grad)
            measured = dict(zip(("critic", "actor"), agent.fisher(batch), strict=True))
        alpha, p = self.opts.sp_alpha, self.opts.sp_perturb
        cap, capped, total = s_max(self.opts), 0, 0
        for name, net in changed.items():
            s = strengths(measured[name], net.flat.segments(), self.opts)
            shrink = alpha + (1.0 - s) * (1.0 - alpha)  # α exactly where s is 1
            shrink_perturb(net, shrink, s * drawn[name], p)
            capped += int((s >= cap * (1 - 1e-6)).sum())
            total += s.numel()
        self.capped = capped / total

    def metrics(self, step_sq: dict[str, float]) -> dict[str, float]:
        return {**super().metrics(step_sq), "sp_capped": self.capped}

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "capped": self.capped}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.capped = float(state.get("capped", float("nan")))


register(
    Method(
        "fisher-sp",
        FisherShrinkPerturb,
        "ours: Shrink & Perturb with a strength per weight from the diagonal Fisher, "
        "s ∝ (F/F̄)^power (--sp-select inverse, shuffled: the controls)",
        options=FisherSPOptions,
        colour="#1f4e9e",  # dark blue: apart from SAC's gold, whose bands it sits in
        width=1.4,
        columns={
            "sp_applied": "shrink-and-perturbs so far",
            "sp_capped": "the fraction of weights whose strength s was clipped to "
            "min(1/(1 - alpha), 1/p), at the last application",
        },
        knobs={"sp_alpha": "α", "sp_perturb": "p"},
        line_names={"sp_select": lambda s: None if s in (None, "fisher") else str(s)},
        controls=("sp_select",),
        control_of=lambda o: (
            None if o["sp_select"] == "fisher" else ("fisher-sp", {"sp_select": "fisher"})
        ),
    )
)
