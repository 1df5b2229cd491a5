"""What one checkpoint of a 10^6-step run costs: its size, and the seconds to write (atomic,
fsynced, hashed) and to load it, for the thesis-1m study's quadruped-walk runs (obs 78,
action 12, SAC 256×256, a full replay buffer of 10^6 transitions), so that its
``checkpoint_every`` keeps checkpointing under 3% of a run.

The payload is a real run's: the agent's state (networks, target, Adam moments, temperature,
generators) and the replay buffer's ``state_dict``, filled with 10^6 transitions (random
values: the bytes, not the numbers, are what is timed).

    python benches/bench_checkpoint.py [--transitions 1000000] [--repeats 3]
"""

from __future__ import annotations

import argparse
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from fgsf.rl import checkpoint
from fgsf.rl.replay import ReplayBuffer
from fgsf.rl.sac import SAC, SACConfig

OBS, ACT = 78, 12  # quadruped-walk


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--transitions", type=int, default=1_000_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--every", type=int, default=25_000, help="checkpoint_every to cost")
    args = parser.parse_args()
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    buffer = ReplayBuffer(args.transitions, OBS, ACT)
    obs = rng.standard_normal((1000, OBS)).astype(np.float32)
    act = rng.uniform(-1, 1, (1000, ACT)).astype(np.float32)
    for i in range(args.transitions):
        buffer.add(obs[i % 1000], act[i % 1000], 0.5, obs[(i + 1) % 1000], False)
    agent = SAC(OBS, ACT, SACConfig(), torch.device("cpu"))
    payload = {"format": checkpoint.FORMAT, "agent": agent.state_dict()}
    with tempfile.TemporaryDirectory(dir=Path.cwd()) as tmp:  # the disk studies write to
        run = Path(tmp)
        saves, loads = [], []
        for k in range(args.repeats):
            t0 = time.perf_counter()
            path = checkpoint.save(run, k + 1, {**payload, "replay": buffer.state_dict()})
            saves.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            checkpoint.load(run)
            loads.append(time.perf_counter() - t0)
        size = path.stat().st_size
    save = float(np.median(saves))
    print(f"CPU: {platform.processor() or platform.machine()}, torch {torch.__version__}")
    print(f"{args.transitions:,} transitions: checkpoint {size / 2**20:,.0f} MiB")
    print(f"write (replay state_dict, torch.save, fsync, SHA-256): median {save:.2f} s of {saves}")
    print(f"load (SHA-256, torch.load): median {float(np.median(loads)):.2f} s")
    count = args.transitions // args.every
    # The buffer fills as the run goes: checkpoint k of ``count`` holds k / count of it.
    total = save * sum(k / count for k in range(1, count + 1))
    for hours, where in ((2.0, "Intel Sapphire Rapids"), (7.0, "AMD EPYC")):
        share = total / (hours * 3600)
        print(
            f"every {args.every:,} steps: {count} writes, {total:.0f} s, {share:.1%} of a "
            f"{hours:.0f} h run ({where}); a stop loses at most "
            f"{hours * 60 * args.every / args.transitions:.0f} min"
        )


if __name__ == "__main__":
    main()
