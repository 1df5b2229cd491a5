"""SAC's networks: a tanh-Gaussian actor and twin Q critics, plain MLPs of nn.Linear and ReLU,
each trained as one :class:`Network` (module, flat buffer, optimiser, optional target).

Only ``nn.Linear`` carries parameters, so the per-sample Fisher rule of :mod:`fgsf.fisher`
covers them exactly, and ReLU outputs are what the dormant-neuron diagnostic reads.
"""

from __future__ import annotations

import abc
import math
from typing import Any, Generic, TypeVar

import torch
from torch import nn

from fgsf.fisher import LayerGrad, LayerTape
from fgsf.flat import FlatParameters, flatten_parameters
from fgsf.rl.metrics import layer_gaussians, weight_kl

__all__ = ["Actor", "BaseNetwork", "Network", "TwinCritic", "mlp"]

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


def mlp(inputs: int, hidden: tuple[int, ...], outputs: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(inputs, width), nn.ReLU()]
        inputs = width
    layers.append(nn.Linear(inputs, outputs))
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """π(a|s) = tanh(N(μ(s), σ(s)²)), log σ squashed into [LOG_STD_MIN, LOG_STD_MAX]."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        self.net = mlp(obs_dim, hidden, 2 * act_dim)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.head(self.net(obs))

    @staticmethod
    def head(out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The MLP's output split into ``(mean, log_std)``, log σ squashed into its range."""
        mean, raw = out.chunk(2, dim=-1)
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(raw) + 1.0)
        return mean, log_std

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
        """A reparameterised action with its log-probability.

        Returns ``(action, log_prob, u, mean, log_std)``: ``u`` is the pre-tanh sample, which
        the actor's Fisher needs.
        """
        return self.sample_from(*self(obs))

    @classmethod
    def sample_from(
        cls, mean: torch.Tensor, log_std: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`sample` given the policy's ``mean`` and ``log_std`` (of any batch shape)."""
        u = mean + torch.exp(log_std) * torch.randn_like(mean)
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


M = TypeVar("M", bound=nn.Module)


def _linears(module: nn.Module) -> list[nn.Linear]:
    return [m for m in module.modules() if isinstance(m, nn.Linear)]


class BaseNetwork(abc.ABC, Generic[M]):
    """What an intervention sees of a network: its module, flat parameter buffer, the tape that
    records its layers for the Fisher, and (for the critic) its Polyak target.

    :class:`Network` adds a single run's Adam optimiser; an ensemble member's network
    (:class:`fgsf.rl.ensemble.MemberNetwork`) is the same view onto row k of the ensemble's
    buffers, which the ensemble steps.
    """

    def __init__(
        self,
        module: M,
        target: M | None,
        out: torch.Tensor | None = None,
        target_out: torch.Tensor | None = None,
    ) -> None:
        self.module = module
        if target is not None:
            target.load_state_dict(module.state_dict())
            target.requires_grad_(False)
        self.target = target
        self.flat: FlatParameters = flatten_parameters(module, out)
        self.target_flat = flatten_parameters(target, target_out) if target is not None else None
        self.tape = LayerTape(module)

    @property
    def layers(self) -> list[nn.Linear]:
        """The network's ``nn.Linear`` layers, in forward order."""
        return _linears(self.module)

    def diagonal_fisher(self, layers: list[LayerGrad]) -> torch.Tensor:
        """The diagonal Fisher (mean over the batch) from a taped forward's layers."""
        return self.tape.squares(layers).div_(layers[0].inputs.shape[0])

    @abc.abstractmethod
    def forget_moments(self, params: list[nn.Parameter]) -> None:
        """Makes the optimiser start these parameters' moments afresh."""

    @torch.no_grad()
    def reinit_layer(self, index: int) -> None:
        """Re-initialises ``layers[index]`` as a new ``nn.Linear`` would be (torch's generator),
        forgets its Adam moments, and copies it into the target; the other layers stay as
        they are."""
        layer = self.layers[index]
        layer.reset_parameters()  # in place: the parameters stay views of the flat buffer
        self.forget_moments(list(layer.parameters()))
        if self.target is not None:
            twin = _linears(self.target)[index]
            twin.load_state_dict(layer.state_dict())


class Network(BaseNetwork[M]):
    """One trained network of a single run: :class:`BaseNetwork` and its Adam optimiser.

    The target module is built by the caller, so that building an agent draws its initial
    weights from the torch generator in one fixed order.
    """

    def __init__(self, module: M, lr: float, target: M | None = None) -> None:
        super().__init__(module, target)
        self.lr = lr
        self.optimizer = torch.optim.Adam(module.parameters(), lr=lr)

    def forget_moments(self, params: list[nn.Parameter]) -> None:
        for p in params:
            self.optimizer.state.pop(p, None)

    @torch.no_grad()
    def step(self, measure_kl: bool) -> tuple[float, float]:
        """``optimizer.step()``; returns Σ‖Δθ‖² of the step (float64) and, with ``measure_kl``,
        the KL between its layers' weight distributions before and after (else NaN)."""
        before = self.flat.params.clone()
        fits = layer_gaussians(self.module) if measure_kl else None
        self.optimizer.step()
        kl = math.nan if fits is None else weight_kl(fits, layer_gaussians(self.module))
        return float(before.sub_(self.flat.params).square_().sum(dtype=torch.float64)), kl

    @torch.no_grad()
    def polyak(self, tau: float) -> None:
        assert self.target_flat is not None, "this network has no target"
        self.target_flat.params.lerp_(self.flat.params, tau)

    def state_dict(self, name: str) -> dict[str, Any]:
        state = {name: self.module.state_dict(), f"{name}_opt": self.optimizer.state_dict()}
        if self.target is not None:
            state[f"{name}_target"] = self.target.state_dict()
        return state

    def load_state_dict(self, name: str, state: dict[str, Any]) -> None:
        self.module.load_state_dict(state[name])
        self.optimizer.load_state_dict(state[f"{name}_opt"])
        if self.target is not None:
            self.target.load_state_dict(state[f"{name}_target"])
