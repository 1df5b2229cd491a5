"""Noise laws on real Fisher snapshots: what each would do at the thesis's λ, before training.

Trains SAC (no intervention, one thread) on walker-walk for 9,000 steps (learning from 1,000)
and on cheetah-run for 15,000 (from 5,000), takes the diagonal Fisher of critic and actor on a
256-sample replay batch every 2,000 steps (``SAC.fisher``, the harness's own), and prints for the
last snapshot of each the figures the law must meet at λ = 5e-7: the fraction of weights at the
law's bound, the quantiles and p90/p10 spread of the per-weight std, its RMS, and how the noise
energy grows from λ = 5e-9 to 5e-6.

    python benches/noise_laws.py --out /tmp/fisher-snapshots   # snapshots are kept and reused
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import fgsf

TASKS = {"walker-walk": (9_000, 1_000), "cheetah-run": (15_000, 5_000)}
# (label, scrub_ keywords); the relative ones with segments = each weight and bias tensor.
LAWS = [
    ("absolute, max_std 1e-3 (shipped before)", {"max_std": 1e-3}),
    ("absolute, max_std 1e-2", {"max_std": 1e-2}),
    ("relative, floor 1e-3, samples 1e6", {"law": "relative", "floor": 1e-3, "samples": 1e6}),
    ("relative, floor 1e-2, samples 1e6", {"law": "relative", "floor": 1e-2, "samples": 1e6}),
    ("relative, floor 1e-3, samples 3e6", {"law": "relative", "floor": 1e-3, "samples": 3e6}),
    (
        "relative, floor 1e-3, samples 1e7 (chosen)",
        {"law": "relative", "floor": 1e-3, "samples": 1e7},
    ),
    ("relative, floor 1e-4, samples 1e7", {"law": "relative", "floor": 1e-4, "samples": 1e7}),
]


def snapshots(task: str, out: Path) -> Path:
    path = out / f"{task}.npz"
    if path.exists():
        return path
    from fgsf.rl.config import TrainConfig
    from fgsf.rl.train import Trainer

    steps, starts = TASKS[task]
    cfg = TrainConfig(
        task=task,
        method="sac",
        steps=steps,
        learning_starts=starts,
        torch_threads=1,
        out=str(out / "runs"),
        tensorboard=False,
        eval_every=10**9,
        log_every=10**9,
        checkpoint_every=10**9,
    )
    trainer, rng, saved = Trainer(cfg, progress=False), np.random.default_rng(5), {}
    run = trainer.runs[0]
    st = run.state
    while st.step < steps:
        trainer.step()
        if st.step > starts and st.step % 2000 == 0:
            critic, actor = run.agent.fisher(run.buffer.sample(256, rng, trainer.device))
            saved[f"critic_{st.step}"], saved[f"actor_{st.step}"] = critic.numpy(), actor.numpy()
    trainer.close()
    saved["critic_segments"] = np.array(run.agent.critic.flat.segments())
    saved["actor_segments"] = np.array(run.agent.actor.flat.segments())
    out.mkdir(parents=True, exist_ok=True)
    np.savez(path, **saved)
    return path


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    print(
        "| task | network (step) | law | at bound | std p10 / p50 / p90 | p90/p10 | RMS std "
        "| energy 5e-6 / 5e-9 |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for task in TASKS:
        data = np.load(snapshots(task, args.out))
        for net in ("critic", "actor"):
            last = max(
                (k for k in data if k.startswith(net + "_") and k.split("_")[1].isdigit()),
                key=lambda k: int(k.split("_")[1]),
            )
            f, segments = data[last], data[f"{net}_segments"].tolist()
            for label, kw in LAWS:
                kw = {**kw, "segments": segments} if kw.get("law") == "relative" else kw
                lo, mid, hi = (fgsf.scrub_stats(f, lam, **kw) for lam in (5e-9, 5e-7, 5e-6))
                q = [mid.std_quantile(p) for p in (0.1, 0.5, 0.9)]
                print(
                    f"| {task} | {net} ({last.split('_')[1]}) | {label} | "
                    f"{mid.capped_fraction:.3f} | "
                    f"{q[0]:.2g} / {q[1]:.2g} / {q[2]:.2g} | {q[2] / q[0]:.2f} | "
                    f"{np.sqrt(mid.energy / mid.numel):.2g} | {hi.energy / lo.energy:.1f} |"
                )


if __name__ == "__main__":
    main()
