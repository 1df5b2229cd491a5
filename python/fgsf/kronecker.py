"""Kronecker-factored (K-FAC) Fisher of a model's ``nn.Linear`` layers, and the scrub it shapes.

For a layer with input ``a`` (a 1 appended when it has a bias) and per-sample output gradient
``δ``, the Fisher of ``vec([W b])`` is approximated by ``A ⊗ G``, ``A = E[a aᵀ]``,
``G = E[δ δᵀ]`` (Martens & Grosse 2015). Its inverse fourth root is ``A^(-1/4) ⊗ G^(-1/4)``, so
the scrub of the layer is

    N = c · (G + γ_G I)^(-1/4) · E · (A + γ_A I)^(-1/4),   E ~ N(0, I),   c = (λσ²)^(1/4),

whose covariance is ``c² ((A + γ_A I) ⊗ (G + γ_G I))^(-1/2)``. Unlike the diagonal scrub, it
moves weights along the directions the data leaves unconstrained, correlations included.

**Damping split.** The diagonal scrub's ``damping`` γ becomes K-FAC's factored Tikhonov
damping: ``γ_A = π √γ``, ``γ_G = √γ / π`` with ``π = sqrt((Tr A / dim A) / (Tr G / dim G))``.
The damped product is ``A ⊗ G + γ I + γ_A I ⊗ G + γ_G A ⊗ I``: keeping it Kronecker-factored
costs the two cross terms, and π makes them equally large relative to their factors.

**Relative law.** As for the diagonal scrub (:func:`fgsf.scrub_`), the Fisher can shape the
noise while λ alone sets its strength: each factor is divided by its mean eigenvalue and scaled
by √samples, its eigenvalues floored at √(samples · floor), and no damping is added (see
:meth:`KroneckerFisher.refresh_`).

**Cap.** ``max_std`` caps each factor's eigen-roots at ``sqrt(max_std / c)``, so no direction's
std exceeds ``max_std`` — the diagonal scrub's guarantee (a product of two capped roots is at
most ``max_std / c``).

The roots come from faer's self-adjoint eigendecomposition in Rust, in float64, and are
recomputed every ``refresh_every`` scrubs; the noise is drawn at every scrub, in float32,
and added in place on each layer's slice of the flat parameter buffer.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import TypedDict, Unpack

import numpy as np
import torch
from torch import nn

from fgsf import _native
from fgsf.fisher import LayerGrad
from fgsf.flat import parameter_offsets
from fgsf.kernels import (
    LawKeywords,
    ScrubOptions,
    as_numpy,
    batch_weight,
    check_buffers,
    mark_written,
)

__all__ = ["KroneckerFisher"]


@dataclass(frozen=True)
class _Layer:
    name: str
    weight: int  # offset of the [rows, cols] weight in the flat buffer
    bias: int | None
    rows: int
    cols: int

    @property
    def k(self) -> int:
        return self.cols + (self.bias is not None)


class KroneckerState(TypedDict):
    """A :class:`KroneckerFisher`'s checkpointed state: factors, counts, and the roots."""

    A: list[torch.Tensor]
    G: list[torch.Tensor]
    count: int
    scrubs: int
    roots: list[list[torch.Tensor]] | None


class KroneckerFisher:
    """Running K-FAC factors of every ``nn.Linear`` in ``model``.

    Args:
        model: the network; its flat buffer (``fgsf.flatten_parameters(model).params``) holds
            the parameters in ``model.parameters()`` order, which is what the offsets assume.
        decay: EMA decay in [0, 1) of the factors over updates, or None for a running mean.
        refresh_every: scrubs between two recomputations of the roots (1: every scrub).
    """

    def __init__(
        self, model: nn.Module, *, decay: float | None = None, refresh_every: int = 1
    ) -> None:
        _native.check_decay(decay)
        if refresh_every < 1:
            raise ValueError(f"refresh_every must be >= 1, got {refresh_every}")
        offsets, self.numel = parameter_offsets(model)
        self.decay, self.refresh_every = decay, refresh_every
        self.layers: list[_Layer] = []
        self._index: dict[nn.Module, int] = {}
        for name, m in model.named_modules():
            if isinstance(m, nn.Linear):
                self._index[m] = len(self.layers)
                self.layers.append(
                    _Layer(
                        name,
                        offsets[m.weight],
                        None if m.bias is None else offsets[m.bias],
                        m.out_features,
                        m.in_features,
                    )
                )
        if not self.layers:
            raise ValueError("the model has no nn.Linear layer to factor")
        device = next(model.parameters()).device
        self.A = [
            torch.zeros(lay.k, lay.k, dtype=torch.float64, device=device) for lay in self.layers
        ]
        self.G = [
            torch.zeros(lay.rows, lay.rows, dtype=torch.float64, device=device)
            for lay in self.layers
        ]
        self.count = 0
        self.scrubs = 0
        self.roots: list[tuple[torch.Tensor, torch.Tensor]] | None = None

    def update_(self, layers: Sequence[LayerGrad]) -> None:
        """Folds one batch's factors in: ``a`` and ``δ`` of each layer, as ``LayerTape`` gives them.

        Layers of other types (``nn.LayerNorm``) are skipped; every ``nn.Linear`` must be there.
        """
        seen = {m for m, _, _ in layers if m in self._index}
        if len(seen) != len(self.layers):
            missing = [lay.name for m, lay in zip(self._index, self.layers) if m not in seen]
            raise ValueError(f"update_ needs every nn.Linear; missing {missing}")
        w = batch_weight(self.count, self.decay)
        with torch.no_grad():
            for m, a, d in layers:
                i = self._index.get(m)
                if i is None:
                    continue
                if self.layers[i].bias is not None:
                    a = torch.cat([a, torch.ones_like(a[:, :1])], 1)
                # The batch's Gram matrices in float64, as the running factors: a float32 Gram
                # has eigenvalues down to about -n·1e-7·λ_max, which the root's PSD check (at
                # -1e-9·n·λ_max, float64's rounding) refuses; an actor with SB3's log σ head
                # gave one of -3e-3 on cartpole-balance. A factor is one k × k product every
                # kfac_every updates, small beside the update.
                a, d = a.double(), d.double()
                self.A[i].lerp_((a.T @ a) / a.shape[0], w)
                self.G[i].lerp_((d.T @ d) / d.shape[0], w)
        self.count += 1

    def trace(self) -> float:
        """Tr(A ⊗ G) summed over layers: Σ Tr(A)·Tr(G)."""
        return float(sum(a.trace() * g.trace() for a, g in zip(self.A, self.G)))

    def refresh_(
        self, damping: float, cap: float | None, relative: tuple[float, float] | None = None
    ) -> None:
        """Recomputes every layer's two roots (all of them before any is kept).

        Absolute law: damped roots, the damping split between the factors as in K-FAC.
        Relative law ``(floor, samples)``: each factor divided by its mean eigenvalue
        (trace / dimension) times √samples, its eigenvalues raised to at least √(samples·floor):
        the Kronecker product then has mean eigenvalue ``samples`` like the diagonal law's
        ``samples · F / F̄``, and no eigenvalue below ``samples · floor``.
        """
        roots = []
        for lay, a, g in zip(self.layers, self.A, self.G):
            ta, tg = float(a.trace()) / lay.k, float(g.trace()) / lay.rows
            pi = math.sqrt(ta / tg) if ta > 0 and tg > 0 else 1.0
            pair = []
            for which, factor, gamma, mean in (
                ("G", g, math.sqrt(damping) / pi, tg),
                ("A", a, pi * math.sqrt(damping), ta),
            ):
                m, floor = factor.cpu().numpy(), 0.0
                if relative is not None:
                    rel_floor, samples = relative
                    # A factor of no positive mean stays as it is: zero, or refused as not PSD.
                    m = m * (math.sqrt(samples) / mean) if mean > 0 else m
                    gamma, floor = 0.0, math.sqrt(samples * rel_floor)
                try:
                    root = _native.kfac_root(m, gamma, cap, floor)
                except ValueError as e:
                    raise ValueError(
                        f"layer {lay.name!r} ({lay.rows}×{lay.cols}): factor {which}: {e}"
                    ) from None
                pair.append(torch.from_numpy(root.astype(np.float32)).to(factor.device))
            roots.append((pair[0], pair[1]))
        self.roots = roots

    def scrub_(
        self,
        params: torch.Tensor,
        lam: float,
        *,
        seed: int | None = None,
        **law: Unpack[LawKeywords],
    ) -> float:
        """Adds the K-FAC noise to ``params`` (the model's flat buffer) in place; returns
        :meth:`trace`.

        The law's keywords as for :func:`fgsf.scrub_` (:class:`~fgsf.kernels.ScrubOptions`),
        on the factors' eigenvalues (:meth:`refresh_`); the power is the thesis's -1/4. Every
        check (options, buffer, factors) runs before the first write.
        """
        options = ScrubOptions(**law)
        if options.power != -0.25:
            raise ValueError(f"K-FAC's noise takes the power -1/4 only, got {options.power}")
        sigma, damping, max_std = options.sigma, options.damping, options.max_std
        # lam, sigma and max_std as for the diagonal scrub; damping 0 is allowed here, since a
        # singular factor is then refused by its root rather than giving infinite noise.
        replace(options, damping=1.0).check(lam)
        if not (math.isfinite(damping) and damping >= 0):
            raise ValueError(f"damping must be finite and >= 0, got {damping}")
        device = check_buffers({"params": params}, written=("params",))
        if params.numel() != self.numel:
            raise ValueError(f"params has {params.numel()} elements but the model has {self.numel}")
        if self.count == 0:
            raise ValueError("no factors yet: call update_ before scrub_")
        c = (lam * sigma * sigma) ** 0.25
        if c == 0.0:
            return self.trace()
        if self.roots is None or self.scrubs % self.refresh_every == 0:
            self.refresh_(
                damping, None if max_std is None else math.sqrt(max_std / c), options.relative
            )
        self.scrubs += 1
        assert self.roots is not None
        seeds = (
            [_native.next_seed() for _ in self.layers]
            if seed is None
            else np.random.SeedSequence(seed).generate_state(len(self.layers), np.uint64).tolist()
        )
        if device.type == "cpu":
            flat = as_numpy(params)
            for lay, (rg, ra), s in zip(self.layers, self.roots, seeds):
                _native.kfac_scrub_(
                    flat,
                    lay.weight,
                    lay.bias,
                    lay.rows,
                    lay.cols,
                    rg.reshape(-1).numpy(),
                    ra.reshape(-1).numpy(),
                    c,
                    int(s),
                )
            mark_written(params)
        else:
            self._scrub_torch(params, c, seeds)
        return self.trace()

    def _scrub_torch(self, params: torch.Tensor, c: float, seeds: list[int]) -> None:
        """The same noise law on other devices, drawn by torch (not the kernel's stream)."""
        assert self.roots is not None
        gen = torch.Generator(device=params.device)
        with torch.no_grad():
            for lay, (rg, ra), s in zip(self.layers, self.roots, seeds):
                gen.manual_seed(s % 2**63)
                e = torch.randn(lay.rows, lay.k, generator=gen, device=params.device)
                noise = c * (rg @ e @ ra)
                params[lay.weight : lay.weight + lay.rows * lay.cols].add_(
                    noise[:, : lay.cols].reshape(-1)
                )
                if lay.bias is not None:
                    params[lay.bias : lay.bias + lay.rows].add_(noise[:, lay.cols])

    def state_dict(self) -> KroneckerState:
        return {
            "A": [a.clone() for a in self.A],
            "G": [g.clone() for g in self.G],
            "count": self.count,
            "scrubs": self.scrubs,
            "roots": None if self.roots is None else [list(r) for r in self.roots],
        }

    def load_state_dict(self, state: KroneckerState) -> None:
        self.A = [a.clone() for a in state["A"]]
        self.G = [g.clone() for g in state["G"]]
        self.count, self.scrubs = int(state["count"]), int(state["scrubs"])
        roots = state["roots"]
        self.roots = None if roots is None else [(r[0], r[1]) for r in roots]
