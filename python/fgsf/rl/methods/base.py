"""The thesis's interventions against the primacy bias, applied around SAC's updates.

- ``sac``: none.
- ``reset`` (Nikishin et al. 2022): every ``reset_every`` environment steps a brand-new agent
  (actor, critics, targets, temperature, optimiser state); the replay buffer is kept. A run
  with priming also resets once when priming ends.
- ``fgsf``: every ``scrub_every`` updates, noise shaped by the diagonal Fisher of that update's
  batch, on the critic, the actor or both, by the noise law of ``--law``: ``relative``,
  ``c (samples · max(F / F̄_layer, floor))^(-1/4)`` with F̄_layer the mean Fisher of the
  weight's layer (each weight and bias tensor), or the thesis's ``absolute``
  ``c (F + damping)^(-1/4)``; ``c = (λσ²)^(1/4)``, capped at ``max_std`` if given. The
  target critics are not scrubbed: they trail the online critic by Polyak averaging
  (τ = 0.005), which passes the scrub on slowly instead of injecting it into the bootstrap
  targets at once. With ``--fisher-structure kfac`` the noise comes from
  Kronecker factors instead (:mod:`fgsf.kronecker`), sampled from the batch of every
  ``kfac_every``-th scrub (EMA over those samples), their roots recomputed right after, the
  noise drawn at every scrub; with ``--lam-schedule adaptive`` λ follows the trace of the Fisher
  each scrub used (:mod:`fgsf.rl.schedule`).
- ``gaussian`` (the thesis's ablation): isotropic noise at the same frequency on the same
  networks, with variance 0.001·|mean of the network's parameters| (§5.4's N(0, 0.001 μ)),
  or the std given by ``noise_std``; with ``noise_match = "fgsf"`` the control that isolates
  the Fisher's shaping: at each scrub, isotropic noise with exactly the expected energy
  Σ std_i² the fgsf scrub would add to that network at that update (same Fisher, law and λ).

By default the noise only adds: nothing pulls the weights back, so ‖θ‖ grows with the count of
scrubs (results/dose). With ``scrub_shrink`` each scrub first scales the network's weights by
√(1 − E/‖θ‖²), E the scrub's expected energy, so that the noise replaces weight energy instead
of piling onto it: E‖θ‖² stays what it was, and the dose per scrub is about E/‖θ‖².

Both noise methods record the statistics of their last scrub of each network and the noise
energy since the previous metrics row (:meth:`Intervention.metrics`; FGSF its λ too). Each method
is registered, with its settings and colour, in :mod:`fgsf.rl.methods.registry`;
:class:`Composite` runs several in one run (``--method reset+fgsf``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Generic, TypeVar

import torch

import fgsf
from fgsf.kernels import LAWS, LawKeywords, ScrubOptions, ScrubStats
from fgsf.kronecker import KroneckerFisher
from fgsf.rl.metrics import NETWORKS
from fgsf.rl.networks import Network
from fgsf.rl.options import Options, at_least, in_range, positive, setting
from fgsf.rl.replay import Batch
from fgsf.rl.sac import Agent, FisherRequest, UpdateResult
from fgsf.rl.schedule import make_schedule

if TYPE_CHECKING:
    from fgsf.rl.config import TrainConfig

__all__ = [
    "Composite",
    "FGSFOptions",
    "FisherScrub",
    "GaussianNoise",
    "GaussianOptions",
    "Intervention",
    "NoOptions",
    "NoiseOptions",
    "Reset",
    "ResetOptions",
    "targeted",
]

SCRUB_TARGETS = ("both", "critic", "actor")
FISHER_STRUCTURES = ("diag", "kfac")
LAM_SCHEDULES = ("constant", "adaptive")
NOISE_MATCHES = ("none", "fgsf")

# The noise law and its constants, chosen by the calibration in README.md ("Choosing the noise
# law"); the absolute law's damping is Golatkar et al.'s.
DEFAULT_LAW = "relative"
DEFAULT_FLOOR = 1e-3
DEFAULT_SAMPLES = 1e7
DEFAULT_DAMPING = 1e-8


@dataclass(frozen=True)
class NoOptions(Options):
    """The settings of a method that has none (``sac``)."""


@dataclass(frozen=True)
class ResetOptions(Options):
    reset_every: int = setting(
        200_000, "environment steps between full agent resets", check=at_least(1)
    )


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
        DEFAULT_LAW,
        "noise law: relative, std = c (samples max(F / layer mean of F, floor))^(-1/4), or "
        "absolute, the thesis's c (F + damping)^(-1/4); c = (lam sigma^2)^(1/4)",
        choices=LAWS,
    )
    floor: float = setting(
        DEFAULT_FLOOR,
        "law relative: lower bound on F / (the layer's mean F); the largest std is "
        "floor^(-1/4) times that at mean F",
    )
    samples: float = setting(
        DEFAULT_SAMPLES,
        "law relative: the layer-mean Fisher counts as that of this many samples: a weight of "
        "mean F gets std c samples^(-1/4)",
    )
    damping: float = setting(
        DEFAULT_DAMPING,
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


P = TypeVar("P", bound=Options)
_FIGURES = ("capped", "std_p10", "std_p50", "std_p90")
Fishers = dict[str, torch.Tensor]  # diagonal Fisher per network name


def _no_replay(size: int) -> Batch:
    raise RuntimeError("this intervention is not bound to a run's replay buffer")


class Intervention(Generic[P]):
    """No intervention (``sac``); the base of the others, each with its settings record
    :attr:`opts` (its :class:`~fgsf.rl.options.Options`) beside the run's config :attr:`cfg`.

    Around each update the trainer asks :meth:`wants_fisher`, passes the update's layer tapes
    to :meth:`fisher` (timed as Fisher time) and its result to :meth:`after_update` (timed as
    scrub time). Every hook runs with the method's own torch and scrub-kernel streams in place
    (seeded from the run's seed, saved in checkpoints), so what a method draws, through torch's
    or the kernel's generator, moves none of the run's streams; :meth:`sample` draws from the
    run's replay buffer (to read activations, say);
    the hooks that re-initialise weights are the networks' own
    (:meth:`fgsf.rl.networks.Network.reinit_layer`, :meth:`~fgsf.rl.networks.Network.reinit_units`).
    """

    # Whether metrics() reads the optimiser steps' Σ‖Δθ‖² (its step_sq), which costs a pass.
    wants_step_norms = False

    def __init__(self, cfg: TrainConfig, opts: P) -> None:
        self.cfg, self.opts = cfg, opts
        self._replay: Callable[[int], Batch] = _no_replay

    def bind(self, replay: Callable[[int], Batch]) -> None:
        """The run gives its ``replay(size)``: transitions drawn uniformly from its buffer by a
        generator of the method's own (saved in checkpoints), so drawing them moves none of
        the run's other streams."""
        self._replay = replay

    def sample(self, size: int) -> Batch:
        """``size`` transitions drawn uniformly from the run's replay buffer."""
        return self._replay(size)

    def wants_fisher(self, update_index: int) -> FisherRequest:
        """The networks whose Fisher update ``update_index`` (1-based) must tape."""
        return FisherRequest()

    def fisher(self, agent: Agent, result: UpdateResult) -> Fishers:
        """The diagonal Fishers this method needs from the update's layer tapes (none here)."""
        return {}

    def after_update(
        self, agent: Agent, result: UpdateResult, fishers: Fishers, update_index: int
    ) -> list[str]:
        """Acts after an update; returns the names of the networks it changed."""
        return []

    def after_env_step(self, agent: Agent, step: int) -> bool:
        """Acts after environment step ``step`` (1-based); True when it reset the agent."""
        return False

    def after_priming(self, agent: Agent) -> bool:
        """Acts once when priming ends; True when it reset the agent."""
        return False

    def metrics(self, step_sq: dict[str, float]) -> dict[str, float]:
        """The values the method records in a metrics row, by name (its columns in
        ``metrics.csv`` and TensorBoard); none here.

        ``step_sq`` holds each network's Σ‖Δθ‖² over the optimiser steps since the previous
        row (the noise methods divide their noise energy by it).
        """
        return {}

    def state_dict(self) -> dict[str, Any]:
        """What a checkpoint must keep for an exact resume (nothing, for most methods)."""
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        pass


class Reset(Intervention[ResetOptions]):
    def after_env_step(self, agent: Agent, step: int) -> bool:
        if step % self.opts.reset_every == 0:
            agent.build()
            return True
        return False

    def after_priming(self, agent: Agent) -> bool:
        """Priming's natural reply: forget what the priming updates fitted (the data stays)."""
        agent.build()
        return True


N = TypeVar("N", bound=NoiseOptions)


def targeted(agent: Agent, which: str) -> dict[str, Network[Any]]:
    """The agent's networks that a target of :data:`SCRUB_TARGETS` names, by name."""
    return {name: net for name, net in agent.networks.items() if which in ("both", name)}


class _Periodic(Intervention[N]):
    """Noise on the networks named by ``--scrub`` every ``scrub_every`` updates."""

    wants_step_norms = True  # the energy columns divide by them

    def __init__(self, cfg: TrainConfig, opts: N) -> None:
        super().__init__(cfg, opts)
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
        Without it, noise only adds, and ‖θ‖ grows as the root of the scrubs' count
        (results/dose: the critic's ‖θ‖ 19 → 1,500 at λ = 1)."""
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


class FisherScrub(_Periodic[FGSFOptions]):
    def __init__(self, cfg: TrainConfig, opts: FGSFOptions) -> None:
        super().__init__(cfg, opts)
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


class GaussianNoise(_Periodic[GaussianOptions]):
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
                # Isotropic noise through the same kernel: power 0 makes every std (λσ²)^(1/4)
                # = std.
                self._shrink(params, std**2 * params.numel())
                stats = fgsf.scrub_(
                    params, torch.zeros_like(params), std**4, power=0.0, damping=1.0, stats=True
                )
            self._record(name, stats)
        return list(self._networks(agent))


class Composite(Intervention[NoOptions]):
    """Several methods in one run (``--method reset+fgsf``), each acting in turn; at most one
    perturbs weights (:func:`~fgsf.rl.methods.registry.parts` checks), so its scrub figures are
    the row's."""

    def __init__(self, cfg: TrainConfig, parts: list[Intervention[Any]]) -> None:
        super().__init__(cfg, NoOptions())
        self.parts = parts
        self.wants_step_norms = any(p.wants_step_norms for p in parts)

    def bind(self, replay: Callable[[int], Batch]) -> None:
        for p in self.parts:
            p.bind(replay)

    def wants_fisher(self, update_index: int) -> FisherRequest:
        asks = [p.wants_fisher(update_index) for p in self.parts]
        return FisherRequest(any(a.critic for a in asks), any(a.actor for a in asks))

    def fisher(self, agent: Agent, result: UpdateResult) -> Fishers:
        return {k: v for p in self.parts for k, v in p.fisher(agent, result).items()}

    def after_update(
        self, agent: Agent, result: UpdateResult, fishers: Fishers, update_index: int
    ) -> list[str]:
        changed: list[str] = []
        for p in self.parts:
            changed += [
                n for n in p.after_update(agent, result, fishers, update_index) if n not in changed
            ]
        return changed

    def after_env_step(self, agent: Agent, step: int) -> bool:
        return any([p.after_env_step(agent, step) for p in self.parts])  # each acts

    def after_priming(self, agent: Agent) -> bool:
        return any([p.after_priming(agent) for p in self.parts])

    def metrics(self, step_sq: dict[str, float]) -> dict[str, float]:
        return {k: v for p in self.parts for k, v in p.metrics(step_sq).items()}

    def state_dict(self) -> dict[str, Any]:
        return {"parts": [p.state_dict() for p in self.parts]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for p, s in zip(self.parts, state.get("parts", []), strict=False):
            p.load_state_dict(s)
