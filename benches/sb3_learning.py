"""Does fgsf's SAC learn like an independent implementation? Stable-Baselines3's SAC and
fgsf's, same task, budget, seeds, networks and evaluation protocol, learning curves side by side.

Both train from ``--learning-starts`` uniformly random actions, one update per step, and are
evaluated every ``--eval-every`` steps on ``--eval-episodes`` episodes with the mean action, in a
task seeded as fgsf's trainer seeds its evaluations (``seed + 1``, reseeded to
``seed · 100003 + k`` at the k-th evaluation). Each (implementation, seed) is one process with
one torch thread; results go to ``OUT/IMPL-seedN.json`` and a rerun skips the finished ones.

    python benches/sb3_learning.py --out /tmp/sb3-walker [--task walker-stand] [--seeds 0 1 2]
                                   [--steps 16000] [--jobs 2]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

IMPLS = ("fgsf", "sb3")


def _sb3_curve(args: argparse.Namespace, seed: int) -> list[tuple[int, float]]:
    from stable_baselines3.common.callbacks import BaseCallback

    from fgsf.rl.envs import DMCEnv, evaluate
    from sb3_gym import make_sb3_sac

    eval_env, curve = DMCEnv(args.task, seed + 1), []

    class Evaluate(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % args.eval_every == 0:
                mean = evaluate(
                    eval_env,
                    lambda obs: self.model.predict(obs, deterministic=True)[0],
                    episodes=args.eval_episodes,
                    seed=seed,
                    index=len(curve),
                )
                curve.append((self.num_timesteps, mean))
            return True

    make_sb3_sac(args.task, seed, args.learning_starts).learn(args.steps, callback=Evaluate())
    return curve


def _fgsf_curve(args: argparse.Namespace, seed: int) -> list[tuple[int, float]]:
    from fgsf.rl.config import TrainConfig
    from fgsf.rl.metrics import read_metrics
    from fgsf.rl.train import Trainer
    from fgsf.study.results import RunRecord, eval_curve

    with tempfile.TemporaryDirectory() as tmp:
        cfg = TrainConfig(
            task=args.task,
            method="sac",
            seed=seed,
            steps=args.steps,
            learning_starts=args.learning_starts,
            eval_every=args.eval_every,
            eval_episodes=args.eval_episodes,
            log_every=args.eval_every,
            checkpoint_every=10**9,
            torch_threads=1,
            tensorboard=False,
            out=tmp,
        )
        Trainer(cfg, progress=False).run()
        record = RunRecord("", cfg, read_metrics(cfg.run_dir() / "metrics.csv"), True)
        steps, returns = eval_curve(record)
    return [(int(s), float(r)) for s, r in zip(steps, returns)]


def _run(job: tuple[argparse.Namespace, str, int]) -> Path:
    args, impl, seed = job
    import torch

    torch.set_num_threads(1)
    torch.manual_seed(seed)
    curve = (_sb3_curve if impl == "sb3" else _fgsf_curve)(args, seed)
    path = args.out / f"{impl}-seed{seed}.json"
    path.write_text(json.dumps({"impl": impl, "seed": seed, "task": args.task, "curve": curve}))
    return path


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--task", default="walker-stand")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=16_000)
    parser.add_argument("--learning-starts", type=int, default=1000)
    parser.add_argument("--eval-every", type=int, default=2000)
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    jobs = [
        (args, impl, seed)
        for seed in args.seeds
        for impl in IMPLS
        if not (args.out / f"{impl}-seed{seed}.json").exists()
    ]
    with ProcessPoolExecutor(args.jobs) as pool:
        for path in pool.map(_run, jobs):
            print(f"wrote {path}", file=sys.stderr, flush=True)
    curves = {
        impl: [
            json.loads((args.out / f"{impl}-seed{s}.json").read_text())["curve"] for s in args.seeds
        ]
        for impl in IMPLS
    }
    steps = [s for s, _ in curves["fgsf"][0]]
    print(
        f"# {args.task}, {args.steps} steps, seeds {args.seeds}: evaluation return per seed (mean)"
    )
    print("| step | " + " | ".join(IMPLS) + " |")
    print("|---|" + "---|" * len(IMPLS))
    for i, step in enumerate(steps):
        cells = []
        for impl in IMPLS:
            values = [c[i][1] for c in curves[impl]]
            cells.append(" / ".join(f"{v:.0f}" for v in values) + f" ({np.mean(values):.0f})")
        print(f"| {step:,} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
