"""The diagnostics of a metrics row, with the state they keep from one row to the next.

Per row (definitions in :mod:`fgsf.rl.metrics`): Tr(F) of critic and actor on a fresh replay
batch, dormant fractions on a fresh probe batch, the KLs of the row's logged update, and the
policy KL between the previous row's actor and the current one. The draws come from the
diagnostics' own generator and run under ``torch.random.fork_rng``, so measuring never changes
what training draws.
"""

from __future__ import annotations

import copy
import math
from typing import Any

import numpy as np
import torch

from fgsf.flat import FlatParameters, flatten_parameters
from fgsf.rl.metrics import dormant_fraction, policy_kl, relu_outputs
from fgsf.rl.replay import ReplayBuffer
from fgsf.rl.sac import Agent, UpdateResult

__all__ = ["Diagnostics"]


class Diagnostics:
    def __init__(self, seed: int, probe_size: int, batch_size: int, device: torch.device) -> None:
        self.rng = np.random.default_rng([seed, 1])  # saved in checkpoints as "diag"
        self.probe_size, self.batch_size, self.device = probe_size, batch_size, device
        # The actor's weights at the previous row, for the policy KL between rows.
        self.previous_actor: torch.Tensor | None = None
        self.update_kl = {"critic": math.nan, "actor": math.nan}  # of the row's logged update
        self._scratch: tuple[torch.nn.Module, FlatParameters] | None = None

    def logged_update(self, result: UpdateResult) -> None:
        """Keeps the KLs of the update the next row reports."""
        self.update_kl = {name: u.update_kl for name, u in result.networks.items()}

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
        critic_h = relu_outputs(agent.critic.module, obs, act)
        actor_h = relu_outputs(agent.actor.module, obs)
        now = agent.actor.module(obs)
        kl = math.nan
        if self.previous_actor is not None:
            if self._scratch is None:  # a twin of the actor to hold the previous weights
                twin = copy.deepcopy(agent.actor.module)
                self._scratch = (twin, flatten_parameters(twin))
            previous, flat = self._scratch
            flat.params.copy_(self.previous_actor)
            kl = policy_kl(previous(obs), now)
        self.previous_actor = agent.actor.flat.params.detach().clone()
        row = {
            "dormant_critic": dormant_fraction(critic_h, 0.1),
            "dormant_actor": dormant_fraction(actor_h, 0.1),
            "dormant_critic_0025": dormant_fraction(critic_h, 0.025),
            "dormant_actor_0025": dormant_fraction(actor_h, 0.025),
            "kl_critic": self.update_kl["critic"],
            "kl_actor": self.update_kl["actor"],
            "policy_kl": kl,
        }
        self.update_kl = {"critic": math.nan, "actor": math.nan}
        return row

    def state_dict(self) -> dict[str, Any]:
        return {"previous_actor": self.previous_actor}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.previous_actor = state["previous_actor"]
