"""What FGSF costs in someone else's loop: ``docs/examples/sac_pendulum.py`` timed with its five
FGSF lines and without them, side by side in one process (alternating, ``--repeats`` times
each; without, ``fgsf.Scrubber`` is a class that does nothing), and the kernel's own time per
scrub of the example's networks (the twin critic: 2 × 67,329 weights; the actor 67,330).

    python benches/bench_own_loop.py [--steps 3000] [--repeats 3]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import runpy
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

import fgsf
from fgsf.rl import provenance

EXAMPLE = Path(__file__).resolve().parents[1] / "docs" / "examples" / "sac_pendulum.py"


class NoScrubber:
    """``fgsf.Scrubber`` without FGSF: the example with its FGSF lines deleted."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        pass

    def step(self, *args: object) -> None:
        return None


def run_example(steps: int, scrub: bool) -> float:
    """Seconds the example takes for ``steps`` (1,000 of them before learning starts)."""
    real = fgsf.Scrubber
    fgsf.Scrubber = real if scrub else NoScrubber  # type: ignore[misc]
    argv = sys.argv
    sys.argv = [str(EXAMPLE), "--steps", str(steps)]
    try:
        t0 = time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()):
            runpy.run_path(str(EXAMPLE), run_name="__main__")
        return time.perf_counter() - t0
    finally:
        fgsf.Scrubber, sys.argv = real, argv  # type: ignore[misc]


def per_call(repeats: int = 200) -> dict[str, float]:
    """Milliseconds of one scrub (``Scrubber.step`` on its scrubbing call) and of one booking
    step, on the example's twin critic."""
    q = [
        nn.Sequential(
            nn.Linear(4, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, 1)
        )
        for _ in range(2)
    ]
    scrubber = fgsf.Scrubber(q, every=1)
    for net in q:
        net(torch.randn(256, 4)).sum().backward()
    t0 = time.perf_counter()
    for _ in range(repeats):
        scrubber.step()
    scrub = (time.perf_counter() - t0) / repeats
    booking = fgsf.Scrubber(q, every=10**9)
    t0 = time.perf_counter()
    for _ in range(repeats):
        booking.step()
    return {"scrub": scrub * 1e3, "book": (time.perf_counter() - t0) / repeats * 1e3}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=3_000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    fgsf.set_num_threads(1)
    machine = provenance.collect()
    print(f"CPU: {machine['cpu']} ({machine['cpu_capability']}), torch {machine['torch']}")
    times: dict[bool, list[float]] = {True: [], False: []}
    for _ in range(args.repeats):
        for scrub in (False, True):
            times[scrub].append(run_example(args.steps, scrub))
    plain, with_fgsf = (float(np.median(times[s])) for s in (False, True))
    print(
        f"sac_pendulum.py, {args.steps:,} steps: {plain:.1f} s without FGSF, {with_fgsf:.1f} s "
        f"with (median of {args.repeats}): ratio {with_fgsf / plain:.3f}"
    )
    calls = per_call()
    print(
        f"per call on the twin critic: a scrub {calls['scrub']:.2f} ms, a booking step "
        f"{calls['book']:.3f} ms"
    )


if __name__ == "__main__":
    main()
