"""The pilot that chose the defaults of ``--damping`` and ``--max-std``.

Runs SAC and FGSF (λ = 5e-7) with several noise caps on a few tasks, two runs at a time with
one thread each, then prints a table of the last logged row of each run.

    python benches/calibrate.py --out /tmp/pilot [--tasks cheetah-run quadruped-run]
                                [--caps none 0.01 0.001] [--steps 20000] [--seed 0]
                                [--summarize-only]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from fgsf.metrics import read_metrics


def command(task: str, method: str, cap: str | None, args: argparse.Namespace) -> list[str]:
    out = Path(args.out) / ("sac" if cap is None else f"cap_{cap}")
    cmd = [sys.executable, "-m", "fgsf.cli", "train", "--task", task, "--method", method,
           "--steps", str(args.steps), "--seed", str(args.seed), "--torch-threads", "1",
           "--log-every", "1000", "--eval-every", "10000", "--eval-episodes", "5",
           "--checkpoint-every", "100000", "--no-tensorboard", "--out", str(out)]
    return cmd + ([] if cap is None else ["--max-std", cap])


def last_row(run_dir: Path) -> dict[str, float] | None:
    path = run_dir / "metrics.csv"
    if not path.exists():
        return None
    data = read_metrics(path)
    return {name: float(column[-1]) for name, column in data.items()} if len(data["step"]) else None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True)
    parser.add_argument("--tasks", nargs="+", default=["cheetah-run", "quadruped-run"])
    parser.add_argument("--caps", nargs="+", default=["none", "0.01", "0.001"])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--summarize-only", action="store_true")
    args = parser.parse_args()
    runs = [(t, "sac", None) for t in args.tasks] + [(t, "fgsf", c) for t in args.tasks for c in args.caps]
    if not args.summarize_only:
        with ThreadPoolExecutor(max_workers=2) as pool:
            list(pool.map(lambda r: subprocess.run(command(*r, args), check=False,
                                                   capture_output=True), runs))
    print(f"| task | method | max_std | eval return | Tr(F) critic | Tr(F) actor | critic loss "
          f"(step {args.steps}) |")
    print("|---|---|---|---|---|---|---|")
    for task, method, cap in runs:
        folder = Path(args.out) / ("sac" if cap is None else f"cap_{cap}")
        row = last_row(folder / task / method / f"seed{args.seed}")
        if row is None:
            print(f"| {task} | {method} | {cap or '–'} | (missing) | | | |")
            continue
        print(f"| {task} | {method} | {cap or '–'} | {row['eval_return']:.1f} | "
              f"{row['trace_critic']:.3g} | {row['trace_actor']:.3g} | {row['critic_loss']:.3g} |")


if __name__ == "__main__":
    main()
