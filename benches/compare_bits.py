"""Whether a change kept every method's bits: a tiny fixed-seed ``fgsf train`` of each built-in
method (and of a composition, of K-FAC, of priming), trained by two interpreters, compared run
by run.

    python benches/compare_bits.py train OLD_PYTHON /tmp/bits/before
    python benches/compare_bits.py train python /tmp/bits/after
    python benches/compare_bits.py compare /tmp/bits/before /tmp/bits/after

A run is the same when its ``config.json`` is byte-identical, its ``metrics.csv`` is in every
column but the ``time_*`` ones (compared as the text written), its ``summary.json`` is but for
its times, and its last checkpoint holds equal values in every key both hold but for the
loop's timers (a new checkpoint format adds keys: the portable state's in format 6). ``compare``
prints one line per run and exits 1 when any differs. ``OLD_PYTHON`` is an interpreter that
imports the old code, e.g. a script ``PYTHONPATH=/old/checkout/python exec python "$@"``.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import torch

TINY = (
    "--task cartpole-balance --steps 900 --learning-starts 300 --eval-every 300 "
    "--eval-episodes 1 --log-every 150 --hidden 32 32 --batch-size 32 --buffer-size 10000 "
    "--probe-size 64 --torch-threads 1 --no-tensorboard --seed 3"
).split()
# Each run's label (its folder under OUT) and its method flags, small enough that it acts.
RUNS = {
    "sac": "--method sac",
    "reset": "--method reset --reset-every 500",
    "reset-primed": "--method reset --reset-every 500 --prime-updates 100 --prime-transitions 200",
    "fgsf": "--method fgsf --scrub-every 5",
    "fgsf-kfac": "--method fgsf --scrub-every 5 --fisher-structure kfac --kfac-every 4",
    "fgsf-adaptive-shrink": "--method fgsf --scrub-every 5 --lam-schedule adaptive --scrub-shrink",
    "gaussian": "--method gaussian --scrub-every 5",
    "gaussian-matched": "--method gaussian --scrub-every 5 --noise-match fgsf",
    "shrink-perturb": "--method shrink-perturb --sp-every 100",
    "redo": "--method redo --redo-every 100",
    "fisher-sp": "--method fisher-sp --sp-every 100",
    "fisher-sp-shuffled": "--method fisher-sp --sp-every 100 --sp-select shuffled",
    "reset+fgsf": "--method reset+fgsf --reset-every 500 --scrub-every 5",
}
UNTIMED_SUMMARY = ("time_seconds", "overhead_fraction")


def train(python: str, out: Path) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "RAYON_NUM_THREADS": "1"}
    for label, flags in RUNS.items():
        args = [python, "-m", "fgsf.cli", "train", *TINY, *flags.split(), "--out", str(out / label)]
        subprocess.run(args, check=True, env=env, cwd="/", stdout=subprocess.DEVNULL)
        print(f"trained {label}", flush=True)


def _untimed_columns(path: Path) -> list[list[str]]:
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    keep = [i for i, name in enumerate(rows[0]) if not name.startswith("time_")]
    return [[row[i] for i in keep] for row in rows]


def _summary(path: Path) -> dict[str, Any]:
    data = json.loads(path.read_text())
    return {k: v for k, v in data.items() if k not in UNTIMED_SUMMARY}


def _last_checkpoint(run: Path) -> dict[str, Any]:
    latest = json.loads((run / "checkpoints" / "LATEST.json").read_text())[0]["file"]
    payload = torch.load(run / "checkpoints" / latest, weights_only=True)
    payload.pop("timers")
    return payload


def _bytes(t: torch.Tensor) -> torch.Tensor:
    if t.numel() == 0:  # an empty tensor loaded from disk can have stride 0, which view refuses
        return torch.empty(0, dtype=torch.uint8)
    return t.detach().contiguous().reshape(-1).view(torch.uint8)


def _same(a: Any, b: Any) -> bool:
    """Equal values, tensors bit for bit (NaN equal to NaN)."""
    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        return (
            isinstance(a, torch.Tensor)
            and isinstance(b, torch.Tensor)
            and a.dtype == b.dtype
            and a.shape == b.shape
            and torch.equal(_bytes(a), _bytes(b))
        )
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(map(_same, a, b))
    return a == b or (a != a and b != b)


def differences(before: Path, after: Path) -> list[str]:
    """What differs between two runs' directories, by file."""
    found = []
    if (before / "config.json").read_bytes() != (after / "config.json").read_bytes():
        found.append("config.json")
    if _untimed_columns(before / "metrics.csv") != _untimed_columns(after / "metrics.csv"):
        found.append("metrics.csv")
    if _summary(before / "summary.json") != _summary(after / "summary.json"):
        found.append("summary.json")
    old, new = _last_checkpoint(before), _last_checkpoint(after)
    shared = (old.keys() & new.keys()) - {"format"}  # a new format adds keys, not values
    if not _same({k: old[k] for k in shared}, {k: new[k] for k in shared}):
        found.append("checkpoint")
    return found


def compare(before: Path, after: Path) -> bool:
    """Prints each run of ``before`` against its twin in ``after``; True when all are the same."""
    runs = sorted(p.parent.relative_to(before) for p in before.rglob("metrics.csv"))
    same = bool(runs)
    for run in runs:
        if not (after / run / "metrics.csv").exists():
            print(f"{run}: missing in {after}")
            same = False
            continue
        rows = len(_untimed_columns(before / run / "metrics.csv")) - 1
        diff = differences(before / run, after / run)
        print(f"{run}: {rows} rows, " + (f"DIFFERS in {', '.join(diff)}" if diff else "same"))
        same = same and not diff
    return same


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train", help="train every run with PYTHON under OUT")
    t.add_argument("python")
    t.add_argument("out", type=Path)
    c = sub.add_parser("compare", help="compare two trees of runs")
    c.add_argument("before", type=Path)
    c.add_argument("after", type=Path)
    args = parser.parse_args()
    if args.command == "train":
        train(args.python, args.out.resolve())
    else:
        sys.exit(0 if compare(args.before, args.after) else 1)


if __name__ == "__main__":
    main()
