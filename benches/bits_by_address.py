"""Which operations on a member's path give other bits for the same numbers at another address,
thread count or batch size, on this CPU.

Each operation runs on the same inputs with its weights copied to 16 addresses (offsets of
0..15 float32 elements from a 64-byte boundary), at one and two torch threads, and the table
counts the distinct results. The layout of fgsf.rl.networks puts every member's weights at
a single run's address modulo 64, so an operation that depends on the address alone does not
change a member's numbers; one that depends on the thread count does, for runs at more than
one thread. Batch sizes are those a run uses: 1 (acting, evaluation), the probe's 64, and the
update's and Fisher's 256.

    python benches/bits_by_address.py
"""

from __future__ import annotations

import platform
from collections.abc import Callable
from pathlib import Path

import torch
import torch.nn.functional as F

import fgsf

OUT, IN = 256, 67  # a hidden layer fed by a locomotion task's observation and action
CRITIC = 2 * (IN * OUT + OUT + OUT * OUT + OUT + OUT + 1)  # a twin critic's parameters


def _cpu() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor()


def _placed(t: torch.Tensor, offset: int) -> torch.Tensor:
    """``t``'s values at ``offset`` elements past a fresh (64-byte aligned) allocation."""
    base = torch.zeros(t.numel() + 16)
    view = base[offset : offset + t.numel()].view_as(t)
    view.copy_(t)
    return view


def _ops() -> dict[str, tuple[Callable[[torch.Tensor], torch.Tensor], torch.Tensor]]:
    """Each operation as a function of the tensor that gets moved, and that tensor."""
    g = torch.Generator().manual_seed(0)
    w = torch.randn(OUT, IN, generator=g) / IN**0.5
    b = torch.randn(OUT, generator=g)
    x = {n: torch.randn(n, IN, generator=g) for n in (1, 8, 64, 256)}
    delta = torch.randn(256, OUT, generator=g)
    grad = torch.randn(CRITIC, generator=g)
    ops: dict[str, tuple[Callable[[torch.Tensor], torch.Tensor], torch.Tensor]] = {}
    for n, xs in x.items():
        ops[f"linear, batch {n}"] = (lambda w, xs=xs: F.linear(xs, w, b), w)
    ops["baddbmm [2, 256, in] (the update)"] = (
        lambda w: torch.baddbmm(
            b.expand(2, 1, OUT), x[256].expand(2, -1, -1), w.mT.expand(2, -1, -1)
        ),
        w,
    )
    ops["(δ²)ᵀ(a²), batch 256 (the Fisher)"] = (
        lambda a: delta.square().T @ a.square(),
        x[256],
    )
    ops["float64 sum of squares (norms, dose)"] = (
        lambda v: v.square().sum(dtype=torch.float64).reshape(1),
        grad,
    )

    # Both step the placed copy in place: a clone would be a fresh, aligned allocation.
    def adam(p: torch.Tensor) -> torch.Tensor:
        m, v = torch.zeros_like(p), torch.zeros_like(p)
        kw = dict(lr=3e-4, beta1=0.9, beta2=0.999, weight_decay=0.0, eps=1e-8)
        torch._fused_adam_([p], [grad], [m], [v], [], [torch.tensor(1.0)], **kw,
                           amsgrad=False, maximize=False)  # fmt: skip
        return p

    ops["fused Adam step"] = (adam, grad.clone())

    def scrub(p: torch.Tensor) -> torch.Tensor:
        fgsf.scrub_(p, grad.square(), 5e-7, seed=3)
        return p

    ops["fgsf.scrub_ (the kernel)"] = (scrub, grad.clone())
    return ops


def main() -> None:
    print(f"{_cpu()}, torch {torch.__version__} ({torch.backends.cpu.get_cpu_capability()})")
    print()
    print("| operation | distinct results over 16 addresses (1 thread) | 1 vs 2 threads |")
    print("|---|---|---|")
    for name, (op, moved) in _ops().items():
        by_thread = {}
        for threads in (1, 2):
            torch.set_num_threads(threads)
            fgsf.set_num_threads(threads)
            outs = {op(_placed(moved, k)).numpy().tobytes() for k in range(16)}
            by_thread[threads] = outs
        same = "same" if by_thread[1] == by_thread[2] else "differ"
        print(f"| {name} | {len(by_thread[1])} | {same} |")


if __name__ == "__main__":
    main()
