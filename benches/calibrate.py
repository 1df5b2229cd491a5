"""The calibration that chose the noise law's default constants (README, "Choosing the noise law").

Runs SAC and FGSF at the defaults (and any other λ given) on a few tasks and seeds, two runs at a
time with one thread each, each run resumable (rerunning the command skips finished runs and
resumes the others); then prints, per task and arm, the figures the law must meet after learning
starts: the largest fraction of weights at the law's bound, the smallest p90/p10 of the noise
std, the noise energy relative to the optimiser's steps, and the critic loss and both Tr(F) as
ratios to SAC's (same seeds), with any divergence.

    python benches/calibrate.py --out /tmp/calibration [--tasks cheetah-run quadruped-run]
                                [--seeds 0 1] [--lams 5e-7] [--steps 30000] [--summarize-only]
                                [-- extra fgsf train flags for the fgsf runs, e.g. --law absolute]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from fgsf.rl.metrics import read_metrics


def run_dir(out: Path, task: str, arm: str, seed: int) -> Path:
    method = "sac" if arm == "sac" else "fgsf"
    return out / arm / task / method / f"seed{seed}"


def train(out: Path, task: str, arm: str, seed: int, args: argparse.Namespace) -> int:
    d = run_dir(out, task, arm, seed)
    if (d / "summary.json").exists():
        return 0
    if (d / "config.json").exists():
        cmd = ["--resume", str(d)]
    else:
        cmd = [
            "--task",
            task,
            "--method",
            "sac" if arm == "sac" else "fgsf",
            "--steps",
            str(args.steps),
            "--seed",
            str(seed),
            "--torch-threads",
            "1",
            "--log-every",
            "1000",
            "--eval-every",
            "10000",
            "--eval-episodes",
            "5",
            "--checkpoint-every",
            "5000",
            "--no-tensorboard",
            "--out",
            str(out / arm),
        ]
        if arm != "sac":
            cmd += ["--lam", arm.split("=", 1)[1], *args.extra]
    log = out / "logs" / f"{task}-{arm}-seed{seed}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("a") as f:
        return subprocess.run(
            [sys.executable, "-m", "fgsf.cli", "train", *cmd],
            stdout=f,
            stderr=subprocess.STDOUT,
            check=False,
        ).returncode


def after_start(d: Path) -> dict[str, np.ndarray] | None:
    """The metrics rows after learning starts (rows with a critic loss)."""
    if not (d / "metrics.csv").exists():
        return None
    data = read_metrics(d / "metrics.csv")
    keep = np.isfinite(data["critic_loss"])
    return {k: v[keep] for k, v in data.items()} if keep.any() else None


def fmt(x: float) -> str:
    return "–" if not np.isfinite(x) else f"{x:.3g}"


def summarize(out: Path, args: argparse.Namespace, arms: list[str]) -> None:
    print(
        "| task | arm | seeds | rows | capped critic / actor (max) | p90/p10 critic / actor (min) "
        "| energy critic (mean) | critic loss × SAC | Tr(F) critic × SAC | Tr(F) actor × SAC "
        "| eval return | diverged |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for task in args.tasks:
        for arm in arms:
            rows, figures = (
                0,
                {
                    k: []
                    for k in (
                        "cap_c",
                        "cap_a",
                        "spread_c",
                        "spread_a",
                        "energy",
                        "loss",
                        "tc",
                        "ta",
                        "ret",
                    )
                },
            )
            seeds, diverged = 0, 0
            for seed in args.seeds:
                d, base = (
                    after_start(run_dir(out, task, arm, seed)),
                    after_start(run_dir(out, task, "sac", seed)),
                )
                if d is None or base is None:
                    continue
                seeds += 1
                log = out / "logs" / f"{task}-{arm}-seed{seed}.log"
                diverged += int(log.exists() and "not finite" in log.read_text())
                n = min(len(d["step"]), len(base["step"]))
                rows += n
                if arm != "sac":
                    figures["cap_c"].append(np.nanmax(d["scrub_capped_critic"]))
                    figures["cap_a"].append(np.nanmax(d["scrub_capped_actor"]))
                    figures["spread_c"].append(
                        np.nanmin(d["scrub_std_p90_critic"] / d["scrub_std_p10_critic"])
                    )
                    figures["spread_a"].append(
                        np.nanmin(d["scrub_std_p90_actor"] / d["scrub_std_p10_actor"])
                    )
                    figures["energy"].append(np.nanmean(d["scrub_energy_critic"]))
                # Ratios of the means over the rows both runs have, then the worst seed.
                figures["loss"].append(
                    np.mean(d["critic_loss"][:n]) / np.mean(base["critic_loss"][:n])
                )
                figures["tc"].append(
                    np.mean(d["trace_critic"][:n]) / np.mean(base["trace_critic"][:n])
                )
                figures["ta"].append(
                    np.mean(d["trace_actor"][:n]) / np.mean(base["trace_actor"][:n])
                )
                figures["ret"].append(d["eval_return"][n - 1])
            if not seeds:
                print(f"| {task} | {arm} | 0 | | | | | | | | | |")
                continue
            worst = lambda k, f=max: fmt(f(figures[k])) if figures[k] else "–"  # noqa: E731
            print(
                f"| {task} | {arm} | {seeds} | {rows} | {worst('cap_c')} / {worst('cap_a')} | "
                f"{worst('spread_c', min)} / {worst('spread_a', min)} | "
                f"{fmt(np.mean(figures['energy'])) if figures['energy'] else '–'} | "
                f"{fmt(min(figures['loss']))}–{fmt(max(figures['loss']))} | "
                f"{fmt(min(figures['tc']))}–{fmt(max(figures['tc']))} | "
                f"{fmt(min(figures['ta']))}–{fmt(max(figures['ta']))} | "
                f"{' / '.join(fmt(r) for r in figures['ret'])} | {diverged} |"
            )


def main() -> None:
    argv = sys.argv[1:]
    extra = argv[argv.index("--") + 1 :] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--tasks", nargs="+", default=["cheetah-run", "quadruped-run"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--lams", nargs="+", default=["5e-7"])
    parser.add_argument("--steps", type=int, default=30_000)
    parser.add_argument("--summarize-only", action="store_true")
    args = parser.parse_args(argv)
    args.extra = extra
    arms = ["sac", *(f"lam={lam}" for lam in args.lams)]
    # Seed-major, then in the order of --lams: the first results to arrive compare the arms
    # that matter most on one seed, and an interrupted calibration resumes where it stopped.
    runs = [(task, arm, seed) for seed in args.seeds for arm in arms for task in args.tasks]
    if not args.summarize_only:
        with ThreadPoolExecutor(max_workers=2) as pool:
            codes = list(pool.map(lambda r: train(args.out, *r, args), runs))
        failed = [r for r, c in zip(runs, codes) if c]
        if failed:
            print(f"runs that failed (see {args.out / 'logs'}): {failed}", file=sys.stderr)
    summarize(args.out, args, arms)


if __name__ == "__main__":
    main()
