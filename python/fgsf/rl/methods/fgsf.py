"""``fgsf``, the thesis's method: every ``scrub_every`` updates, noise shaped by the diagonal
Fisher of that update's batch, on the critic, the actor or both, by the noise law of ``--law``:
``relative``, ``c (samples · max(F / F̄_layer, floor))^(-1/4)`` with F̄_layer the mean Fisher of
the weight's layer (each weight and bias tensor), or the thesis's ``absolute``
``c (F + damping)^(-1/4)``; ``c = (λσ²)^(1/4)``, capped at ``max_std`` if given. The target
critics are not scrubbed: they trail the online critic by Polyak averaging (τ = 0.005), which
passes the scrub on slowly instead of injecting it into the bootstrap targets at once. With
``--fisher-structure kfac`` the noise comes from Kronecker factors instead
(:mod:`fgsf.kronecker`), sampled from the batch of every ``kfac_every``-th scrub (EMA over
those samples), their roots recomputed right after, the noise drawn at every scrub; with
``--lam-schedule adaptive`` λ follows the trace of the Fisher each scrub used
(:mod:`fgsf.rl.schedule`). What it shares with its Gaussian control, ``--scrub-shrink``
included, is :mod:`fgsf.rl.methods.noise`'s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import fgsf
from fgsf.kronecker import KroneckerFisher
from fgsf.rl.methods.base import Fishers, RunContext
from fgsf.rl.methods.noise import NOISE_LINE_NAMES, NoiseOptions, PeriodicNoise
from fgsf.rl.methods.registry import Method, register
from fgsf.rl.metrics import SCRUB_HELP
from fgsf.rl.networks import Network
from fgsf.rl.options import at_least, in_range, setting
from fgsf.rl.sac import Agent, FisherRequest, UpdateResult
from fgsf.rl.schedule import make_schedule

__all__ = ["FGSFOptions", "FisherScrub"]

FISHER_STRUCTURES = ("diag", "kfac")
LAM_SCHEDULES = ("constant", "adaptive")


@dataclass(frozen=True)
class FGSFOptions(NoiseOptions):
    fisher_structure: str = setting(
        "diag",
        "the Fisher that shapes the noise: diag (per weight) or kfac (Kronecker-factored per "
        "nn.Linear)",
        choices=FISHER_STRUCTURES,
    )
    kfac_every: int = setting(
        20,
        "fisher structure kfac: scrubs between two samples of the factors (and "
        "recomputations of their inverse fourth roots); noise every scrub",
        check=at_least(1),
    )
    kfac_decay: float | None = setting(
        0.9,
        "fisher structure kfac: EMA decay of the factors over their samples (none: running mean)",
        check=in_range(0.0, 1.0),
    )
    lam_schedule: str = setting(
        "constant",
        "constant lambda, or adaptive (follows the Fisher-trace phases, see fgsf.rl.schedule)",
        choices=LAM_SCHEDULES,
    )

    def check(self) -> list[str]:
        kfac_shrink = self.scrub_shrink and self.fisher_structure == "kfac"
        return super().check() + (
            ["--scrub-shrink needs --fisher-structure diag (kfac has no expected energy)"]
            if kfac_shrink
            else []
        )


class FisherScrub(PeriodicNoise[FGSFOptions]):
    def __init__(self, context: RunContext, opts: FGSFOptions) -> None:
        super().__init__(context, opts)
        self.schedule = make_schedule(opts.lam_schedule, opts.lam)
        self.kfac: dict[str, KroneckerFisher] = {}
        self._kfac_state: dict[str, Any] = {}  # restored before the networks are seen

    @property
    def lam(self) -> float:
        """The forgetting strength in force."""
        return self.schedule.lam

    def metrics(self, step_sq: dict[str, float]) -> dict[str, float]:
        return {"lam": self.lam, **super().metrics(step_sq)}

    def _scrub_index(self, update_index: int) -> int:
        """0-based index of the scrub at a due update (scrub k+1 is update (k+1)·scrub_every)."""
        return update_index // self.opts.scrub_every - 1

    def _samples_factors(self, update_index: int) -> bool:
        """K-FAC: whether this update's scrub refreshes the factors and their roots; it is
        every ``kfac_every``-th scrub, counting from the first."""
        return self._scrub_index(update_index) % self.opts.kfac_every == 0

    @property
    def _kfac(self) -> bool:
        return self.opts.fisher_structure == "kfac"

    def wants_fisher(self, update_index: int) -> FisherRequest:
        due = self._due(update_index)
        if due and self._kfac:
            due = self._samples_factors(update_index)  # the other scrubs reuse the roots
        return self._request(due)

    def fisher(self, agent: Agent, result: UpdateResult) -> Fishers:
        return {} if self._kfac else super().fisher(agent, result)  # K-FAC uses the layers

    def _kronecker(self, net: Network, name: str) -> KroneckerFisher:
        if name not in self.kfac:
            kf = KroneckerFisher(
                net.module, decay=self.opts.kfac_decay, refresh_every=self.opts.kfac_every
            )
            if name in self._kfac_state:
                kf.load_state_dict(self._kfac_state.pop(name))
            self.kfac[name] = kf
        return self.kfac[name]

    def after_update(
        self, agent: Agent, result: UpdateResult, fishers: Fishers, update_index: int
    ) -> list[str]:
        if not self._due(update_index):
            return []
        opts, lam = self.opts, self.schedule.lam
        traces = {}
        fresh = self._samples_factors(update_index)
        for name, net in self._networks(agent).items():
            if self._kfac:
                kf = self._kronecker(net, name)
                assert kf.scrubs == self._scrub_index(update_index), "scrubs out of step"
                if fresh:
                    layers = result.networks[name].layers
                    assert layers is not None, f"update {update_index} did not tape the {name}"
                    kf.update_(layers)  # roots follow in this scrub_ (refresh_every = kfac_every)
                with net.flat.editing() as params:
                    traces[name] = kf.scrub_(params, lam, **opts.law_options())
                continue
            assert name in fishers, f"update {update_index} has no {name} Fisher"
            segments = net.flat.segments()
            with net.flat.editing() as params:
                if opts.scrub_shrink:
                    would = fgsf.scrub_stats(
                        fishers[name], lam, segments=segments, **opts.law_options()
                    )
                    self._shrink(params, would.energy)
                stats = fgsf.scrub_(
                    params, fishers[name], lam, segments=segments, stats=True, **opts.law_options()
                )
            self._record(name, stats)
            traces[name] = stats.trace
        if fresh or not self._kfac:  # K-FAC's trace changes only when its factors do
            self.schedule.observe(traces.get("critic", traces.get("actor", math.nan)))
        return list(self._networks(agent))

    def state_dict(self) -> dict[str, Any]:
        kfac = {name: kf.state_dict() for name, kf in self.kfac.items()}
        return {
            **super().state_dict(),
            "schedule": self.schedule.state_dict(),
            "kfac": {**self._kfac_state, **kfac},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state:
            super().load_state_dict(state)
            self.schedule.load_state_dict(state["schedule"])
            self.kfac, self._kfac_state = {}, dict(state["kfac"])


register(
    Method(
        "fgsf",
        FisherScrub,
        "Fisher-shaped noise every --scrub-every updates",
        options=FGSFOptions,
        perturbs=True,
        colour="#d62728",
        width=1.6,
        columns={
            "lam": "the forgetting strength λ in force (it follows --lam-schedule)",
            **SCRUB_HELP,
        },
        knobs={"lam": "λ"},
        line_names=NOISE_LINE_NAMES,
    )
)
