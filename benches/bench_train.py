"""Training throughput, side by side in one process: fgsf's SAC, its overheads, and SB3's SAC.

For each task and thread count, every contender trains the same number of environment steps
from the same seed with the same networks, batch and learning start:

- ``sac``: fgsf's SAC, diagnostics at the default interval (``--log-every 1000``);
- ``sac-nodiag``: the same with diagnostics off (one log row at the end), for their overhead;
- ``fgsf``: FGSF (λ = 5e-7, every 10 updates, both networks), for its overhead over ``sac``;
- ``fgsf-kfac``: the same with the Kronecker-factored Fisher (roots every 10 scrubs);
- ``sb3``: Stable-Baselines3's SAC on the same task through a gymnasium wrapper.

Contenders alternate round by round; each figure is the median over rounds.

    python benches/bench_train.py [--tasks walker-walk humanoid-run] [--threads 1 2]
                                  [--steps 1500] [--learning-starts 500] [--rounds 3]
                                  [--contenders sac sac-nodiag fgsf fgsf-kfac sb3]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

import fgsf
from fgsf.rl.config import TrainConfig
from fgsf.rl.train import Trainer


def run_fgsf(
    task: str,
    method: str,
    threads: int,
    steps: int,
    learning_starts: int,
    log_every: int,
    out: Path,
    **settings: object,
) -> tuple[float, float]:
    """(wall seconds of the whole loop, seconds spent in updates) for one fgsf run."""
    cfg = TrainConfig(
        task=task,
        method=method,
        steps=steps,
        learning_starts=learning_starts,
        log_every=log_every,
        eval_every=10**9,
        checkpoint_every=10**9,
        torch_threads=threads,
        tensorboard=False,
        out=str(out),
        **settings,
    )  # type: ignore[arg-type]
    trainer = Trainer(cfg, progress=False)
    t0 = time.perf_counter()
    trainer.run()
    wall = time.perf_counter() - t0
    timers = trainer.runs[0].state.timers
    return wall, timers["update"] + timers["fisher"] + timers["scrub"]


def run_sb3(task: str, threads: int, steps: int, learning_starts: int) -> tuple[float, float]:
    from sb3_gym import make_sb3_sac

    torch.set_num_threads(threads)
    model = make_sb3_sac(task, 0, learning_starts)
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps)
    wall = time.perf_counter() - t0
    return wall, float("nan")


CONTENDERS = ("sac", "sac-nodiag", "fgsf", "fgsf-kfac", "sb3")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--tasks", nargs="+", default=["walker-walk", "humanoid-run"])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--learning-starts", type=int, default=500)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--contenders", nargs="+", choices=CONTENDERS, default=list(CONTENDERS))
    parser.add_argument("--no-sb3", action="store_true", help="skip Stable-Baselines3")
    args = parser.parse_args()
    updates = args.steps - args.learning_starts
    print(
        f"# {args.steps} env steps, {updates} updates after {args.learning_starts} random steps, "
        f"median of {args.rounds} rounds; fgsf kernel {fgsf._native.simd_backend()}"
    )
    print("| task | threads | contender | env steps/s | updates/s | wall s | vs sac |")
    print("|---|---|---|---|---|---|---|")
    for task in args.tasks:
        for threads in args.threads:
            walls: dict[str, list[float]] = {}
            update_s: dict[str, list[float]] = {}
            contenders = ["sac"] + [
                c for c in args.contenders if c != "sac" and not (c == "sb3" and args.no_sb3)
            ]
            for _ in range(args.rounds):
                for name in contenders:
                    with tempfile.TemporaryDirectory() as tmp:
                        if name == "sb3":
                            wall, upd = run_sb3(task, threads, args.steps, args.learning_starts)
                        else:
                            method = "fgsf" if name.startswith("fgsf") else "sac"
                            log_every = args.steps if name == "sac-nodiag" else 1000
                            extra = {"fisher_structure": "kfac"} if name == "fgsf-kfac" else {}
                            wall, upd = run_fgsf(
                                task,
                                method,
                                threads,
                                args.steps,
                                args.learning_starts,
                                log_every,
                                Path(tmp),
                                **extra,
                            )
                    walls.setdefault(name, []).append(wall)
                    update_s.setdefault(name, []).append(upd)
            base = statistics.median(walls["sac"])
            for name in contenders:
                wall = statistics.median(walls[name])
                upd = statistics.median(update_s[name])
                ups = f"{updates / upd:.1f}" if np.isfinite(upd) else "–"
                print(
                    f"| {task} | {threads} | {name} | {args.steps / wall:.1f} | {ups} | "
                    f"{wall:.1f} | {wall / base:.3f}× |",
                    flush=True,
                )


if __name__ == "__main__":
    main()
