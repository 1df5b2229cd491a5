"""Sums of squared per-sample gradients: the diagonal Fisher without per-sample backward passes.

For ``nn.Linear`` with input rows ``a_i`` and output gradients ``δ_i``, sample i's weight
gradient is ``δ_i a_iᵀ``, so the sum of their squares is ``(δ²)ᵀ(a²)`` (one matrix product) and
the bias's is ``Σ_i δ_i²``. ``nn.LayerNorm`` is the same with the normalised input ``x̂_i``:
``Σ_i (δ_i x̂_i)²``. Both need only the layer inputs of one forward pass and the gradients with
respect to the layer outputs, which one ``torch.autograd.grad`` call gives for every layer at
once. Any other parameterised module falls back to ``torch.func.jacrev``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import torch
from torch import nn
from torch.func import functional_call, jacrev

from fgsf.flat import parameter_offsets

__all__ = ["LayerGrad", "LayerTape", "sum_grad_squared"]

_RULES = (nn.Linear, nn.LayerNorm)


class LayerGrad(NamedTuple):
    """One layer of a taped forward: its input rows ``a`` and per-sample output gradients ``delta``.

    For an ``nn.Linear`` these are exactly what K-FAC's factors E[a aᵀ] and E[δ δᵀ] are made of.
    """

    module: nn.Linear | nn.LayerNorm
    inputs: torch.Tensor
    delta: torch.Tensor


def _has_rule_for_every_parameter(model: nn.Module) -> bool:
    return all(
        isinstance(m, _RULES)
        for m in model.modules()
        if any(True for _ in m.parameters(recurse=False))
    )


class LayerTape:
    """Records the input and output of every ``nn.Linear``/``nn.LayerNorm`` in a forward pass.

    Use as a context manager around the forward; afterwards :meth:`sum_grad_squared` turns any
    per-sample output gradients into the flat sum of squared per-sample parameter gradients, in
    ``model.parameters()`` order, reusing that forward's activations.
    """

    def __init__(self, model: nn.Module) -> None:
        if not _has_rule_for_every_parameter(model):
            raise ValueError(
                "LayerTape covers models whose parameters all sit in nn.Linear or "
                "nn.LayerNorm; use sum_grad_squared for others"
            )
        self.model = model
        self._records: dict[nn.Linear | nn.LayerNorm, tuple[torch.Tensor, torch.Tensor]] = {}
        self._calls: dict[nn.Linear | nn.LayerNorm, int] = {}
        self._handles: list[torch.utils.hooks.RemovableHandle] = []
        self._offsets, self.numel = parameter_offsets(model)

    def _hook(
        self,
        module: nn.Linear | nn.LayerNorm,
        inputs: tuple[torch.Tensor, ...],
        output: torch.Tensor,
    ) -> None:
        self._records[module] = (inputs[0], output)
        self._calls[module] = self._calls.get(module, 0) + 1

    def __enter__(self) -> LayerTape:
        self._records.clear()
        self._calls.clear()
        self._handles = [
            m.register_forward_hook(self._hook)
            for m in self.model.modules()
            if isinstance(m, _RULES)
        ]
        return self

    def __exit__(self, *exc: object) -> None:
        for h in self._handles:
            h.remove()
        self._handles = []

    def exact(self) -> bool:
        """True when the closed-form rule holds: each layer ran once, on [batch, features] input."""
        return all(n == 1 for n in self._calls.values()) and all(
            a.dim() == 2 for a, _ in self._records.values()
        )

    def layer_grads(
        self,
        outputs: Sequence[torch.Tensor],
        grad_outputs: Sequence[torch.Tensor],
        *,
        retain_graph: bool = True,
    ) -> list[LayerGrad]:
        """Each recorded layer's input rows and per-sample output gradients, where sample i's
        output gradient is row i of ``grad_outputs``; layers the outputs do not reach are left out.
        """
        if not self.exact():
            raise ValueError(
                "a layer ran more than once or on input that is not [batch, features]; "
                "use sum_grad_squared, which falls back to torch.func"
            )
        modules = list(self._records)
        deltas = torch.autograd.grad(
            list(outputs),
            [self._records[m][1] for m in modules],
            list(grad_outputs),
            retain_graph=retain_graph,
            allow_unused=True,
        )
        return [
            LayerGrad(m, self._records[m][0].detach(), d)
            for m, d in zip(modules, deltas, strict=True)
            if d is not None
        ]

    def squares(self, layers: Sequence[LayerGrad]) -> torch.Tensor:
        """The flat Σ_i (per-sample parameter gradient)² of :meth:`layer_grads` (zeros
        elsewhere)."""
        ref = next(iter(self._offsets))
        flat = torch.zeros(self.numel, dtype=ref.dtype, device=ref.device)
        with torch.no_grad():
            for m, a, d in layers:
                d2 = d.square()
                if isinstance(m, nn.Linear):
                    weight_sq = d2.T @ a.square()
                else:
                    x_hat = nn.functional.layer_norm(a, m.normalized_shape, eps=m.eps)
                    weight_sq = (d * x_hat).square().sum(0)
                for p, value in ((m.weight, weight_sq), (m.bias, d2.sum(0))):
                    if p is not None:
                        o = self._offsets[p]
                        flat[o : o + p.numel()] = value.reshape(-1)
        return flat

    def sum_grad_squared(
        self,
        outputs: Sequence[torch.Tensor],
        grad_outputs: Sequence[torch.Tensor],
        *,
        retain_graph: bool = True,
    ) -> torch.Tensor:
        """Σ_i (∂(Σ_j g_j·y_j)_i/∂θ)², sample i's output gradient being row i of ``grad_outputs``.

        With ``outputs = [losses]`` and ones as ``grad_outputs`` this is Σ_i (∂ℓ_i/∂θ)².
        Parameters that the outputs do not reach get zeros.
        """
        return self.squares(self.layer_grads(outputs, grad_outputs, retain_graph=retain_graph))


def _sum_grad_squared_func(
    model: nn.Module,
    inputs: tuple[torch.Tensor, ...],
    per_sample_loss: Callable[[object], torch.Tensor],
) -> torch.Tensor:
    """Row i of the Jacobian of the loss vector is ∂ℓ_i/∂θ: one vectorised reverse pass."""
    params = {name: p.detach() for name, p in model.named_parameters()}

    def losses(p: dict[str, torch.Tensor]) -> torch.Tensor:
        return per_sample_loss(functional_call(model, p, inputs))

    jac = jacrev(losses)(params)
    return torch.cat([jac[name].square().sum(0).reshape(-1) for name in params])


def sum_grad_squared(
    model: nn.Module,
    inputs: torch.Tensor | tuple[torch.Tensor, ...],
    per_sample_loss: Callable[[object], torch.Tensor],
) -> torch.Tensor:
    """Σ_i (∂ℓ_i/∂θ)² as one flat tensor in ``model.parameters()`` order.

    Args:
        model: any module; ``model(*inputs)`` must treat samples independently (no batch norm).
        inputs: a tensor or tuple of tensors whose first dimension is the batch.
        per_sample_loss: maps ``model(*inputs)`` to the ``[B]`` tensor of losses ℓ_i.

    Exact and cheap (one forward, one backward to the layer outputs, one matrix product per
    layer) when every parameter is in ``nn.Linear`` or ``nn.LayerNorm`` applied once to 2-D
    input; otherwise the Jacobian of the losses from ``torch.func.jacrev`` (memory B × #params).
    Divide by B for the Fisher.
    """
    inputs = inputs if isinstance(inputs, tuple) else (inputs,)
    if _has_rule_for_every_parameter(model):
        tape = LayerTape(model)
        with tape:
            out = model(*inputs)
        if tape.exact():
            losses = per_sample_loss(out)
            return tape.sum_grad_squared([losses], [torch.ones_like(losses)], retain_graph=False)
    return _sum_grad_squared_func(model, inputs, per_sample_loss)
