"""The ``fgsf`` command.

- ``fgsf train`` runs (or resumes) one training run;
- ``fgsf ensemble`` trains several runs of one task as one batched model; both are the one
  loop of :mod:`fgsf.rl.train`, with one exit-code rule (:func:`fgsf.rl.train.exit_code`);
- ``fgsf study`` runs a grid of them (:mod:`fgsf.study.spec`, :mod:`fgsf.study.runner`);
- ``fgsf report`` and ``fgsf plot`` turn a study directory into tables and figures;
- ``fgsf portable`` writes the portable resume state of a run checkpointed before fgsf kept
  one (:mod:`fgsf.rl.portable`).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fgsf.rl import layout
from fgsf.rl.config import (
    TrainConfig,
    add_arguments,
    field_names,
    from_arguments,
    given_settings,
    unowned,
)

if TYPE_CHECKING:  # the study modules load only for the commands that use them
    from fgsf.study.runner import Backend
    from fgsf.study.spec import Study, StudyRun

__all__ = ["main"]


def _progress_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="show a progress bar (default: when stderr is a terminal)",
    )


def _stop_at(text: str) -> float:
    from fgsf.rl.process import parse_stop_at

    try:
        return parse_stop_at(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _stop_at_flag(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument(
        "--stop-at",
        type=_stop_at,
        metavar="TIME",
        help=f"stop {what} cleanly before TIME (+90s, +25m, +2h, HH:MM or an ISO date and "
        "time), each run's checkpoint and portable state written, and exit 75; rerun to resume",
    )


def _train_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "train",
        help="train SAC with one intervention on one dm-control or Gymnasium task",
        description="Train Soft Actor-Critic on a dm-control task (or a Gymnasium one, gym:ENV_ID) "
        "with one of the thesis's methods, logging its diagnostics to OUT/TASK/METHOD/seedN.",
    )
    p.add_argument(
        "--resume",
        metavar="RUN_DIR",
        type=Path,
        help="continue the run in RUN_DIR from its last checkpoint (only --steps may "
        "change, to extend it)",
    )
    _progress_flag(p)
    _stop_at_flag(p, "the run")
    add_arguments(p)
    p.set_defaults(run=_train)


def _portable_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "portable",
        help="write a run's portable resume state from its full checkpoint",
        description="Write RUN_DIR/portable/ from the run's newest full checkpoint by "
        "re-simulating the run from step 0 (on the machine that trained it, while its replay "
        "holds every step), for a run checkpointed before fgsf kept portable states; a run "
        "of this version writes one beside every checkpoint itself.",
    )
    p.add_argument("run_dirs", nargs="+", type=Path, metavar="RUN_DIR")
    _progress_flag(p)
    p.set_defaults(run=_portable)


def _portable(args: argparse.Namespace) -> int:
    from fgsf.rl.checkpoint import CheckpointError
    from fgsf.rl.portable import from_checkpoint

    for run_dir in args.run_dirs:
        try:
            step = from_checkpoint(run_dir, progress=args.progress)
        except CheckpointError as e:
            print(f"fgsf portable: error: {e}", file=sys.stderr)
            return 2
        print(f"{run_dir}: portable state of step {step:,} written")
    return 0


def _settings_given(args: argparse.Namespace) -> dict[str, Any]:
    """The run settings given on the command line: shared fields and methods' settings."""
    shared = {k: getattr(args, k) for k in field_names() if hasattr(args, k)}
    return {**shared, **given_settings(args)}


def _owned(args: argparse.Namespace, method_names: list[str]) -> None:
    """``ValueError`` for a method setting given that none of ``method_names`` has."""
    foreign = unowned(given_settings(args), method_names)
    if foreign:
        which = f"--method {method_names[0]}" if len(method_names) == 1 else "any --methods"
        raise ValueError(f"{', '.join(foreign)} is not an option of {which}")


def _train_config(args: argparse.Namespace) -> TrainConfig:
    if args.resume:
        return _resumed_config(args)
    cfg = from_arguments(args)
    _owned(args, [cfg.method])
    return cfg


def _resumed_config(args: argparse.Namespace) -> TrainConfig:
    run_dir: Path = args.resume
    config_path = run_dir / layout.CONFIG
    if not config_path.exists():
        raise ValueError(f"--resume {run_dir}: no {layout.CONFIG} there; not a run directory")
    base = TrainConfig.from_json(config_path.read_text())
    given = set(_settings_given(args)) - {"steps"}
    if given:
        raise ValueError(
            f"--resume takes the run's own config; only --steps may be given, not "
            f"{', '.join('--' + g.replace('_', '-') for g in sorted(given))}"
        )
    # The run may have moved: its directory is OUT/TASK/METHOD/seedN wherever it now is.
    cfg = dataclasses.replace(from_arguments(args, base), out=str(layout.out_of(run_dir)))
    if cfg.run_dir().resolve() != run_dir.resolve():
        raise ValueError(
            f"--resume {run_dir}: its config names {cfg.task}/{cfg.method}/seed{cfg.seed}"
        )
    return cfg


def _train(args: argparse.Namespace) -> int:
    return _run_trainer(
        "fgsf train",
        lambda: [_train_config(args)],
        resume=args.resume is not None,
        progress=args.progress,
        stop_at=args.stop_at,
    )


def _run_trainer(
    command: str,
    configs: Callable[[], list[TrainConfig]],
    *,
    resume: bool | None,
    progress: bool | None,
    stop_at: float | None,
) -> int:
    """Sets up and runs the one training loop; what ``fgsf train`` and ``fgsf ensemble`` do."""
    from fgsf.rl.checkpoint import CheckpointError
    from fgsf.rl.process import DirectoryLocked, die_with_parent
    from fgsf.rl.train import RunInterrupted, Trainer, exit_code

    die_with_parent()
    try:
        trainer = Trainer(configs(), resume=resume, progress=progress, stop_at=stop_at)
    except (ValueError, FileExistsError, CheckpointError, DirectoryLocked) as e:
        print(f"{command}: error: {e}", file=sys.stderr)
        return 2
    try:
        summaries = trainer.run()
    except RunInterrupted as e:
        print(f"{command}: {e}", file=sys.stderr)
        return exit_code(e, bool(trainer.diverged))
    for run_dir, summary in summaries.items():
        print(
            f"{run_dir}: {summary['steps']} steps, final eval return "
            f"{summary['final_eval_return']:.1f}"
        )
    for run_dir, error in trainer.diverged.items():
        print(f"{command}: error: {run_dir} stopped: {error}", file=sys.stderr)
    return exit_code(None, bool(trainer.diverged))


def _ensemble_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "ensemble",
        help="train several runs of one task as one batched model",
        description="Train runs of one task and architecture together, their networks as "
        "one batched model; each member writes its own OUT/TASK/METHOD/seedN directory as "
        "fgsf train would. The members are --methods x --seeds with the settings given, or "
        "the configs listed in --members FILE.json (what fgsf study --ensemble writes). "
        "When every member holds a checkpoint, the ensemble resumes from them.",
    )
    p.add_argument("--seeds", type=int, nargs="+", metavar="SEED", help="members' seeds")
    p.add_argument("--methods", nargs="+", metavar="METHOD", help="members' methods")
    p.add_argument(
        "--members",
        type=Path,
        metavar="FILE.json",
        help="a JSON list of the members' configs (config.json's fields) instead",
    )
    _progress_flag(p)
    _stop_at_flag(p, "every member")
    add_arguments(p, skip=("seed", "method"))
    p.set_defaults(run=_ensemble)


def _ensemble_members(args: argparse.Namespace) -> list[TrainConfig]:
    import json

    if args.members is not None:
        if args.seeds or args.methods or _settings_given(args):
            raise ValueError("--members takes the members' own configs; give no other settings")
        listed = json.loads(args.members.read_text())
        if not isinstance(listed, list):
            raise ValueError(f"--members {args.members}: expected a JSON list of configs")
        return [TrainConfig.from_json(json.dumps(c)) for c in listed]
    base = from_arguments(args).to_dict()
    chosen = args.methods or [base["method"]]
    _owned(args, chosen)
    given = given_settings(args)  # each member keeps those its method has
    return [
        TrainConfig(**{**base, "method": m, "seed": s, "options": given})
        for m in chosen
        for s in args.seeds or [base["seed"]]
    ]


def _ensemble(args: argparse.Namespace) -> int:
    return _run_trainer(
        "fgsf ensemble",
        lambda: _ensemble_members(args),
        resume=None,
        progress=args.progress,
        stop_at=args.stop_at,
    )


def _study_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from fgsf.study.spec import BUILTIN, RUN_AXES

    p = sub.add_parser(
        "study",
        help="run a grid of training runs (resumable), locally or on Ray",
        description="Run one of the thesis's studies (" + ", ".join(BUILTIN) + ") or "
        "a TOML study file. Rerunning skips finished runs and resumes the others. "
        "Any fgsf train flag below overrides that setting in every run.",
    )
    p.add_argument("study", metavar="NAME|FILE.toml", help="built-in study name or a TOML file")
    p.add_argument("--out", type=Path, required=True, help="study directory")
    p.add_argument("--tasks", nargs="+", metavar="TASK", help="replace the study's tasks")
    p.add_argument("--methods", nargs="+", metavar="METHOD", help="replace the study's methods")
    p.add_argument("--seeds", type=int, metavar="N", help="seeds 0..N-1 (default: the study's, 5)")
    p.add_argument("--steps", type=int, metavar="N", help="environment steps per run (default 1e6)")
    p.add_argument(
        "--part",
        type=int,
        metavar="N",
        help="only the runs of the study's part N (--dry-run lists every part's time)",
    )
    p.add_argument(
        "--dry-run",
        action="store_true",
        help="list the runs with their state, estimated time and memory; run nothing",
    )
    p.add_argument(
        "--backend",
        choices=("local", "ray"),
        default="local",
        help="local worker processes, or one Ray task per run (default: local)",
    )
    p.add_argument("--workers", type=int, help="local: concurrent runs (default: the core count)")
    p.add_argument(
        "--ensemble",
        type=int,
        default=1,
        metavar="K",
        help="train runs that can share a batched model (same task, architecture and schedule) "
        "as ensembles of up to K, one fgsf ensemble process each, a worker or Ray task each "
        "(default 1: every run its own process)",
    )
    p.add_argument(
        "--address",
        help="ray: address of an existing cluster (default: start a "
        "private instance on this machine, on loopback only)",
    )
    p.add_argument("--cpus-per-run", type=float, default=1.0, help="ray: CPUs per run (default 1)")
    p.add_argument("--gpus-per-run", type=float, default=0.0, help="ray: GPUs per run (default 0)")
    p.add_argument(
        "--retries",
        type=int,
        default=1,
        help="times a failed run is retried, resuming from its checkpoint (default 1)",
    )
    p.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="show the progress display (default: when stderr is a terminal)",
    )
    _stop_at_flag(p, "the study, every running run")
    add_arguments(p.add_argument_group("fgsf train settings for every run"), skip=RUN_AXES)
    p.set_defaults(run=_study)


def _study(args: argparse.Namespace) -> int:
    from fgsf.rl.process import DirectoryLock, DirectoryLocked
    from fgsf.study import runner

    try:
        study, runs, threads = _study_runs(args)
        for run in runs:
            runner.inspect(run)  # a directory holding another run is refused before any start
        if args.dry_run:
            _dry_run(study, runs, args)
            return 0
        lock = DirectoryLock(args.out, "study directory")  # one study process per --out
        backend = _backend(args, threads)
    except (ValueError, DirectoryLocked) as e:
        print(f"fgsf study: error: {e}", file=sys.stderr)
        return 2
    with lock:
        (args.out / "study.json").write_text(study.to_json())
        try:
            jobs = runner.pack(runs, args.ensemble)
            failed = runner.run_study(
                jobs,
                args.out,
                backend,
                retries=args.retries,
                progress=args.progress,
                stop_at=args.stop_at,
            )
        except runner.StudyInterrupted as e:
            print(f"fgsf study: {e}", file=sys.stderr)
            return e.status
    for name, outcome in failed.items():
        print(f"fgsf study: {name} failed: {outcome.error}", file=sys.stderr)
    lost = sum(len(runner.runs_of(j)) for j in jobs if j.name in failed)
    print(
        f"{args.out}: {len(runs) - lost}/{len(runs)} runs done; "
        f"tables: fgsf report {args.out}; figures: fgsf plot {args.out}"
    )
    return 1 if failed else 0


def _study_runs(args: argparse.Namespace) -> tuple[Study, list[StudyRun], int]:
    from fgsf.study.plan import narrow, plan, threads_per_run
    from fgsf.study.spec import load_study

    overrides = _settings_given(args)
    study = narrow(
        load_study(args.study),
        tasks=args.tasks,
        methods=args.methods,
        seeds=args.seeds,
        steps=args.steps,
        overrides=overrides,
    )
    threads = threads_per_run(
        args.backend,
        workers=args.workers,
        cpus_per_run=args.cpus_per_run,
        gpus_per_run=args.gpus_per_run,
    )
    if args.retries < 0:
        raise ValueError(f"--retries must be >= 0, got {args.retries}")
    if args.ensemble < 1:
        raise ValueError(f"--ensemble must be >= 1, got {args.ensemble}")
    runs = plan(study, args.out, None if "torch_threads" in overrides else threads)
    if args.part is not None:
        last = len(study.parts) + 1
        if not study.parts or not 1 <= args.part <= last:
            raise ValueError(
                f"--part {args.part}: study {study.name!r} has "
                + (f"parts 1 to {last}" if study.parts else "no parts")
            )
        runs = [r for r in runs if study.part_of(r) == args.part]
    return study, runs, threads


def _backend(args: argparse.Namespace, threads: int) -> Backend:
    from fgsf.study import runner

    if args.backend == "ray":
        return runner.RayBackend(args.address, args.cpus_per_run, args.gpus_per_run, threads)
    return runner.LocalBackend(args.workers or runner.usable_cpus(), threads)


def _dry_run(study: Study, runs: list[StudyRun], args: argparse.Namespace) -> None:
    from fgsf.study import runner
    from fgsf.study.estimate import busy, estimate, makespan

    load = os.getloadavg()[0]  # before the timing below adds its own
    states = {r.name: runner.inspect(r) for r in runs}
    slots = args.workers or runner.usable_cpus() if args.backend == "local" else None
    costs = estimate(
        [r for r in runs if states[r.name].status != "done"],
        {name: s.step for name, s in states.items()},
        workers=slots or 1,
    )
    width = max(len(r.name) for r in runs)
    print(f"{'run':<{width}}  {'state':<16}  {'time left':>9}  {'memory':>8}")
    for r in runs:
        s, c = states[r.name], costs.get(r.name)
        state = s.status if s.status != "resumable" else f"resume @ {s.step}"
        print(
            f"{r.name:<{width}}  {state:<16}  {_hours(c.seconds) if c else '-':>9}  "
            f"{f'{c.bytes / 2**30:.2f} GB' if c else '-':>8}"
        )

    def total(what: str, chosen: list[StudyRun]) -> str:
        left = [costs[r.name].seconds for r in chosen if r.name in costs]
        line = f"{what}: {len(chosen)} runs, {len(left)} to do: {_hours(sum(left))} of run time"
        if slots:
            line += f", about {_hours(makespan(left, slots))} on {slots} workers"
        return line

    if study.parts:
        for number in sorted({study.part_of(r) for r in runs}):
            print(total(f"part {number}", [r for r in runs if study.part_of(r) == number]))
    print(total("all", runs) + " (measured here on the CPU; see fgsf.study.estimate)")
    threads = max((r.config.torch_threads for r in runs), default=1)
    if costs and (warning := busy(load, runner.usable_cpus(), threads)):  # costs: timed
        print(warning)
    if args.ensemble > 1:
        jobs = runner.pack(runs, args.ensemble)
        packs = [j for j in jobs if isinstance(j, runner.Pack)]
        print(
            f"--ensemble {args.ensemble}: {len(jobs)} processes, "
            f"{sum(p.size for p in packs)} runs in {len(packs)} ensembles"
        )


def _hours(seconds: float) -> str:
    return f"{seconds / 3600:.1f} h" if seconds >= 3600 else f"{seconds / 60:.0f} min"


def _results_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "report",
        help="write a study's tables (report.md, report.json)",
        description="Tables of final return, steps to 90%, the primacy-bias "
        "characterisation and the time overhead, from the study's run directories.",
    )
    p.add_argument("study_dir", type=Path, metavar="STUDY_DIR")
    p.add_argument(
        "--at",
        type=_step,
        metavar="STEP",
        help="read every run as it stood at this step (runs that reached it count as finished), "
        "into report_at_STEP.md and .json beside the full report",
    )
    _lost_argument(p, "into STUDY_DIR/lost/report_at_STEP.md")
    p.add_argument(
        "--check",
        action="store_true",
        help="write nothing; exit 1 naming every block of STUDY_DIR/README.md that differs from "
        "what the report renders now (each block reads its own --at and --lost)",
    )
    p.set_defaults(run=_report)
    p = sub.add_parser(
        "plot",
        help="write a study's figures (PNG and PDF)",
        description="The thesis's figures from the study's run directories, into "
        "STUDY_DIR/figures (or --out).",
    )
    p.add_argument("study_dir", type=Path, metavar="STUDY_DIR")
    p.add_argument(
        "--out",
        type=Path,
        help="folder for the figures (default: STUDY_DIR/figures; with --at, figures_at_STEP; "
        "with --lost, under STUDY_DIR/lost)",
    )
    p.add_argument(
        "--at", type=_step, metavar="STEP", help="draw every run as it stood at this step"
    )
    _lost_argument(p, "")
    p.set_defaults(run=_plot)


def _lost_argument(p: argparse.ArgumentParser, where: str) -> None:
    p.add_argument(
        "--lost",
        action="store_true",
        help="with --at: a run that has not reached STEP is read from the newest record of it "
        "under STUDY_DIR/lost that has (what it logged before its checkpoints stayed on "
        "another machine)" + (f", {where}" if where else ""),
    )


def _step(text: str) -> int:
    """An environment step, written as 200000 or 2e5."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value >= 1 and value == int(value)):
        raise argparse.ArgumentTypeError(f"a step is a whole number of at least 1, got {text!r}")
    return int(value)


def _report(args: argparse.Namespace) -> int:
    """Writes the report and the README's blocks (``fgsf.study.readme``), or checks them."""
    from fgsf.study import readme
    from fgsf.study.report import write_report

    path = args.study_dir / readme.README
    try:
        if args.check:
            if args.at is not None or args.lost:
                raise ValueError("--check reads what each block names: give no --at or --lost")
            stale = readme.check(path) if path.exists() else []
            for line in stale:
                print(f"fgsf report: {line}", file=sys.stderr)
            if stale:
                print(f"fgsf report: write them with fgsf report {args.study_dir}", file=sys.stderr)
            return 1 if stale else 0
        # A folder of studies read together (results/priming-lam) has blocks and no report.
        if (args.study_dir / "runs").is_dir() or not path.exists():
            print(write_report(args.study_dir, args.at, lost=args.lost))
        if path.exists() and (changed := readme.update(path)):
            print(f"{path}: {changed} block{'s' * (changed > 1)} rewritten")
    except ValueError as e:
        print(f"fgsf report: error: {e}", file=sys.stderr)
        return 2
    return 0


def _plot(args: argparse.Namespace) -> int:
    from fgsf.study.plots import write_figures
    from fgsf.study.results import LOST

    try:
        name = "figures" if args.at is None else f"figures_at_{args.at}"
        default = args.study_dir / LOST / name if args.lost else args.study_dir / name
        for path in write_figures(args.study_dir, args.out or default, args.at, lost=args.lost):
            print(path)
    except ValueError as e:
        print(f"fgsf plot: error: {e}", file=sys.stderr)
        return 2
    return 0


# The optional dependencies each command may need, and the extra that installs them.
EXTRAS = {
    "dm_control": "rl",
    "mujoco": "rl",
    "scipy": "rl",
    "tensorboard": "rl",
    "tqdm": "rl",
    "matplotlib": "study",
    "ray": "ray",
    "gymnasium": "gym",
    "imageio": "gym",  # Gymnasium's MuJoCo envs import it
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="fgsf",
        description="Fisher-guided selective forgetting against the primacy bias in deep RL.",
    )
    sub = parser.add_subparsers(required=True, metavar="COMMAND")
    _train_parser(sub)
    _ensemble_parser(sub)
    _study_parser(sub)
    _results_parser(sub)
    _portable_parser(sub)
    args = parser.parse_args(argv)
    try:
        return int(args.run(args))
    except ModuleNotFoundError as e:
        extra = EXTRAS.get((e.name or "").split(".")[0])
        if extra is None:
            raise
        command = args.run.__name__.lstrip("_")  # _train → train
        print(
            f"fgsf {command}: error: {e.name} is not installed; this command needs "
            f"pip install 'fgsf[{extra}]'",
            file=sys.stderr,
        )
        return 2


if __name__ == "__main__":
    sys.exit(main())
