"""Adam on a member-major ``[K, P]`` buffer: one optimiser per row, the only Adam the harness has.

It is ``torch.optim.Adam``'s update (defaults β = (0.9, 0.999), ε = 1e-8), run by torch's own
fused kernel (``torch._fused_adam_``, one pass over each row) with a step count per row, so
that a reset member restarts its bias correction. Forgetting part of a row (a re-initialised
layer or unit) gives those elements a fresh optimiser's semantics too: their moments start at
zero and their bias correction counts from their own first step, as ``torch.optim.Adam`` does
for a parameter whose state was dropped. Such a row keeps the step at which each element was
last forgotten and is stepped by the elementwise formula here instead, the bias corrections
computed once per distinct age; once its youngest elements are :data:`RETIRE` steps old, where
every correction is 1 in float32, it goes back to the fused kernel. Either way a row's
arithmetic reads that row alone, so its numbers never depend on which rows share the buffer.
"""

from __future__ import annotations

import torch

__all__ = ["BETAS", "EPS", "RowAdam"]

BETAS, EPS = (0.9, 0.999), 1e-8
# Steps after which 1 − β₂ᵗ (and so every bias correction) rounds to 1 in float32: β₂ᵗ < 2^-25.
RETIRE = 20_000


class RowAdam:
    def __init__(self, shape: tuple[int, int], lr: float, device: torch.device) -> None:
        self.lr = lr
        self.m = torch.zeros(shape, device=device)
        self.v = torch.zeros(shape, device=device)
        # Each row's step count, float32 as the fused kernel keeps it (exact to 2^24 steps).
        self.steps = torch.zeros(shape[0], device=device)
        # Rows with part of their moments forgotten: the row step each element was born at,
        # and its distinct values with each element's index among them (made when needed).
        self.born: dict[int, torch.Tensor] = {}
        self._cohorts: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}

    @torch.no_grad()
    def step(self, params: torch.Tensor, grad: torch.Tensor) -> None:
        self.steps += 1  # the fused kernel reads the count; torch.optim.Adam adds it first too
        fused = [k for k in range(params.shape[0]) if k not in self.born]
        if fused:
            b1, b2 = BETAS
            torch._fused_adam_(
                [params[k] for k in fused],
                [grad[k] for k in fused],
                [self.m[k] for k in fused],
                [self.v[k] for k in fused],
                [],
                [self.steps[k] for k in fused],
                lr=self.lr,
                beta1=b1,
                beta2=b2,
                weight_decay=0.0,
                eps=EPS,
                amsgrad=False,
                maximize=False,
            )
        for k in list(self.born):
            self._step_aged(k, params[k], grad[k])

    def _step_aged(self, k: int, params: torch.Tensor, grad: torch.Tensor) -> None:
        """Row ``k``'s step, each element's bias correction from its own age."""
        (b1, b2), m, v = BETAS, self.m[k], self.v[k]
        m.lerp_(grad, 1 - b1)
        v.mul_(b2).addcmul_(grad, grad, value=1 - b2)
        if k not in self._cohorts:
            self._cohorts[k] = torch.unique(self.born[k], return_inverse=True)
        births, index = self._cohorts[k]
        age = (self.steps[k] - births).double()  # exact: both are counts below 2^24
        step_size = (self.lr / (1 - b1**age)).float()[index]
        root_bc2 = (1 - b2**age).sqrt().float()[index]
        params.sub_(m / (v.sqrt() / root_bc2 + EPS) * step_size)
        if float(age.min()) >= RETIRE:  # every correction is 1 now: the fused kernel's again
            del self.born[k], self._cohorts[k]

    @torch.no_grad()
    def forget(self, row: int, columns: torch.Tensor | slice | None = None) -> None:
        """Row ``row``'s moments of ``columns`` (an index tensor or a slice) start afresh, as
        a new optimiser's; without ``columns``, the whole row and its step count."""
        if columns is None:
            self.m[row] = 0.0
            self.v[row] = 0.0
            self.steps[row] = 0.0
            self.born.pop(row, None)
            self._cohorts.pop(row, None)
            return
        self.m[row, columns] = 0.0
        self.v[row, columns] = 0.0
        born = self.born.setdefault(row, torch.zeros_like(self.m[row]))
        born[columns] = self.steps[row]
        self._cohorts.pop(row, None)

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
        self._cohorts.pop(row, None)
