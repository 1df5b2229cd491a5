"""Study throughput: N local workers on N cores against N × one run alone.

    python benches/bench_study.py [--workers 2] [--steps 3000] [--rounds 2]

Each round times one run alone on one worker (one thread), then N runs (seeds 0..N-1) on N
workers (one thread each), both through the study runner, wall clock from submission to the
last exit (process start-up included: a study pays it too). Rounds alternate the two so that
drift of this shared machine hits both. Target: total env steps/s with N workers ≥ 0.8 × N ×
one run's steps/s.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from fgsf.study.runner import LocalBackend, run_study
from fgsf.study.spec import Study


def _timed(root: Path, seeds: int, steps: int, task: str) -> float:
    study = Study(
        "bench",
        ("sac",),
        (task,),
        seeds=tuple(range(seeds)),
        steps=steps,
        overrides={
            "learning_starts": 1000,
            "eval_every": steps,
            "eval_episodes": 1,
            "log_every": 500,
            "checkpoint_every": steps,
            "torch_threads": 1,
            "tensorboard": False,
        },
    )
    runs = study.runs(root)
    t0 = time.perf_counter()
    failed = run_study(
        runs, root, LocalBackend(seeds, threads=1), progress=False, on_event=lambda _: None
    )
    assert not failed, failed
    return time.perf_counter() - t0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--task", default="walker-walk")
    args = p.parse_args()
    n = args.workers
    single, parallel = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            single.append(args.steps / _timed(Path(tmp) / f"single{r}", 1, args.steps, args.task))
            parallel.append(
                n * args.steps / _timed(Path(tmp) / f"parallel{r}", n, args.steps, args.task)
            )
            print(
                f"round {r}: one run {single[-1]:.1f} steps/s; "
                f"{n} workers {parallel[-1]:.1f} steps/s in all; "
                f"ratio {parallel[-1] / (n * single[-1]):.3f}",
                flush=True,
            )
    one, all_ = sum(single) / len(single), sum(parallel) / len(parallel)
    print(
        f"{args.task}, {args.steps} steps per run, hidden 256, batch 256: "
        f"one run {one:.1f} steps/s, {n} workers {all_:.1f} steps/s = "
        f"{all_ / (n * one):.3f} × {n} × one run (target ≥ 0.8)"
    )


if __name__ == "__main__":
    main()
