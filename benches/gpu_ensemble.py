"""Update throughput of one ensemble against one single run, on one device (the GPU script).

Aggregate SAC updates per second (K members × updates / wall time) of an
:class:`~fgsf.rl.sac.Learner` of K = 1, 10, 50 members against fgsf's single-run
:class:`~fgsf.rl.sac.SAC`, side by side in this process (contenders alternate round by round),
on batches already on the device (the replay buffer's sampling is the trainer's, left out
here), with the thesis's networks (256 × 256, batch 256) on a cheetah-sized task (17 → 6).
It then projects the thesis's baseline grid (11 tasks × 3 methods × 5 seeds × 10⁶ updates) in
hours at the measured rates. Runs on the CPU too (``--device cpu``), where it is slow.

    python benches/gpu_ensemble.py [--device cuda] [--ks 1 10 50] [--updates 200] [--rounds 3]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from fgsf.rl.replay import Batch
from fgsf.rl.sac import NO_FISHER, SAC, Learner, SACConfig

OBS, ACT, BATCH = 17, 6, 256
BASELINE_RUNS, STEPS = 11 * 3 * 5, 1_000_000


def _batch(shape: tuple[int, ...], device: torch.device) -> Batch:
    def r(*tail: int) -> torch.Tensor:
        return torch.randn(*shape, *tail, device=device)

    return Batch(r(OBS), torch.tanh(r(ACT)), r(), r(OBS), torch.zeros(shape, device=device))


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def single(device: torch.device, updates: int) -> float:
    sac = SAC(OBS, ACT, SACConfig(), device)
    batch = _batch((BATCH,), device)
    sac.update(batch, update_target=True, fisher=NO_FISHER)  # warm-up
    _sync(device)
    t0 = time.perf_counter()
    for _ in range(updates):
        sac.update(batch, update_target=True, fisher=NO_FISHER)
    _sync(device)
    return updates / (time.perf_counter() - t0)


def ensemble(device: torch.device, k: int, updates: int) -> float:
    learner = Learner(k, OBS, ACT, SACConfig(), device)
    for i in range(k):
        learner.member(i)
    batches = [_batch((BATCH,), device) for _ in range(k)]
    none = [NO_FISHER] * k
    learner.update(batches, none, update_target=True)
    _sync(device)
    t0 = time.perf_counter()
    for _ in range(updates):
        learner.update(batches, none, update_target=True)
    _sync(device)
    return k * updates / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--ks", type=int, nargs="+", default=[1, 10, 50])
    p.add_argument("--updates", type=int, default=200)
    p.add_argument("--rounds", type=int, default=3)
    args = p.parse_args()
    device = torch.device(args.device)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
    rates: dict[str, list[float]] = {"single": [], **{f"K={k}": [] for k in args.ks}}
    for _ in range(args.rounds):
        rates["single"].append(single(device, args.updates))
        for k in args.ks:
            rates[f"K={k}"].append(ensemble(device, k, args.updates))
    base = statistics.median(rates["single"])
    print(f"{name}, torch {torch.__version__}, 256x256, batch {BATCH}, {args.rounds} rounds")
    print("| contender | updates/s (all members) | x single run | baseline grid, hours |")
    print("|---|---|---|---|")
    for label, values in rates.items():
        rate = statistics.median(values)
        hours = BASELINE_RUNS * STEPS / rate / 3600
        print(f"| {label} | {rate:.0f} | {rate / base:.2f} | {hours:.0f} |")


if __name__ == "__main__":
    main()
