"""The learner's batched layers, two ways, side by side: ``torch.baddbmm`` over [K, …] weight
views (what :mod:`fgsf.rl.sac` uses, both critics of every member on one batch axis) against
``torch.func.vmap`` of ``functional_call`` over stacked module states
(``torch.func.stack_module_state``).

Each contender runs forward and backward of K twin critics (SAC's, 256 × 256, batch 256,
cheetah-run's 17 + 6 inputs) to the weights; rounds alternate, the figure is the median.

    python benches/bench_batched_mlp.py [--ks 1 4 16] [--threads 2] [--reps 30] [--rounds 5]
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time

import torch
from torch.func import functional_call, stack_module_state, vmap

from fgsf.rl.networks import NetworkRows, TwinCritic

OBS, ACT, BATCH, HIDDEN = 17, 6, 256, (256, 256)


def bmm(k: int, reps: int) -> float:
    net = NetworkRows(
        TwinCritic(OBS, ACT, HIDDEN), k, 3e-4, target=False, heads=2, device=torch.device("cpu")
    )
    with torch.no_grad():
        net.params.normal_(0, 0.05)
    x = torch.randn(k, BATCH, OBS + ACT).repeat_interleave(2, dim=0)  # one row per critic
    t0 = time.perf_counter()
    for _ in range(reps):
        torch.autograd.grad(net.mlp(net.params, x, None).sum(), [net.params])
    return (time.perf_counter() - t0) / reps


def func_vmap(k: int, reps: int) -> float:
    critics = [TwinCritic(OBS, ACT, HIDDEN) for _ in range(k)]
    params, buffers = stack_module_state(critics)  # type: ignore[arg-type]
    base = copy.deepcopy(critics[0]).to("meta")
    obs, act = torch.randn(k, BATCH, OBS), torch.randn(k, BATCH, ACT)

    def one(p: dict, b: dict, o: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        q1, q2 = functional_call(base, (p, b), (o, a))
        return q1.sum() + q2.sum()

    batched = vmap(one)
    t0 = time.perf_counter()
    for _ in range(reps):
        torch.autograd.grad(batched(params, buffers, obs, act).sum(), list(params.values()))
    return (time.perf_counter() - t0) / reps


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ks", type=int, nargs="+", default=[1, 4, 16])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--reps", type=int, default=30)
    p.add_argument("--rounds", type=int, default=5)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    print(f"twin critic 256x256, batch {BATCH}, forward + backward, {args.threads} threads")
    print("| K | baddbmm ms | vmap ms | vmap / baddbmm |")
    print("|---|---|---|---|")
    for k in args.ks:
        times: dict[str, list[float]] = {"bmm": [], "vmap": []}
        for _ in range(args.rounds):
            times["bmm"].append(bmm(k, args.reps))
            times["vmap"].append(func_vmap(k, args.reps))
        b, v = (1e3 * statistics.median(times[c]) for c in ("bmm", "vmap"))
        print(f"| {k} | {b:.2f} | {v:.2f} | {v / b:.2f} |", flush=True)


if __name__ == "__main__":
    main()
