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

from collections.abc import Iterator
from contextlib import contextmanager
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
    offset: int  # in the parameter vector: ``module.parameters()`` order, no padding
    data: int  # where the parameter's storage and its gradient's start (data_ptr)
    grad: int


def _check_out(out: torch.Tensor, total: int, dtype: torch.dtype, device: torch.device) -> None:
    """``out`` is a vector of ``total`` elements, or a matrix ``[blocks, total / blocks]`` of
    contiguous rows, of the parameters' dtype and device."""
    rows = out.shape[0] if out.dim() == 2 else 1
    if (
        out.dim() not in (1, 2)
        or out.numel() != total
        or out.shape[-1] * rows != total
        or (out.dtype, out.device) != (dtype, device)
    ):
        raise ValueError(
            f"out must be a {dtype} vector of {total} elements on {device}, or a matrix of "
            f"rows that hold them, got {out.dtype} {tuple(out.shape)} on {out.device}"
        )
    if out.stride(-1) != 1 or (out.dim() == 1 and not out.is_contiguous()):
        raise ValueError("out must be contiguous (a matrix: each of its rows)")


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
        if out is None:
            out = torch.empty(total, dtype=dtype, device=device)
        _check_out(out, total, dtype, device)
        self._params = out
        self._grads = torch.zeros(out.shape, dtype=dtype, device=device)
        block = out.shape[-1]  # a parameter lives in one block: its block and column
        slots = []
        offset = 0
        with torch.no_grad():
            for name, p in named:
                n = p.numel()
                row, col = divmod(offset, block)
                if col + n > block:
                    raise ValueError(
                        f"out: parameter {name!r} ({n} elements from element {offset}) would "
                        f"straddle two of its rows of {block}"
                    )
                data, grad = (b.view(-1, block)[row, col : col + n] for b in (out, self._grads))
                data.copy_(p.reshape(-1))
                if p.grad is not None:
                    grad.copy_(p.grad.reshape(-1))
                p.data = data.view_as(p)
                p.grad = grad.view_as(p)
                slots.append(_Slot(name, p, offset, data.data_ptr(), grad.data_ptr()))
                offset += n
        self._slots = tuple(slots)

    @property
    def numel(self) -> int:
        return self._params.numel()

    @property
    def params(self) -> torch.Tensor:
        """Every parameter, flat, in ``module.parameters()`` order (writes go to the module);
        the ``[blocks, n]`` matrix where ``out`` was one (row b: elements ``b·n`` to
        ``(b+1)·n - 1`` of that order)."""
        self._check("data")
        return self._params

    def vector(self) -> torch.Tensor:
        """The parameters as one contiguous vector in ``module.parameters()`` order: the buffer
        itself, or a copy where it is a matrix of padded rows."""
        return self.params.reshape(-1)

    @contextmanager
    def editing(self) -> Iterator[torch.Tensor]:
        """:meth:`vector` to change in place, e.g. with :func:`fgsf.scrub_`: a copy where the
        buffer is a matrix, written back when the block ends without an error."""
        params = self.params
        vector = params.reshape(-1)
        yield vector
        if vector.data_ptr() != params.data_ptr():
            params.copy_(vector.view_as(params))

    def index(self, where: torch.Tensor | slice) -> tuple[int | torch.Tensor | slice, ...]:
        """``where``, an index tensor or a slice of :meth:`vector` that stays within one
        parameter, as an index into :attr:`params`."""
        if self._params.dim() == 1:
            return (where,)
        block = self._params.shape[1]
        if isinstance(where, slice):
            row, start = divmod(where.start or 0, block)
            stop = block if where.stop is None else where.stop - row * block
            return (row, slice(start, stop))
        return (where // block, where % block)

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
        for s in self._slots:
            t, want = (s.param, s.data) if field == "data" else (s.param.grad, s.grad)
            if t is None or t.data_ptr() != want or not t.is_contiguous():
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
    ``out`` may also be a matrix ``[blocks, P / blocks]`` whose rows are contiguous but lie
    apart (padded rows, as the twin critic's two heads are there): the parameters fill it row
    by row, none across two rows, and the gaps between rows are not parameters;
    :meth:`FlatParameters.vector` and :meth:`FlatParameters.editing` give the contiguous vector
    the kernels take.
    """
    return FlatParameters(module, out)
