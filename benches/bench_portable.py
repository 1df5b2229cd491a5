"""What a run's portable resume state costs at the thesis-1m study's scale (quadruped-walk, obs
78, action 12, SAC 256×256): its size on disk after 10^5, 5×10^5 and 10^6 transitions beside
the full checkpoint's, the time one checkpoint spends writing it, and the time to rebuild the
replay from it on one thread.

The experience is simulated here as a run makes it (the real task, its resets, every step's
digests); its actions are uniform random ones, or with ``--run RUN_DIR`` the actions a real
run's full checkpoint holds (a trained policy's, which saturate and so compress better),
repeated to the length asked for. The state file holds that run's payload less its replay, or
without ``--run`` a fresh SAC agent's state (networks, targets, Adam).

    python benches/bench_portable.py [--transitions 100000 500000 1000000] [--run RUN_DIR]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from fgsf.rl import checkpoint, portable, provenance
from fgsf.rl.envs import DMCEnv, Episode
from fgsf.rl.replay import ReplayBuffer
from fgsf.rl.sac import SAC, SACConfig

TASK, SEED = "quadruped-walk", 0


def actions_of(run: Path | None, count: int, act_dim: int) -> tuple[np.ndarray, dict]:
    """``count`` actions and the payload to store beside them (less its replay)."""
    if run is None:
        rng = np.random.default_rng(0)
        actions = rng.uniform(-1, 1, (count, act_dim)).astype(np.float32)
        agent = SAC(78, act_dim, SACConfig(), torch.device("cpu"))
        return actions, {"format": checkpoint.FORMAT, "agent": agent.state_dict()}
    payload = checkpoint.load(run, accept=(checkpoint.FORMAT, "fgsf-train-5"))
    held = payload.pop("replay")["action"].numpy()
    return np.resize(held, (count, act_dim)), {**payload, "format": checkpoint.FORMAT}


def simulate(
    actions: np.ndarray, folder: Path, payload: dict, every: int
) -> tuple[float, int, int]:
    """Runs the task on ``actions`` as a run would, writing the portable state every ``every``
    steps; returns the median seconds a write took, the state's bytes at the end and its state
    file's (what each stop commits anew)."""
    env = DMCEnv(TASK, SEED)
    experience = portable.Experience(env.act_dim, len(env.physics_state()))
    episode = Episode(env)
    writes = []
    for t, action in enumerate(actions, start=1):
        experience.step(episode, action, t)
        if t % every == 0 or t == len(actions):
            t0 = time.perf_counter()
            experience.flush(folder / portable.DIR)
            state = {
                **payload,
                **episode.state_dict(),
                "config": {"task": TASK, "seed": SEED},
                "step": t,
                "experience": experience.state_dict(),
            }
            portable.write(folder, state)
            writes.append(time.perf_counter() - t0)
    files = {p.name: p.stat().st_size for p in (folder / portable.DIR).iterdir()}
    return float(np.median(writes)), sum(files.values()), files[portable.STATE]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--transitions", type=int, nargs="+", default=[100_000, 500_000, 10**6])
    parser.add_argument("--run", type=Path, help="a run directory with a full checkpoint")
    parser.add_argument("--every", type=int, default=25_000, help="checkpoint_every")
    args = parser.parse_args()
    torch.set_num_threads(1)
    machine = provenance.collect()
    print(f"CPU: {machine['cpu']} ({machine['cpu_capability']}), torch {machine['torch']}")
    source = f"the actions of {args.run}" if args.run else "uniform random actions"
    print(f"{TASK}, {source}, a portable state written every {args.every:,} steps")
    full = ReplayBuffer.bytes_per_transition(78, 12)
    for count in args.transitions:
        actions, payload = actions_of(args.run, count, 12)
        with tempfile.TemporaryDirectory(dir=Path.cwd()) as tmp:
            folder = Path(tmp)
            t0 = time.perf_counter()
            write, size, state_file = simulate(actions, folder, payload, args.every)
            simulated = time.perf_counter() - t0
            t0 = time.perf_counter()
            state, rebuilt = portable.load(folder, count, TASK, SEED, progress=False)
            rebuild = time.perf_counter() - t0
        assert state["replay"]["size"] == count and rebuilt.differed == {"obs": 0, "reward": 0}
        print(
            f"{count:>9,} transitions: portable {size / 1e6:6.1f} MB (replay alone "
            f"{count * full / 1e6:,.0f} MB, {count * full / size:.1f}x; its state file "
            f"{state_file / 1e6:.1f} MB), a write "
            f"{write * 1e3:.0f} ms (median), rebuild {rebuild:.0f} s "
            f"({count / rebuild:,.0f} steps/s; simulating with the log took {simulated:.0f} s)"
        )


if __name__ == "__main__":
    main()
