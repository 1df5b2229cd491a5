"""One single run's training speed under two versions of fgsf's Python code, side by side.

Two versions cannot share a process, so rounds alternate two subprocesses that differ only in
``PYTHONPATH``: the installed fgsf, and ``--baseline``, the ``python/`` folder of another
checkout (with its own ``fgsf/_native*.so``, or a copy of the installed one when the kernel
did not change). Each trains the same single run (SAC, one torch thread) and reports steps per
second over ``Trainer.run`` alone, start-up excluded; the figure is the median over rounds.

    git worktree add /tmp/old REV && cp python/fgsf/_native*.so /tmp/old/python/fgsf/
    python benches/bench_versions.py --baseline /tmp/old/python [--task cheetah-run]
                                     [--steps 2000] [--learning-starts 200] [--rounds 5]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile

CHILD = """
import json, sys, tempfile, time
import torch
from fgsf.rl.config import TrainConfig
from fgsf.rl.train import Trainer
task, steps, starts = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
with tempfile.TemporaryDirectory() as out:
    cfg = TrainConfig(task=task, steps=steps, learning_starts=starts, eval_every=steps,
                      eval_episodes=1, log_every=max(1, steps // 4), checkpoint_every=steps,
                      torch_threads=1, tensorboard=False, out=out)
    trainer = Trainer(cfg, progress=False)
    t0 = time.perf_counter()
    trainer.run()
    print(json.dumps({"rate": steps / (time.perf_counter() - t0)}))
"""


def rate(pythonpath: str | None, args: argparse.Namespace) -> float:
    env = {**os.environ, "RAYON_NUM_THREADS": "1"}
    if pythonpath is not None:
        env["PYTHONPATH"] = pythonpath
    with tempfile.TemporaryDirectory() as cwd:  # not the checkout: its python/ is not on the path
        out = subprocess.run(
            [sys.executable, "-c", CHILD, args.task, str(args.steps), str(args.learning_starts)],
            check=True,
            capture_output=True,
            text=True,
            env=env,
            cwd=cwd,
        )
    return float(json.loads(out.stdout.strip().splitlines()[-1])["rate"])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--baseline", required=True, help="python/ folder of the other version")
    p.add_argument("--task", default="cheetah-run")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--learning-starts", type=int, default=200)
    p.add_argument("--rounds", type=int, default=5)
    args = p.parse_args()
    rates: dict[str, list[float]] = {"baseline": [], "current": []}
    for _ in range(args.rounds):
        rates["baseline"].append(rate(args.baseline, args))
        rates["current"].append(rate(None, args))
    base, now = (statistics.median(rates[k]) for k in ("baseline", "current"))
    print(f"{args.task}, {args.steps} steps ({args.learning_starts} before learning), 1 thread")
    for k, values in rates.items():
        print(f"{k}: median {statistics.median(values):.2f} steps/s, rounds {values}")
    print(f"current / baseline: {now / base:.4f}")


if __name__ == "__main__":
    main()
