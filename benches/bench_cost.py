"""What a run costs on this machine, task by task: trained env steps/s of SAC and FGSF at one
thread, the hours of one run at 10^5 and 10^6 steps, and ``fgsf study --dry-run``'s estimate
of the same runs beside them.

Each (task, method) trains one real run (``Trainer``, every diagnostic on) of
``--learning-starts`` random steps and ``--measured`` learning steps, with one evaluation of
one episode at its end, one at a time in this process at one torch thread. The learning rate
is taken between the first and the last metrics row after learning starts (the first learning
row pays the warm-up); the evaluation cost per episode from the evaluation's timer. A run of N
steps at the thesis's protocol (5,000 random steps, an evaluation of 10 episodes every 10,000)
then takes

    5,000 / random rate + (N − 5,000) / learning rate + N / 10,000 · 10 · episode seconds

    python benches/bench_cost.py [--tasks walker-walk quadruped-walk] [--measured 1500]
"""

from __future__ import annotations

import argparse
import platform
import tempfile
from pathlib import Path

import torch

from fgsf.rl.config import TrainConfig
from fgsf.rl.metrics import read_metrics
from fgsf.rl.train import Trainer
from fgsf.study.estimate import estimate
from fgsf.study.spec import BUILTIN, Run

PROTOCOL = {"learning_starts": 5000, "eval_every": 10_000, "eval_episodes": 10}


def _cpu() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor()


def measure(task: str, method: str, args: argparse.Namespace) -> dict[str, float]:
    """Random and learning env steps/s, and seconds per evaluation episode, of a real run."""
    log = args.measured // 3
    with tempfile.TemporaryDirectory() as out:
        cfg = TrainConfig(
            task=task, method=method, steps=args.learning_starts + args.measured,
            learning_starts=args.learning_starts, log_every=log,
            eval_every=args.learning_starts + args.measured, eval_episodes=1,
            checkpoint_every=10**9, torch_threads=1, tensorboard=False, out=out,
        )  # fmt: skip
        Trainer(cfg, progress=False).run()  # its one evaluation: at the last step
        m = read_metrics(cfg.run_dir() / "metrics.csv")
    learning = m["step"] > args.learning_starts
    steps, busy = m["step"][learning], (m["time_total"] - m["time_eval"])[learning]
    random_rate = args.learning_starts / float(
        (m["time_total"] - m["time_eval"])[m["step"] == args.learning_starts][0]
    )
    return {
        "random": random_rate,
        "learning": float((steps[-1] - steps[0]) / (busy[-1] - busy[0])),
        "episode": float(m["time_eval"][-1]),
    }


def hours(rate: dict[str, float], steps: int) -> float:
    ls, every, episodes = (PROTOCOL[k] for k in ("learning_starts", "eval_every", "eval_episodes"))
    seconds = ls / rate["random"] + (steps - ls) / rate["learning"]
    return (seconds + steps // every * episodes * rate["episode"]) / 3600


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", nargs="+", default=list(BUILTIN["baseline"].tasks))
    p.add_argument("--methods", nargs="+", default=["sac", "fgsf"])
    p.add_argument("--learning-starts", type=int, default=1000)
    p.add_argument("--measured", type=int, default=1500, help="learning steps per run")
    args = p.parse_args()
    torch.set_num_threads(1)
    print(f"{_cpu()} ({torch.backends.cpu.get_cpu_capability()}), one torch thread")
    print()
    print(
        "| task | method | env steps/s (learning) | h at 10^5 | h at 10^6 "
        "| --dry-run h at 10^6 | dry-run / measured |"
    )
    print("|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as root:
        for task in args.tasks:
            for method in args.methods:
                rate = measure(task, method, args)
                cfg = TrainConfig(
                    task=task, method=method, steps=10**6, torch_threads=1, out=root,
                    **PROTOCOL,
                )  # fmt: skip
                run = Run("default", cfg)
                guess = estimate([run], {})[run.name].seconds / 3600
                full = hours(rate, 10**6)
                print(
                    f"| {task} | {method} | {rate['learning']:.1f} | {hours(rate, 10**5):.2f} "
                    f"| {full:.1f} | {guess:.1f} | {guess / full:.2f} |",
                    flush=True,
                )


if __name__ == "__main__":
    main()
