"""What a run costs on this machine, task by task: trained env steps/s of SAC and FGSF at one
thread, the hours of one run at 10^5 steps (the thesis study's protocol) and at 10^6 (the
baseline study's), and ``fgsf study --dry-run``'s estimate of the same runs beside them.

Each (task, method) trains one real run (``Trainer``, every diagnostic on) of
``--learning-starts`` random steps and ``--measured`` learning steps, with one evaluation of
one episode at its end, one at a time in this process at one torch thread. The learning rate
is taken between the first and the last metrics row after learning starts (the first learning
row pays the warm-up); the evaluation cost per episode from the evaluation's timer. A run of N
steps with L random steps and an evaluation of E episodes every V steps then takes

    L / random rate + (N − L) / learning rate + N / V · E · episode seconds

(the thesis study: L = 5,000, E = 10 every V = 5,000; the baseline study: E = 10 every 10,000).
Run two of these side by side (``--tasks`` split in two) to measure as a two-worker study runs.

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
from fgsf.study.spec import BUILTIN, THESIS_PROTOCOL, THESIS_STEPS, StudyRun

# (steps, settings) of the two columns: the thesis study's runs, the baseline study's
# (fgsf train's defaults: 5,000 random steps, 10 evaluation episodes every 10,000).
SETTINGS = (
    (THESIS_STEPS, {k: THESIS_PROTOCOL[k] for k in ("eval_every", "eval_episodes")}),
    (10**6, {}),
)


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


def hours(rate: dict[str, float], cfg: TrainConfig) -> float:
    """The measured rates applied to ``cfg``'s steps, random steps and evaluations."""
    ls = cfg.learning_starts
    seconds = ls / rate["random"] + (cfg.steps - ls) / rate["learning"]
    return (seconds + cfg.steps // cfg.eval_every * cfg.eval_episodes * rate["episode"]) / 3600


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
        "| task | method | env steps/s (learning) | h at 10^5 (thesis) | --dry-run | "
        "h at 10^6 (baseline) | --dry-run | dry-run / measured |"
    )
    print("|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as root:
        for task in args.tasks:
            for method in args.methods:
                rate = measure(task, method, args)
                cells = []
                for steps, settings in SETTINGS:
                    cfg = TrainConfig(
                        task=task, method=method, steps=steps, torch_threads=1, out=root,
                        **settings,
                    )  # fmt: skip
                    run = StudyRun("default", cfg)
                    guess = estimate([run], {})[run.name].seconds / 3600
                    cells.append((hours(rate, cfg), guess))
                (short, short_guess), (full, full_guess) = cells
                print(
                    f"| {task} | {method} | {rate['learning']:.1f} | {short:.2f} | "
                    f"{short_guess:.2f} | {full:.1f} | {full_guess:.1f} | "
                    f"{short_guess / short:.2f}, {full_guess / full:.2f} |",
                    flush=True,
                )


if __name__ == "__main__":
    main()
