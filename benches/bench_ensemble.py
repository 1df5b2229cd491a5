"""Ensembles on the CPU: one K-member ensemble against the same K runs as study workers.

For each K, side by side in one invocation (contenders alternate round by round):

- ``workers``: the K runs as ``fgsf train`` processes, two at a time (a local study on two
  cores: one torch thread each);
- ``ensemble``: the K runs as one ``fgsf ensemble`` process with both cores (two threads).

Both train the same K configurations (seeds 0…K-1, SAC), so each reports aggregate environment
steps per second, K × steps / wall time, process start-up included. From the ensemble's
members' summaries it also reports the environment and update seconds per environment step
(each member's share of the batched update), the split that says where an ensemble's time goes.

    python benches/bench_ensemble.py [--ks 2 4 8] [--task cheetah-run] [--steps 600]
                                     [--learning-starts 100] [--rounds 1]
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from fgsf.rl.config import TrainConfig, to_flags


def _config(args: argparse.Namespace, out: Path, seed: int, threads: int) -> TrainConfig:
    return TrainConfig(
        task=args.task,
        method="sac",
        seed=seed,
        steps=args.steps,
        learning_starts=args.learning_starts,
        eval_every=args.steps,
        eval_episodes=1,
        log_every=max(1, args.steps // 2),
        checkpoint_every=args.steps,
        torch_threads=threads,
        tensorboard=False,
        out=str(out),
    )


def _env() -> dict[str, str]:
    return {**os.environ, "RAYON_NUM_THREADS": "1"}


def _cli(*argv: str) -> None:
    subprocess.run(
        [sys.executable, "-m", "fgsf.cli", *argv], check=True, capture_output=True, env=_env()
    )


def workers(args: argparse.Namespace, k: int, out: Path) -> float:
    cfgs = [_config(args, out, s, threads=1) for s in range(k)]
    t0 = time.perf_counter()
    with cf.ThreadPoolExecutor(2) as pool:
        list(pool.map(lambda c: _cli("train", *to_flags(c)), cfgs))
    return time.perf_counter() - t0


def ensemble(args: argparse.Namespace, k: int, out: Path) -> tuple[float, float, float]:
    cfgs = [_config(args, out, s, threads=2) for s in range(k)]
    members = out / "members.json"
    members.write_text(json.dumps([json.loads(c.to_json()) for c in cfgs]))
    t0 = time.perf_counter()
    _cli("ensemble", "--members", str(members))
    wall = time.perf_counter() - t0
    timers = [json.loads((c.run_dir() / "summary.json").read_text())["time_seconds"] for c in cfgs]
    env = sum(t["env"] for t in timers) / (k * args.steps)
    update = sum(t["update"] + t["fisher"] for t in timers) / (k * args.steps)
    return wall, env, update


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ks", type=int, nargs="+", default=[2, 4, 8])
    p.add_argument("--task", default="cheetah-run")
    p.add_argument("--steps", type=int, default=600)
    p.add_argument("--learning-starts", type=int, default=100)
    p.add_argument("--rounds", type=int, default=1)
    p.add_argument("--contenders", nargs="+", default=["workers", "ensemble"])
    args = p.parse_args()
    print(f"{args.task}, {args.steps} steps ({args.learning_starts} before learning), SAC 256x256")
    print("| K | contender | wall s | aggregate steps/s | ensemble/workers | env ms | update ms |")
    print("|---|---|---|---|---|---|---|")
    for k in args.ks:
        walls: dict[str, list[float]] = {c: [] for c in args.contenders}
        split: list[tuple[float, float]] = []
        for _ in range(args.rounds):
            for c in args.contenders:
                with tempfile.TemporaryDirectory() as d:
                    if c == "workers":
                        walls[c].append(workers(args, k, Path(d)))
                    else:
                        wall, env, update = ensemble(args, k, Path(d))
                        walls[c].append(wall)
                        split.append((env, update))
        rate = {c: k * args.steps / statistics.median(w) for c, w in walls.items()}
        for c in args.contenders:
            ratio = rate[c] / rate["workers"] if "workers" in rate else float("nan")
            env_ms = update_ms = "–"
            if c == "ensemble" and split:
                env_ms = f"{1e3 * statistics.median(e for e, _ in split):.2f}"
                update_ms = f"{1e3 * statistics.median(u for _, u in split):.2f}"
            print(
                f"| {k} | {c} | {statistics.median(walls[c]):.1f} | {rate[c]:.1f} | "
                f"{ratio:.2f} | {env_ms} | {update_ms} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
