"""The dose axis: how far each application of a method moved each network's weights.

An application is any hook call that changed a network (a scrub, a shrink-and-perturb, a
recycling, a reset); its dose on network n is Σ‖θ_after − θ_before‖² / ‖θ_before‖², the squared
distance it moved the weights relative to their squared norm, whatever the method's knob. So
FGSF's λ, the Gaussian control's std, S&P's α and p, ReDo's τ and a reset meet on one x-axis.
The meter is the run's, not the method's: every method, plugins included, is measured alike.

Per metrics row and network: ``dose`` is the mean dose of the applications since the previous
row (NaN when there were none), ``dose_total`` the sum over the run so far, ``applied`` their
count; ``dose_total / applied`` at the last row is the run's mean dose per application.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import torch

from fgsf.rl.metrics import NETWORKS
from fgsf.rl.sac import Agent

__all__ = ["DoseMeter"]


class DoseMeter:
    def __init__(self) -> None:
        self.before: dict[str, torch.Tensor] = {}  # the weights before the hook being measured
        self.total = dict.fromkeys(NETWORKS, 0.0)
        self.applied = dict.fromkeys(NETWORKS, 0)
        self._row = {net: [0.0, 0] for net in NETWORKS}  # sum and count since the last row

    @torch.no_grad()
    def snapshot(self, agent: Agent) -> None:
        """Keeps the weights a hook is about to act on (into buffers reused from call to call)."""
        for name, net in agent.networks.items():
            params = net.flat.params
            kept = self.before.get(name)
            if kept is None or kept.shape != params.shape:
                self.before[name] = params.detach().clone()
            else:
                kept.copy_(params)

    @torch.no_grad()
    def measure(self, agent: Agent, changed: Iterable[str]) -> None:
        """Records one application on each network in ``changed`` since :meth:`snapshot`."""
        for name in changed:
            before, after = self.before[name], agent.networks[name].flat.params
            base = float(before.square().sum(dtype=torch.float64))
            moved = float((after - before).square().sum(dtype=torch.float64))
            dose = moved / base if base > 0 else math.inf
            self.total[name] += dose
            self.applied[name] += 1
            self._row[name][0] += dose
            self._row[name][1] += 1

    def columns(self) -> dict[str, float]:
        """The row's ``dose_*``, ``dose_total_*`` and ``applied_*`` columns; starts the next row."""
        row: dict[str, float] = {}
        for net in NETWORKS:
            total, n = self._row[net]
            row[f"dose_{net}"] = total / n if n else math.nan
            row[f"dose_total_{net}"] = self.total[net]
            row[f"applied_{net}"] = self.applied[net]
        self._row = {net: [0.0, 0] for net in NETWORKS}
        return row

    def state_dict(self) -> dict[str, Any]:
        return {"total": dict(self.total), "applied": dict(self.applied), "row": self._row}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state:  # a checkpoint of before the dose axis has none: it counts from the resume
            self.total, self.applied = dict(state["total"]), dict(state["applied"])
            self._row = {net: list(v) for net, v in state["row"].items()}
