"""fgsf.scrub_ against the eager torch expression and the in-place-add memory floor, and the
relative law (per-segment means) and the statistics pass against the plain absolute scrub.

All of them run side by side in one process over the same buffers, interleaved round by round so
that machine noise hits them alike; each time is the median over rounds.

    python benches/bench_scrub.py [--sizes 150000 1000000] [--threads 1 2] [--rounds 30]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import torch

import fgsf
from fgsf import _native

LAM, DAMPING, POWER, MAX_STD = 5e-7, 1e-8, -0.25, 0.01


def median_ns_per_element(fns: dict, n: int, rounds: int) -> dict[str, float]:
    for fn in fns.values():  # warm-up: page faults, thread pools, allocator
        fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            start = time.perf_counter_ns()
            fn()
            times[name].append((time.perf_counter_ns() - start) / n)
    return {name: statistics.median(t) for name, t in times.items()}


def run(sizes: list[int], threads: list[int], rounds: int) -> None:
    print(
        f"# {platform.processor() or platform.machine()}, torch {torch.__version__}, "
        f"fgsf kernel {_native.simd_backend()}"
    )
    print(
        "| n | threads | fgsf.scrub_ ns/elem | torch expression ns/elem | add_ floor ns/elem "
        "| torch / fgsf | fgsf / floor | relative / absolute | relative + stats / relative |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    c = LAM**0.25
    for n in sizes:
        gen = torch.Generator().manual_seed(0)
        params = torch.zeros(n)
        fisher = torch.rand(n, generator=gen) * 1e3
        other = torch.randn(n, generator=gen)
        segments = [n * k // 6 for k in range(1, 7)]
        for t in threads:
            torch.set_num_threads(t)
            fgsf.set_num_threads(t)
            fns = {
                "fgsf": lambda: fgsf.scrub_(
                    params, fisher, LAM, damping=DAMPING, power=POWER, max_std=MAX_STD
                ),
                "torch": lambda: params.add_(
                    c * (fisher + DAMPING).pow(POWER).clamp(max=MAX_STD) * torch.randn_like(params)
                ),
                "floor": lambda: params.add_(other),
                # Six segments, like a critic's weight and bias tensors.
                "relative": lambda: fgsf.scrub_(
                    params, fisher, LAM, law="relative", segments=segments
                ),
                "stats": lambda: fgsf.scrub_(
                    params, fisher, LAM, law="relative", segments=segments, stats=True
                ),
            }
            r = median_ns_per_element(fns, n, rounds)
            print(
                f"| {n:,} | {t} | {r['fgsf']:.2f} | {r['torch']:.2f} | {r['floor']:.2f} "
                f"| {r['torch'] / r['fgsf']:.1f}× | {r['fgsf'] / r['floor']:.1f}× "
                f"| {r['relative'] / r['fgsf']:.2f}× | {r['stats'] / r['relative']:.2f}× |"
            )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--sizes", type=int, nargs="+", default=[150_000, 1_000_000])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--rounds", type=int, default=30)
    args = parser.parse_args()
    run(args.sizes, args.threads, args.rounds)


if __name__ == "__main__":
    main()
