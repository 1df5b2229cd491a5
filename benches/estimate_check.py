"""Is `fgsf study --dry-run` right about a part that runs for hours, across sessions?

`record` times the rates the dry-run uses (`fgsf.study.estimate.rates`) on idle cores just
before a part starts, and keeps them with the CPU they were taken on. `compare` prices each
run's progress since with those rates: the estimated time to the step it has reached against
the time the run itself measured to that step (`time_total` of its metrics, which sums its
environment, update, Fisher, scrub, evaluation and diagnostics time, and leaves out checkpoint
writes, priced here apart), and the part's whole estimate against its runs' measured time
extrapolated at their current rate. Runs that resume across sessions keep their `time_total`,
so the comparison holds for a part no one session can finish.

    python benches/estimate_check.py record thesis-1m --part 1 --workers 2 \\
        --out results/thesis-1m/estimate_part1.json
    python benches/estimate_check.py compare results/thesis-1m/estimate_part1.json \\
        results/thesis-1m [--window 25000]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

import numpy as np

from fgsf.rl import layout, provenance
from fgsf.rl.metrics import read_metrics, training_rows
from fgsf.study.estimate import Rates, busy, rates
from fgsf.study.plan import plan, threads_per_run
from fgsf.study.runner import usable_cpus
from fgsf.study.spec import StudyRun, load_study


def _runs(name: str, part: int, root: Path, workers: int) -> list[StudyRun]:
    """The part's runs as `fgsf study --workers N` plans them (torch threads: cores / N)."""
    study = load_study(name)
    runs = plan(study, root, threads_per_run("local", workers=workers))
    return [r for r in runs if study.part_of(r) == part]


def record(args: argparse.Namespace) -> None:
    load = os.getloadavg()[0]
    if warning := busy(load, usable_cpus(), 1):
        raise SystemExit(f"{warning}: the rates would read high; not recorded")
    runs = _runs(args.study, args.part, Path("."), args.workers)
    kept = {name: dataclasses.asdict(r) for name, r in rates(runs, args.workers).items()}
    cpu = provenance.collect()["cpu"]
    args.out.write_text(
        json.dumps(
            {
                "study": args.study,
                "part": args.part,
                "workers": args.workers,
                "cpu": cpu,
                "torch_threads": runs[0].config.torch_threads,
                "load": load,
                "taken": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                "rates": kept,
            },
            indent=1,
        )
        + "\n"
    )
    print(f"{args.out}: rates of {len(kept)} runs on {cpu}")


def compare(args: argparse.Namespace) -> None:
    kept = json.loads(args.rates.read_text())
    workers = kept["workers"]
    print(
        f"rates taken {kept['taken']} on {kept['cpu']} (load {kept['load']:.1f}), {workers} workers"
    )
    print(
        f"{'run':<36} {'step':>9} {'measured h':>10} {'estimated h':>11} {'est/meas':>8}"
        f" {'whole run: est h':>16} {'measured pace h':>15}"
    )
    for run in _runs(kept["study"], kept["part"], args.study_dir, workers):
        r = Rates(**kept["rates"][run.name])
        path = run.dir / layout.METRICS
        m = training_rows(read_metrics(path)) if path.exists() else {}
        if not len(m.get("step", ())):
            print(f"{run.name:<36} {'not started':>9}")
            continue
        step, measured = int(m["step"][-1]), float(m["time_total"][-1])
        estimated = r.seconds(run.config, 0, step, checkpoints=False)
        whole = r.seconds(run.config, 0, checkpoints=False)
        writes = r.seconds(run.config, 0) - whole
        pace = measured * whole / estimated + writes  # the run at its measured pace so far
        print(
            f"{run.name:<36} {step:>9,} {measured / 3600:>10.2f} {estimated / 3600:>11.2f} "
            f"{estimated / measured:>8.2f} {(whole + writes) / 3600:>16.2f} {pace / 3600:>15.2f}"
        )
        if args.window:  # where the pace changed: a session's other work on the cores, say
            rows = set(m["step"].astype(int))
            edges = [s for s in range(0, step + 1, args.window) if s in rows]
            learning = []  # the stretches that update: what a session's other work slows most
            for a, b in zip(edges, edges[1:]):
                spent = _time_at(m, b) - _time_at(m, a)
                ratio = r.seconds(run.config, a, b, checkpoints=False) / spent
                print(f"    {a:>9,} – {b:>9,}: est/meas {ratio:.2f}")
                if a >= run.config.learning_starts:
                    learning.append(ratio)
            if learning:  # the best stretch is the nearest to idle cores the run had
                print(
                    f"    stretches from learning on: median {np.median(learning):.2f}, "
                    f"best {max(learning):.2f}"
                )


def _time_at(m: dict, step: int) -> float:
    """The run's ``time_total`` at the row of ``step`` (0 before its first row)."""
    at = m["step"] == step
    return float(m["time_total"][at][0]) if step and at.any() else 0.0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(required=True)
    r = sub.add_parser("record", help="time the rates on idle cores and keep them")
    r.add_argument("study")
    r.add_argument("--part", type=int, required=True)
    r.add_argument("--workers", type=int, default=2)
    r.add_argument("--out", type=Path, required=True)
    r.set_defaults(run=record)
    c = sub.add_parser("compare", help="price each run's progress with the kept rates")
    c.add_argument("rates", type=Path)
    c.add_argument("study_dir", type=Path)
    c.add_argument("--window", type=int, help="also est/meas over each stretch of this many steps")
    c.set_defaults(run=compare)
    args = p.parse_args()
    args.run(args)


if __name__ == "__main__":
    main()
