"""The diagnostics of a metrics row, with the state they keep from one row to the next.

Per row (definitions in :mod:`fgsf.rl.metrics`): Tr(F) of critic and actor on a fresh replay
batch; on a fresh probe batch the dormant fractions and the feature ranks; the KLs and
gradient norms of the row's logged update; the policy KL between the previous row's actor and
the current one; each network's weight norm and distance from the weights it was built with.
The draws come from the diagnostics' own generator and run under ``torch.random.fork_rng``, so
measuring never changes what training draws.
"""

from __future__ import annotations

import copy
import math
from typing import Any

import numpy as np
import torch

from fgsf.flat import FlatParameters, flatten_parameters
from fgsf.rl.metrics import (
    NETWORKS,
    dormant_fraction,
    feature_ranks,
    last_hidden,
    policy_kl,
    relu_outputs,
)
from fgsf.rl.replay import ReplayBuffer
from fgsf.rl.sac import Agent, UpdateResult

__all__ = ["Diagnostics"]


class Diagnostics:
    def __init__(self, seed: int, probe_size: int, batch_size: int, device: torch.device) -> None:
        self.rng = np.random.default_rng([seed, 1])  # saved in checkpoints as "diag"
        self.probe_size, self.batch_size, self.device = probe_size, batch_size, device
        # The actor's weights at the previous row, for the policy KL between rows.
        self.previous_actor: torch.Tensor | None = None
        self._logged = self._unlogged()  # the KLs and gradient norms of the row's logged update
        # Each network's weights when the agent was last built, for the distance from them.
        self.initial: dict[str, torch.Tensor] = {}
        self._scratch: tuple[torch.nn.Module, FlatParameters] | None = None

    @staticmethod
    def _unlogged() -> dict[str, float]:
        return {f"{k}_{net}": math.nan for k in ("kl", "grad_norm") for net in NETWORKS}

    def logged_update(self, result: UpdateResult) -> None:
        """Keeps the KLs and gradient norms of the update the next row reports."""
        for name, u in result.networks.items():
            self._logged[f"kl_{name}"] = u.update_kl
            self._logged[f"grad_norm_{name}"] = u.grad_norm

    @torch.no_grad()
    def built(self, agent: Agent) -> None:
        """The agent was (re)built: its weights now are those distances are measured from."""
        self.initial = {
            name: net.flat.vector().detach().clone() for name, net in agent.networks.items()
        }

    def row(self, agent: Agent, buffer: ReplayBuffer) -> dict[str, float]:
        cuda = [self.device.index or 0] if self.device.type == "cuda" else []
        with torch.random.fork_rng(devices=cuda):
            # The probe is drawn afresh from the buffer at every row, so dormancy is scored on
            # the data the agent trains on now.
            probe = buffer.sample(self.probe_size, self.rng, self.device)
            batch = buffer.sample(self.batch_size, self.rng, self.device)
            critic_f, actor_f = agent.fisher(batch)
            return {
                "trace_critic": float(critic_f.sum(dtype=torch.float64)),
                "trace_actor": float(actor_f.sum(dtype=torch.float64)),
                **self._plasticity(agent, probe.obs, probe.action),
            }

    @torch.no_grad()
    def _plasticity(self, agent: Agent, obs: torch.Tensor, act: torch.Tensor) -> dict[str, float]:
        hidden = {
            "critic": relu_outputs(agent.critic.module, obs, act),
            "actor": relu_outputs(agent.actor.module, obs),
        }
        now = agent.actor.module(obs)
        kl = math.nan
        if self.previous_actor is not None:
            if self._scratch is None:  # a twin of the actor to hold the previous weights
                twin = copy.deepcopy(agent.actor.module)
                self._scratch = (twin, flatten_parameters(twin))
            previous, flat = self._scratch
            flat.params.copy_(self.previous_actor)
            kl = policy_kl(previous(obs), now)
        self.previous_actor = agent.actor.flat.vector().detach().clone()
        row = {"policy_kl": kl, **self._logged}
        self._logged = self._unlogged()
        for name, h in hidden.items():
            net = agent.networks[name]
            row[f"dormant_{name}"] = dormant_fraction(h, 0.1)
            row[f"dormant_{name}_0025"] = dormant_fraction(h, 0.025)
            ranks = [feature_ranks(f) for f in last_hidden(net.module, h)]
            row[f"erank_{name}"] = float(np.mean([e for e, _ in ranks]))
            row[f"srank_{name}"] = float(np.mean([s for _, s in ranks]))
            params = net.flat.vector()
            row[f"weight_norm_{name}"] = float(params.norm(dtype=torch.float64))
            start = self.initial.get(name)
            row[f"init_distance_{name}"] = (
                float((params - start).norm(dtype=torch.float64)) if start is not None else math.nan
            )
        return row

    def state_dict(self) -> dict[str, Any]:
        """Parameter vectors (no padding), so a checkpoint does not depend on the row layout."""
        return {"previous_actor": self.previous_actor, "initial_weights": self.initial}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.previous_actor = state["previous_actor"]
        self.initial = dict(state["initial_weights"])
