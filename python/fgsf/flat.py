"""One contiguous buffer for all of a network's parameters, and one for their gradients.

The kernels take a whole network in one call because every parameter is a view into one flat
tensor. Flattening keeps each ``nn.Parameter`` object and only moves its storage, so forward,
backward, ``state_dict`` and optimisers behave as before, and an optimiser built before
flattening steps the same parameters as one built after.

Gradients stay views only while autograd accumulates into the existing ``.grad``: zero them with
:meth:`FlatParameters.zero_grad` or ``optimizer.zero_grad(set_to_none=False)``. Anything that
replaces a ``.grad`` or a parameter's storage (``zero_grad()``'s default ``set_to_none=True``,
``module.to(...)``, ``module.half()``) detaches it from the flat buffers; the next access to
``.params`` or ``.grads`` raises instead of returning stale numbers.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

__all__ = ["FlatParameters", "flatten_parameters", "parameter_offsets"]


def parameter_offsets(module: nn.Module) -> tuple[dict[torch.Tensor, int], int]:
    """Each parameter's offset in the module's flat buffer (``module.parameters()`` order, the
    order :class:`FlatParameters` lays them out in), and the buffer's length."""
    offsets: dict[torch.Tensor, int] = {}
    offset = 0
    for p in module.parameters():
        offsets[p] = offset
        offset += p.numel()
    return offsets, offset


@dataclass(frozen=True)
class _Slot:
    name: str
    param: nn.Parameter
    offset: int


class FlatParameters:
    """The flat parameter and gradient buffers of a module (see :func:`flatten_parameters`)."""

    def __init__(self, module: nn.Module, out: torch.Tensor | None = None) -> None:
        named = list(module.named_parameters())
        if not named:
            raise ValueError(f"{type(module).__name__} has no parameters to flatten")
        kinds = {(p.dtype, p.device) for _, p in named}
        if len(kinds) > 1:
            raise ValueError(
                f"all parameters must share one dtype and device, got {sorted(map(str, kinds))}"
            )
        dtype, device = kinds.pop()
        total = sum(p.numel() for _, p in named)
        if out is not None and (
            out.shape != (total,) or (out.dtype, out.device) != (dtype, device)
        ):
            raise ValueError(
                f"out must be a {dtype} vector of {total} elements on {device}, got "
                f"{out.dtype} {tuple(out.shape)} on {out.device}"
            )
        if out is not None and not out.is_contiguous():
            raise ValueError("out must be contiguous")
        self._params = torch.empty(total, dtype=dtype, device=device) if out is None else out
        self._grads = torch.zeros(total, dtype=dtype, device=device)
        slots = []
        offset = 0
        with torch.no_grad():
            for name, p in named:
                n = p.numel()
                self._params[offset : offset + n].copy_(p.reshape(-1))
                if p.grad is not None:
                    self._grads[offset : offset + n].copy_(p.grad.reshape(-1))
                p.data = self._params[offset : offset + n].view_as(p)
                p.grad = self._grads[offset : offset + n].view_as(p)
                slots.append(_Slot(name, p, offset))
                offset += n
        self._slots = tuple(slots)

    @property
    def numel(self) -> int:
        return self._params.numel()

    @property
    def params(self) -> torch.Tensor:
        """Every parameter, flat, in ``module.parameters()`` order (writes go to the module)."""
        self._check("data")
        return self._params

    @property
    def grads(self) -> torch.Tensor:
        """Every parameter's gradient, flat, in the same order as :attr:`params`."""
        self._check("grad")
        return self._grads

    def slices(self) -> dict[str, slice]:
        """Where each named parameter lives in the flat buffers."""
        return {s.name: slice(s.offset, s.offset + s.param.numel()) for s in self._slots}

    def segments(self) -> list[int]:
        """One past the end of each parameter in the flat buffers, in order: the ``segments``
        of :func:`fgsf.scrub_` for a law that treats each weight and bias tensor apart."""
        return [s.offset + s.param.numel() for s in self._slots]

    def zero_grad(self) -> None:
        """Zeros every gradient in place, keeping them views of :attr:`grads`."""
        self._check("grad")
        self._grads.zero_()

    def _check(self, field: str) -> None:
        buffer = self._params if field == "data" else self._grads
        base, size = buffer.data_ptr(), buffer.element_size()
        for s in self._slots:
            t = s.param if field == "data" else s.param.grad
            if t is None or t.data_ptr() != base + s.offset * size or not t.is_contiguous():
                what = "storage" if field == "data" else ".grad"
                hint = (
                    "flatten again after module.to()/.half()"
                    if field == "data"
                    else "zero gradients with FlatParameters.zero_grad() or "
                    "optimizer.zero_grad(set_to_none=False)"
                )
                raise RuntimeError(
                    f"parameter {s.name!r}: its {what} is no longer a view of the flat buffer; "
                    f"{hint}"
                )


def flatten_parameters(module: nn.Module, out: torch.Tensor | None = None) -> FlatParameters:
    """Makes every parameter of ``module``, and its ``.grad``, a view into one flat buffer.

    Values (and any existing gradients) are copied in; afterwards ``FlatParameters.params`` and
    ``.grads`` are the buffers themselves, in ``module.parameters()`` order, ready for
    :func:`fgsf.scrub_`. All parameters must share one dtype and device. ``out``, a contiguous
    vector of the right length, dtype and device, becomes the parameter buffer instead of a new
    one: e.g. row k of a learner's member-major ``[K, P]`` buffer (:mod:`fgsf.rl.networks`).
    """
    return FlatParameters(module, out)
