"""Does fgsf's SAC learn like an independent implementation? Stable-Baselines3's SAC and
fgsf's, same tasks, budget, seeds, networks and evaluation protocol, learning curves side by side.

Both train from ``--learning-starts`` uniformly random actions, one update per step, and are
evaluated every ``--eval-every`` steps on ``--eval-episodes`` episodes with the mean action, in a
task seeded as fgsf's trainer seeds its evaluations (``seed + 1``, reseeded to
``seed · 100003 + k`` at the k-th evaluation). Each (task, implementation, seed) is one process
with one torch thread; results go to ``OUT/TASK/IMPL-seedN.json`` and a rerun skips the
finished ones. With ``--fgsf-study STUDY`` fgsf's side is the study's finished SAC runs
(``STUDY/runs/default/TASK/sac/seedN``), not trained again: SB3's can train while they do, and
the comparison is printed once both are done, after checking that both were trained alike.

Prints, per task, the evaluation returns step by step and the IQM [95% bootstrap interval] over
seeds of the final return and the curve area (mean return over training), and writes
``OUT/learning_curves.png``: a panel per task, each implementation's mean over seeds with its
min–max band. ``--fgsf-variants`` sets more of the study's SAC variants beside them (the
thesis study's ``log_std=clip``: fgsf's SAC with SB3's log σ head).

    python benches/sb3_learning.py --out /tmp/sb3-walker [--task walker-stand ...]
                                   [--seeds 0 1 2] [--steps 16000] [--jobs 2]
    python benches/sb3_learning.py --out results/thesis/sb3 --fgsf-study results/thesis \\
        --task quadruped-run --steps 100000 --learning-starts 5000 --eval-every 5000 \\
        --eval-episodes 10 [--fgsf-variants default log_std=clip]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from fgsf.study.results import RunRecord

IMPLS = ("fgsf", "sb3")
LABELS = {"fgsf": "fgsf SAC", "sb3": "Stable-Baselines3 SAC (its clip log σ head)"}
Curve = list[tuple[int, float]]


def _sb3_curve(args: argparse.Namespace, task: str, seed: int) -> Curve:
    from stable_baselines3.common.callbacks import BaseCallback

    from fgsf.rl.envs import DMCEnv, evaluate
    from sb3_gym import make_sb3_sac

    eval_env, curve = DMCEnv(task, seed + 1), []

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

    make_sb3_sac(task, seed, args.learning_starts).learn(args.steps, callback=Evaluate())
    return curve


def _record_curve(record: RunRecord) -> Curve:
    from fgsf.study.results import eval_curve

    steps, returns = eval_curve(record)
    return [(int(s), float(r)) for s, r in zip(steps, returns)]


def _fgsf_curve(args: argparse.Namespace, task: str, seed: int) -> Curve:
    from fgsf.rl.config import TrainConfig
    from fgsf.rl.metrics import read_metrics
    from fgsf.rl.train import Trainer
    from fgsf.study.results import RunRecord

    with tempfile.TemporaryDirectory() as tmp:
        cfg = TrainConfig(
            task=task,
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
        return _record_curve(RunRecord("", cfg, read_metrics(cfg.run_dir() / "metrics.csv"), True))


def _path(args: argparse.Namespace, task: str, impl: str, seed: int) -> Path:
    return args.out / task / f"{impl}-seed{seed}.json"


def _run(job: tuple[argparse.Namespace, str, str, int]) -> Path:
    args, task, impl, seed = job
    import torch

    torch.set_num_threads(1)
    torch.manual_seed(seed)
    curve = (_sb3_curve if impl == "sb3" else _fgsf_curve)(args, task, seed)
    path = _path(args, task, impl, seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"impl": impl, "seed": seed, "task": task, "curve": curve}))
    return path


# What must match between a study's SAC runs and SB3's: the protocol and SAC's settings.
SHARED = ("steps", "learning_starts", "eval_every", "eval_episodes", "replay_ratio", "lr",
          "gamma", "tau", "batch_size", "hidden", "buffer_size")  # fmt: skip


def _from_study(args: argparse.Namespace) -> dict[str, dict[str, list[Curve]]]:
    """fgsf's curves, task by task and variant by variant (each named by its log σ head), from
    the study's finished SAC runs, each checked to have been trained as SB3's were
    (:data:`SHARED`: this script's protocol, fgsf's defaults otherwise). A variant other than
    ``default`` with no run on a task is left out of that task."""
    from fgsf.rl.config import TrainConfig
    from fgsf.study.results import load_study_dir

    runs = [r for r in load_study_dir(args.fgsf_study) if r.config.method == "sac"]
    finished = {(r.variant, r.config.task, r.config.seed): r for r in runs if r.finished}
    present = {(r.variant, r.config.task) for r in runs}
    sb3 = TrainConfig(
        steps=args.steps,
        learning_starts=args.learning_starts,
        eval_every=args.eval_every,
        eval_episodes=args.eval_episodes,
    )
    curves: dict[str, dict[str, list[Curve]]] = {t: {} for t in args.task}
    missing = []
    for variant in args.fgsf_variants:
        for task in args.task:
            if variant != "default" and (variant, task) not in present:
                continue
            lacking = [f"{variant}/{task}/sac/seed{s}" for s in args.seeds
                       if (variant, task, s) not in finished]  # fmt: skip
            missing += lacking
            if lacking:
                continue
            for seed in args.seeds:
                c = finished[(variant, task, seed)].config
                differ = [f"{k} {getattr(c, k)} (SB3: {getattr(sb3, k)})" for k in SHARED
                          if getattr(c, k) != getattr(sb3, k)]  # fmt: skip
                if differ:
                    sys.exit(f"--fgsf-study: {variant}/{task}/sac/seed{seed} differs from "
                             "SB3's: " + "; ".join(differ))  # fmt: skip
            runs_of = [finished[(variant, task, s)] for s in args.seeds]
            head = f"fgsf SAC, {runs_of[0].config.log_std} log σ head"
            curves[task][head] = [_record_curve(r) for r in runs_of]
    if missing:
        sys.exit(
            f"--fgsf-study {args.fgsf_study}: not finished yet: {', '.join(missing)}; "
            "rerun once they are (SB3's finished runs are kept)"
        )
    return curves


def _summary(task: str, curves: dict[str, list[Curve]], args: argparse.Namespace) -> None:
    from fgsf.study.intervals import bootstrap_interval
    from fgsf.study.results import area_per_step

    def interval(values: list[float]) -> str:
        i = bootstrap_interval(values)
        return f"{i['iqm']:.0f} [{i['low']:.0f}, {i['high']:.0f}]"

    print(f"\n# {task}, {args.steps} steps, seeds {args.seeds}: evaluation return per seed (mean)")
    print("| step | " + " | ".join(LABELS.get(impl, impl) for impl in curves) + " |")
    print("|---|" + "---|" * len(curves))
    for i, (step, _) in enumerate(next(iter(curves.values()))[0]):
        cells = []
        for impl in curves:
            values = [c[i][1] for c in curves[impl]]
            cells.append(" / ".join(f"{v:.0f}" for v in values) + f" ({np.mean(values):.0f})")
        print(f"| {step:,} | " + " | ".join(cells) + " |")
    print("\n| implementation | final return IQM [95% CI] | curve area IQM [95% CI] |")
    print("|---|---|---|")
    for impl in curves:
        arrays = [np.array(c, float).T for c in curves[impl]]
        final = interval([float(r[-1]) for _, r in arrays])
        area = interval([area_per_step(s, r) for s, r in arrays])
        print(f"| {LABELS.get(impl, impl)} | {final} | {area} |")


def _figure(curves: dict[str, dict[str, list[Curve]]], out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fgsf.rl.methods import colour_of

    # Told apart without colour too: a line style and a marker each.
    looks = iter([(colour_of("sac"), "-", "o"), ("#d9822b", "--", "^"), ("#7a3e9d", ":", "D")])
    style = {"sb3": ("#1f4e9e", "-.", "s")}
    figure, axes = plt.subplots(1, len(curves), figsize=(5.0 * len(curves), 3.6), squeeze=False)
    for ax, (task, by_impl) in zip(axes.flat, curves.items()):
        for impl, runs in by_impl.items():
            if impl not in style:
                style[impl] = next(looks)
            colour, ls, marker = style[impl]
            steps = np.array([s for s, _ in runs[0]])
            ys = np.array([[r for _, r in c] for c in runs])
            ax.fill_between(steps, ys.min(0), ys.max(0), color=colour, alpha=0.15, lw=0)
            label = f"{LABELS.get(impl, impl)} ({len(runs)} seeds)"
            ax.plot(steps, ys.mean(0), color=colour, ls=ls, marker=marker, ms=4, markevery=2,
                    lw=1.6, label=label)  # fmt: skip
        ax.set_title(task, fontsize=10)
        ax.set_xlabel("environment steps")
        ax.set_ylabel("evaluation return (mean over seeds, min–max)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, frameon=False)
    figure.tight_layout()
    out.mkdir(parents=True, exist_ok=True)
    path = out / "learning_curves.png"
    figure.savefig(path, dpi=130)
    plt.close(figure)
    return path


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--task", nargs="+", default=["walker-stand"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=16_000)
    parser.add_argument("--learning-starts", type=int, default=1000)
    parser.add_argument("--eval-every", type=int, default=2000)
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument(
        "--fgsf-study",
        type=Path,
        help="take fgsf's side, and the protocol, from this study's finished SAC runs",
    )
    parser.add_argument(
        "--fgsf-variants",
        nargs="+",
        default=["default"],
        help="with --fgsf-study: its SAC variants to set beside SB3's (default: fgsf's own SAC; "
        "the thesis study's log_std=clip: with SB3's log σ head); one with no run on a task "
        "is left out of it",
    )
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args()
    trained = ["sb3"] if args.fgsf_study else list(IMPLS)
    jobs = [
        (args, task, impl, seed)
        for task in args.task
        for seed in args.seeds
        for impl in trained
        if not _path(args, task, impl, seed).exists()
    ]
    with ProcessPoolExecutor(args.jobs) as pool:
        for path in pool.map(_run, jobs):
            print(f"wrote {path}", file=sys.stderr, flush=True)
    studied = _from_study(args) if args.fgsf_study else {}
    curves = {
        task: {
            **studied.get(task, {}),
            **{
                impl: [
                    json.loads(_path(args, task, impl, s).read_text())["curve"] for s in args.seeds
                ]  # fmt: skip
                for impl in trained
            },
        }
        for task in args.task
    }
    for task, by_impl in curves.items():
        _summary(task, by_impl, args)
    print(f"\nwrote {_figure(curves, args.out)}")


if __name__ == "__main__":
    main()
