"""The accumulated diagonal Fisher of one network, between scrubs."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Unpack

import torch

from fgsf import _native
from fgsf.kernels import (
    Buffer,
    LawKeywords,
    ScrubOptions,
    ScrubStats,
    _segment_ends,
    _stats,
    as_numpy,
    batch_weight,
    check_buffers,
    check_entries_torch,
    mark_written,
    resolve_seed,
    scrub_,
    scrub_torch_,
)

__all__ = ["DiagonalFisher"]


class DiagonalFisher:
    """Running estimate of a network's diagonal Fisher, from batches of squared gradients.

    With ``decay=None`` the estimate is the mean of every batch since the last reset; otherwise
    an exponential moving average ``F = decay * F + (1 - decay) * g``. Either way the first batch
    after a reset replaces the buffer, so an EMA carries no bias from its zero start.

    Args:
        numel: number of parameters (``FlatParameters.numel``).
        decay: EMA decay in [0, 1), or None for a running mean.
        device: where the buffer lives; CPU uses the Rust kernels, anything else torch.
    """

    def __init__(
        self, numel: int, *, decay: float | None = None, device: torch.device | str = "cpu"
    ) -> None:
        if isinstance(numel, bool) or not isinstance(numel, int) or numel < 0:
            raise ValueError(f"numel must be an int >= 0, got {numel!r}")
        _native.check_decay(decay)
        self._decay = decay
        self._fisher = torch.zeros(numel, dtype=torch.float32, device=device)
        self._count = 0

    @property
    def fisher(self) -> torch.Tensor:
        """The Fisher buffer itself (a view, not a copy)."""
        return self._fisher

    @property
    def count(self) -> int:
        """Batches accumulated since the last reset."""
        return self._count

    @property
    def decay(self) -> float | None:
        return self._decay

    def trace(self) -> float:
        """Tr(F), summed in float64."""
        return float(self._fisher.sum(dtype=torch.float64))

    def _batch_weight(self) -> float:
        return batch_weight(self._count, self._decay)

    def update_(self, grads_sq: Buffer) -> float:
        """Folds one batch of squared gradients in; returns the new Tr(F)."""
        check_buffers({"fisher": self._fisher, "grads_sq": grads_sq}, written=("fisher",))
        if self._fisher.device.type == "cpu":
            trace = _native.accumulate_(
                as_numpy(self._fisher), as_numpy(grads_sq), self._count, self._decay
            )
        else:  # numpy arrays are always on the CPU: a tensor
            assert isinstance(grads_sq, torch.Tensor)
            check_entries_torch("grads_sq", grads_sq)
            w = self._batch_weight()
            self._fisher.mul_(1.0 - w).add_(grads_sq.reshape(-1), alpha=w)
            trace = self.trace()
        self._count += 1
        return trace

    def scrub_(self, params: Buffer, lam: float, **options: Any) -> Any:  # scrub_'s overloads
        """Scrubs ``params`` from the current estimate (:func:`fgsf.scrub_`'s keywords)."""
        return scrub_(params, self._fisher, lam, **options)

    def update_scrub_(
        self,
        grads_sq: Buffer,
        params: Buffer,
        lam: float,
        *,
        segments: Sequence[int] | None = None,
        seed: int | None = None,
        stats: bool = False,
        **law: Unpack[LawKeywords],
    ) -> float | ScrubStats:
        """:meth:`update_` then :meth:`scrub_` (:func:`fgsf.scrub_`'s keywords), in one pass that
        writes the buffers on the CPU.

        Returns the new Tr(F), or with ``stats`` the scrub's :class:`ScrubStats`. On error
        nothing changes: not the estimate, not ``params``.
        """
        buffers = {"params": params, "fisher": self._fisher, "grads_sq": grads_sq}
        device = check_buffers(buffers, written=("params", "fisher"))
        options = ScrubOptions(**law)
        options.check(lam)
        stream = resolve_seed(seed)
        if device.type == "cpu":
            trace, raw = _native.accumulate_scrub_(
                as_numpy(params),
                as_numpy(self._fisher),
                as_numpy(grads_sq),
                self._count,
                self._decay,
                lam,
                options,
                _segment_ends(segments),
                stream,
                stats,
            )
            mark_written(params)
            self._count += 1
            return _stats(trace, self._fisher.numel(), raw) if stats else trace
        # Not on the CPU, so not numpy.
        assert isinstance(params, torch.Tensor) and isinstance(grads_sq, torch.Tensor)
        # The torch path checks everything before it writes, except what the updated Fisher
        # will hold: check that on a copy first, so an error still changes nothing.
        w = self._batch_weight()
        check_entries_torch("grads_sq", grads_sq)
        updated = self._fisher * (1.0 - w) + grads_sq.reshape(-1) * w
        scrub_torch_(None, updated, lam, segments=segments, **law)
        self.update_(grads_sq)
        return scrub_torch_(
            params, self._fisher, lam, segments=segments, seed=stream, stats=stats, **law
        )

    def reset_(self) -> None:
        """Forgets every batch: zero buffer, count 0."""
        self._fisher.zero_()
        self._count = 0

    def state_dict(self) -> dict[str, object]:
        return {"fisher": self._fisher.clone(), "count": self._count, "decay": self._decay}

    def load_state_dict(self, state: dict[str, object]) -> None:
        fisher = state["fisher"]
        if not isinstance(fisher, torch.Tensor) or fisher.shape != self._fisher.shape:
            raise ValueError(
                f"state['fisher'] must be a tensor of shape {tuple(self._fisher.shape)}"
            )
        if state["decay"] != self._decay:
            raise ValueError(
                f"state has decay {state['decay']!r} but this Fisher has {self._decay!r}"
            )
        self._fisher.copy_(fisher)
        count = state["count"]
        assert isinstance(count, int), "state['count'] must be an int"
        self._count = count
