"""SAC's networks: a tanh-Gaussian actor and twin Q critics, plain MLPs of nn.Linear and ReLU.

Every network of K members is stored once, member-major (:class:`NetworkRows`: weights
``[K, W]``, the Polyak target's, one :class:`~fgsf.rl.adam.RowAdam`), and member k sees it as
a :class:`Network`: a module whose parameters are views of row k, laid out as
``module.parameters()`` in the blocks of a :class:`RowLayout`: every member's row, and every
head's block in it, starts on a 64-byte boundary, so each member's layers sit at the alignment
a single run's do (MKL's single-row products give other bits at another address modulo 16
bytes on AVX2 CPUs; see the harness docs on ensembles). Acting, the per-sample Fisher
(:mod:`fgsf.fisher`), the diagnostics and every intervention work on that module; the batched
update (:mod:`fgsf.rl.sac`) works on the rows. Only ``nn.Linear`` carries parameters, so the
Fisher rule covers them exactly, and ReLU outputs are what the dormant-neuron diagnostic reads.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Generic, TypeVar

import torch
from torch import nn

from fgsf.fisher import LayerGrad, LayerTape
from fgsf.flat import FlatParameters, flatten_parameters, parameter_offsets
from fgsf.rl.adam import RowAdam

__all__ = ["ALIGN", "Actor", "Network", "NetworkRows", "RowLayout", "TwinCritic", "mlp"]

# The actor's log σ heads and their ranges: ``clip`` clamps (Stable-Baselines3's, fgsf's
# default), ``tanh`` squashes smoothly into its range (pytorch_sac's; fgsf's default until
# 2026-12-18, when SAC with it ended cheetah-run at two thirds of clip's return: results/thesis).
# A fresh actor's raw output is near 0, so σ starts near 1 with clip and e^-1.5 ≈ 0.22 with tanh.
LOG_STD_RANGES = {"tanh": (-5.0, 2.0), "clip": (-20.0, 2.0)}
# Elements (float32) in 64 bytes, the alignment of torch's CPU allocations and of a cache line.
ALIGN = 16


def mlp(inputs: int, hidden: tuple[int, ...], outputs: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(inputs, width), nn.ReLU()]
        inputs = width
    layers.append(nn.Linear(inputs, outputs))
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """π(a|s) = tanh(N(μ(s), σ(s)²)), log σ brought into its range by the ``log_std`` head
    (a key of :data:`LOG_STD_RANGES`)."""

    def __init__(
        self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], log_std: str = "clip"
    ) -> None:
        super().__init__()
        if log_std not in LOG_STD_RANGES:
            raise ValueError(f"log_std must be one of {', '.join(LOG_STD_RANGES)}, got {log_std!r}")
        self.net = mlp(obs_dim, hidden, 2 * act_dim)
        self.log_std_head = log_std

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.head(self.net(obs), self.log_std_head)

    @staticmethod
    def head(out: torch.Tensor, log_std: str) -> tuple[torch.Tensor, torch.Tensor]:
        """The MLP's output split into ``(mean, log_std)``, log σ brought into its range by
        the ``log_std`` head."""
        mean, raw = out.chunk(2, dim=-1)
        low, high = LOG_STD_RANGES[log_std]
        if log_std == "clip":
            return mean, raw.clamp(low, high)
        return mean, low + 0.5 * (high - low) * (torch.tanh(raw) + 1.0)

    @staticmethod
    def gaussian_log_prob(
        u: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor
    ) -> torch.Tensor:
        """log N(u; μ, σ²) summed over action dimensions."""
        z = (u - mean) * torch.exp(-log_std)
        return (-0.5 * z * z - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)

    def sample(
        self, obs: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """A reparameterised action with its log-probability, its noise from torch's generator.

        Returns ``(action, log_prob, u, mean, log_std)``: ``u`` is the pre-tanh sample, which
        the actor's Fisher needs.
        """
        mean, log_std = self(obs)
        return self.sample_from(mean, log_std, torch.randn_like(mean))

    @classmethod
    def sample_from(
        cls, mean: torch.Tensor, log_std: torch.Tensor, eps: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`sample` given the policy's ``mean`` and ``log_std`` (of any batch shape) and
        the standard normal noise ``eps`` of their shape."""
        u = mean + torch.exp(log_std) * eps
        action = torch.tanh(u)
        # log|d tanh(u)/du| = 2 (log 2 - u - softplus(-2u)), stable for large |u|.
        log_det = (2.0 * (math.log(2.0) - u - nn.functional.softplus(-2.0 * u))).sum(-1)
        return action, cls.gaussian_log_prob(u, mean, log_std) - log_det, u, mean, log_std


class TwinCritic(nn.Module):
    """Two independent Q(s, a) networks (clipped double Q)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        self.q1 = mlp(obs_dim + act_dim, hidden, 1)
        self.q2 = mlp(obs_dim + act_dim, hidden, 1)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([obs, action], dim=-1)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)

    # The critic axis: Q1's parameters then Q2's, equal in shape, so a member's row is
    # ``[2, P / 2]`` and both critics run as one batched MLP.
    HEADS = 2


M = TypeVar("M", bound=nn.Module)


def _linears(module: nn.Module) -> list[nn.Linear]:
    return [m for m in module.modules() if isinstance(m, nn.Linear)]


class BatchTape:
    """The layer inputs and pre-activation outputs of one batched forward (:meth:`NetworkRows.mlp`),
    from which each member's :class:`~fgsf.fisher.LayerGrad` list is cut."""

    def __init__(self) -> None:
        self.inputs: list[torch.Tensor] = []
        self.outputs: list[torch.Tensor] = []

    def grads(
        self, outputs: Sequence[torch.Tensor], grad_outputs: Sequence[torch.Tensor]
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Each layer's ``(inputs [B, N, in], per-sample output gradients [B, N, out])``."""
        deltas = torch.autograd.grad(
            list(outputs), self.outputs, list(grad_outputs), retain_graph=True
        )
        return [(a.detach(), d) for a, d in zip(self.inputs, deltas, strict=True)]


@dataclass(frozen=True)
class RowLayout:
    """Where a member's parameters sit in its row of ``width`` elements: ``heads`` blocks of
    ``size`` parameters (``module.parameters()`` order, head by head), block h starting at
    ``h · stride``, ``stride`` being ``size`` rounded up to ``align`` elements (:data:`ALIGN`;
    1 is the layout without padding, which benches/bench_update_parts.py times beside it). The
    padding after each block is no parameter: it gets no gradient, so Adam leaves it zero, and
    :meth:`member` and :meth:`gather` never show it."""

    heads: int
    size: int
    align: int = ALIGN

    @property
    def stride(self) -> int:
        return -(-self.size // self.align) * self.align

    @property
    def width(self) -> int:
        return self.heads * self.stride

    @property
    def numel(self) -> int:
        """The parameters of one member."""
        return self.heads * self.size

    def blocks(self, rows: torch.Tensor) -> torch.Tensor:
        """``rows`` (``[..., width]``) as views ``[..., heads, size]`` of the parameters."""
        return rows.unflatten(-1, (self.heads, self.stride))[..., : self.size]

    def member(self, row: torch.Tensor) -> torch.Tensor:
        """One row's parameters as a :func:`~fgsf.flat.flatten_parameters` buffer: a vector
        for one head, the ``[heads, size]`` matrix of blocks for more."""
        blocks = self.blocks(row)
        return blocks[0] if self.heads == 1 else blocks

    def gather(self, rows: torch.Tensor) -> torch.Tensor:
        """Rows' parameters (or per-parameter state), ``[..., width]``, as contiguous vectors
        ``[..., numel]``, a copy: the form a checkpoint keeps."""
        return self.blocks(rows).flatten(-2).clone(memory_format=torch.contiguous_format)

    def scatter(self, rows: torch.Tensor, vectors: torch.Tensor) -> None:
        """Writes :meth:`gather`'s ``vectors`` back into ``rows``."""
        self.blocks(rows).copy_(vectors.unflatten(-1, (self.heads, self.size)))

    def columns(self, where: torch.Tensor | slice) -> torch.Tensor | slice:
        """Indices of the parameter vector (a tensor, or a slice within one head) as columns
        of the row."""
        if isinstance(where, slice):
            head, start = divmod(where.start or 0, self.size)
            stop = (head + 1) * self.size if where.stop is None else where.stop
            shift = head * (self.stride - self.size)
            return slice(start + head * self.stride, stop + shift)
        return where + (where // self.size) * (self.stride - self.size)


class NetworkRows:
    """One network of all K members: weights ``[K, W]`` (the autograd leaf, laid out by
    :attr:`layout`), their Adam, and the Polyak target's ``[K, W]`` when the network has one.
    ``template`` gives the parameters; a network of ``heads`` equal MLPs side by side (the
    twin critic) runs as ``K · heads``."""

    def __init__(
        self,
        template: nn.Module,
        members: int,
        lr: float,
        *,
        target: bool,
        heads: int,
        device: torch.device,
        align: int = ALIGN,
    ) -> None:
        _, numel = parameter_offsets(template)
        self.members, self.heads = members, heads
        self.layout = RowLayout(heads, numel // heads, align)
        width = self.layout.width
        self.params = torch.zeros(members, width, device=device, requires_grad=True)
        self.target = torch.zeros(members, width, device=device) if target else None
        self.adam = RowAdam((members, width), lr, device)
        head = list(template.parameters())[: len(list(template.parameters())) // heads]
        self._shapes = [p.shape for p in head]
        self._sizes = [p.numel() for p in head]

    def layers(self, flat: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Each ``nn.Linear``'s ``(weight [K·heads, out, in], bias [K·heads, out])``, views of
        ``flat`` (``[K, W]``): member k's head h is row ``k · heads + h``."""
        layout = self.layout
        rows = flat.view(-1, layout.stride)  # one head block a row, its padding at the end
        # The padding as one more piece, left unused: autograd assembles the gradient of all
        # the pieces in one buffer, as it would without padding.
        padding = [layout.stride - layout.size] if layout.stride > layout.size else []
        split = rows.split(self._sizes + padding, dim=1)
        pieces = [
            t.view(rows.shape[0], *shape) for t, shape in zip(split, self._shapes, strict=False)
        ]
        return list(zip(pieces[0::2], pieces[1::2], strict=True))

    def mlp(self, flat: torch.Tensor, x: torch.Tensor, tape: BatchTape | None) -> torch.Tensor:
        """:func:`mlp`'s forward of every member (and head) at once; ``x``: ``[K·heads, N, in]``."""
        layers = self.layers(flat)
        last = len(layers) - 1
        for i, (w, b) in enumerate(layers):
            z = torch.baddbmm(b.unsqueeze(1), x, w.transpose(1, 2))
            if tape is not None:
                tape.inputs.append(x)
                tape.outputs.append(z)
                x = torch.relu(z) if i < last else z
            else:  # nothing reads z but the ReLU: in place, one buffer fewer per layer
                x = z.relu_() if i < last else z
        return x

    @torch.no_grad()
    def step(self, grad: torch.Tensor, *, measure: bool) -> list[float]:
        """One Adam step of every member; with ``measure``, each member's Σ‖Δθ‖² (float64),
        else NaN (it costs a copy and three passes over the weights)."""
        if not measure:
            self.adam.step(self.params, grad)
            return [math.nan] * self.members
        before = self.params.detach().clone()
        self.adam.step(self.params, grad)
        return before.sub_(self.params).square_().sum(1, dtype=torch.float64).tolist()

    def adam_state(self, k: int) -> dict[str, torch.Tensor]:
        """Member ``k``'s Adam state, its per-parameter tensors as vectors of the parameters
        (:meth:`RowLayout.gather`): a checkpoint does not depend on the padding."""
        return {
            name: self.layout.gather(t) if t.dim() else t
            for name, t in self.adam.state_dict(k).items()
        }

    def load_adam_state(self, k: int, state: dict[str, torch.Tensor]) -> None:
        padded = {}
        for name, t in state.items():
            if t.dim():
                padded[name] = torch.zeros(self.layout.width, dtype=t.dtype, device=t.device)
                self.layout.scatter(padded[name], t)
            else:
                padded[name] = t
        self.adam.load_state_dict(k, padded)

    @torch.no_grad()
    def polyak(self, tau: float) -> None:
        assert self.target is not None, "this network has no target"
        self.target.lerp_(self.params, tau)


class Network(Generic[M]):
    """Member ``k``'s view of a :class:`NetworkRows`: ``module``'s parameters (and its
    ``target``'s) are views of row k, so writing the module writes the rows; the tape that
    records its layers for the Fisher; and the re-initialisation hooks, which keep the
    optimiser's moments and the target in step with what they change."""

    def __init__(self, module: M, rows: NetworkRows, k: int, target: M | None = None) -> None:
        self.module, self.rows, self.k = module, rows, k
        if target is not None:
            target.requires_grad_(False)
        self.target = target
        self.flat: FlatParameters = flatten_parameters(
            module, rows.layout.member(rows.params.detach()[k])
        )
        self.target_flat = (
            flatten_parameters(target, rows.layout.member(rows.target[k]))
            if target is not None and rows.target is not None
            else None
        )
        if self.target_flat is not None:
            self.target_flat.params.copy_(self.flat.params)
        self.tape = LayerTape(module)
        self._offsets, _ = parameter_offsets(module)

    @property
    def layers(self) -> list[nn.Linear]:
        """The network's ``nn.Linear`` layers, in forward order."""
        return _linears(self.module)

    def hidden_layers(self) -> list[int]:
        """The indices (into :attr:`layers`) of the layers followed by a ReLU and another
        layer: those whose units :meth:`reinit_units` can recycle (never an output layer)."""
        index, hidden = 0, list[int]()
        for seq in (m for m in self.module.modules() if isinstance(m, nn.Sequential)):
            width = len(_linears(seq))
            hidden += range(index, index + width - 1)
            index += width
        return hidden

    def diagonal_fisher(self, layers: list[LayerGrad]) -> torch.Tensor:
        """The diagonal Fisher (mean over the batch) from a taped forward's layers."""
        return self.tape.squares(layers).div_(layers[0].inputs.shape[0])

    def _columns(self, param: torch.Tensor, index: torch.Tensor | slice) -> torch.Tensor | slice:
        start = self._offsets[param]
        if isinstance(index, slice):
            return slice(start, start + param.numel())
        return index + start

    @torch.no_grad()
    def _renewed(self, columns: list[torch.Tensor | slice]) -> None:
        """After new values were written at ``columns``: a fresh optimiser for them, and the
        target's copy of them."""
        for c in columns:
            self.rows.adam.forget(self.k, self.rows.layout.columns(c))
            if self.target_flat is not None:
                at = self.flat.index(c)
                self.target_flat.params[at] = self.flat.params[at]

    @torch.no_grad()
    def reinit_layer(self, index: int) -> None:
        """Re-initialises ``layers[index]`` as a new ``nn.Linear`` would be (torch's generator),
        gives its weights a fresh optimiser (moments zero, bias correction from their next
        step), and copies it into the target; the other layers stay as they are."""
        layer = self.layers[index]
        layer.reset_parameters()  # in place: the parameters stay views of the flat buffer
        self._renewed([self._columns(p, slice(None)) for p in layer.parameters()])

    @torch.no_grad()
    def reinit_units(self, index: int, units: torch.Tensor, *, zero_bias: bool = False) -> None:
        """Recycles hidden units ``units`` of ``layers[index]`` (ReDo, Sokar et al. 2023): their
        incoming weights and biases re-drawn from the layer's initialiser (torch's generator,
        a whole fresh layer drawn and these rows taken; with ``zero_bias`` the biases set to 0
        instead), their outgoing weights in the next layer zeroed; a fresh optimiser for every
        weight changed, and the target copied."""
        if index not in self.hidden_layers():
            raise ValueError(
                f"layer {index} has no next layer to zero (hidden layers: {self.hidden_layers()})"
            )
        units = torch.as_tensor(units, dtype=torch.long, device=self.flat.params.device).unique()
        layer, following = self.layers[index], self.layers[index + 1]
        fresh = nn.Linear(layer.in_features, layer.out_features, device=layer.weight.device)
        layer.weight[units] = fresh.weight[units]
        layer.bias[units] = 0.0 if zero_bias else fresh.bias[units]
        following.weight[:, units] = 0.0
        width_in, width_next = layer.in_features, following.in_features
        incoming = (units[:, None] * width_in + torch.arange(width_in, device=units.device)).ravel()
        outgoing = (
            torch.arange(following.out_features, device=units.device)[:, None] * width_next + units
        ).ravel()
        self._renewed(
            [
                self._columns(layer.weight, incoming),
                self._columns(layer.bias, units),
                self._columns(following.weight, outgoing),
            ]
        )
