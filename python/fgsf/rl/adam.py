"""Adam on a member-major ``[K, P]`` buffer: one optimiser per row, the only Adam the harness has.

It is ``torch.optim.Adam``'s update (defaults β = (0.9, 0.999), ε = 1e-8), elementwise, with
a step count per row, so that a reset member restarts its bias correction. Forgetting part of a
row (a re-initialised layer or unit) gives those elements a fresh optimiser's semantics too:
their moments start at zero and their bias correction counts from their own first step, as
``torch.optim.Adam`` does for a parameter whose state was dropped. Such a row keeps the step at
which each element was last forgotten and is stepped alone; every other row takes the shared
vectorised path, whose arithmetic is the same element for element, so a row's numbers never
depend on which rows share the buffer.
"""

from __future__ import annotations

import torch

__all__ = ["BETAS", "EPS", "RowAdam"]

BETAS, EPS = (0.9, 0.999), 1e-8


class RowAdam:
    def __init__(self, shape: tuple[int, int], lr: float, device: torch.device) -> None:
        self.lr = lr
        self.m = torch.zeros(shape, device=device)
        self.v = torch.zeros(shape, device=device)
        self.steps = torch.zeros(shape[0], 1, dtype=torch.float64, device=device)
        # Rows with part of their moments forgotten: the row step each element was born at.
        self.born: dict[int, torch.Tensor] = {}

    def _bias_corrections(self, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Step size lr / (1 − β₁ᵗ) and √(1 − β₂ᵗ), computed in float64, used in float32."""
        b1, b2 = BETAS
        return (self.lr / (1 - b1**t)).float(), (1 - b2**t).sqrt().float()

    @torch.no_grad()
    def step(self, params: torch.Tensor, grad: torch.Tensor) -> None:
        b1, b2 = BETAS
        m, v = self.m, self.v
        self.steps += 1
        m.lerp_(grad, 1 - b1)
        v.mul_(b2).addcmul_(grad, grad, value=1 - b2)
        step_size, root_bc2 = self._bias_corrections(self.steps)
        if not self.born:
            params.sub_(m / (v.sqrt() / root_bc2 + EPS) * step_size)
            return
        delta = m / (v.sqrt() / root_bc2 + EPS) * step_size
        for k, born in self.born.items():
            size, root = self._bias_corrections(self.steps[k] - born)
            delta[k] = m[k] / (v[k].sqrt() / root + EPS) * size
        params.sub_(delta)

    @torch.no_grad()
    def forget(self, row: int, columns: torch.Tensor | slice | None = None) -> None:
        """Row ``row``'s moments of ``columns`` (an index tensor or a slice) start afresh, as
        a new optimiser's; without ``columns``, the whole row and its step count."""
        if columns is None:
            self.m[row] = 0.0
            self.v[row] = 0.0
            self.steps[row] = 0.0
            self.born.pop(row, None)
            return
        self.m[row, columns] = 0.0
        self.v[row, columns] = 0.0
        born = self.born.setdefault(row, torch.zeros_like(self.m[row], dtype=torch.float64))
        born[columns] = self.steps[row]

    def state_dict(self, row: int) -> dict[str, torch.Tensor]:
        state = {
            "m": self.m[row].clone(),
            "v": self.v[row].clone(),
            "steps": self.steps[row].clone(),
        }
        if row in self.born:
            state["born"] = self.born[row].clone()
        return state

    @torch.no_grad()
    def load_state_dict(self, row: int, state: dict[str, torch.Tensor]) -> None:
        self.m[row] = state["m"]
        self.v[row] = state["v"]
        self.steps[row] = state["steps"]
        if "born" in state:
            self.born[row] = state["born"].to(self.m.device).clone()
        else:
            self.born.pop(row, None)
