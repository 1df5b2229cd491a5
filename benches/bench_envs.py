"""The time of an environment step, suite tasks beside their Gymnasium counterparts, side by
side in one process: each task takes uniform random actions in [-1, 1] for a block of steps
(an episode ending resets it, and the reset is timed with the step), blocks alternating task
by task; each figure is the median block's time per step.

    python benches/bench_envs.py [--tasks cheetah-run gym:HalfCheetah-v5 ...] [--steps 2000]
                                 [--rounds 5]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from fgsf.rl.envs import make_env

TASKS = ["cheetah-run", "gym:HalfCheetah-v5", "hopper-hop", "gym:Hopper-v5", "walker-walk",
         "gym:Walker2d-v5"]  # fmt: skip


def _block(env: object, steps: int, rng: np.random.Generator) -> float:
    """Seconds per step of ``steps`` random steps (and the resets among them)."""
    t0 = time.perf_counter()
    for _ in range(steps):
        step = env.step(rng.uniform(-1.0, 1.0, env.act_dim).astype(np.float32))  # type: ignore[attr-defined]
        if step.terminated or step.truncated:
            env.reset()  # type: ignore[attr-defined]
    return (time.perf_counter() - t0) / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", nargs="+", default=TASKS)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    envs = {task: make_env(task, 0) for task in args.tasks}
    for env in envs.values():
        env.reset()
    rng = np.random.default_rng(0)
    times: dict[str, list[float]] = {task: [] for task in args.tasks}
    for _ in range(args.rounds):
        for task, env in envs.items():
            times[task].append(_block(env, args.steps, rng))
    print("| task | obs | act | µs per step | vs the first |")
    print("|---|---|---|---|---|")
    first = statistics.median(times[args.tasks[0]])
    for task, env in envs.items():
        t = statistics.median(times[task])
        print(f"| {task} | {env.obs_dim} | {env.act_dim} | {t * 1e6:.0f} | {t / first:.2f}× |")


if __name__ == "__main__":
    main()
