"""The ``fgsf`` command: ``fgsf train`` runs (or resumes) one training run."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from fgsf.config import TrainConfig, add_arguments, from_arguments

__all__ = ["main"]


def _train_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("train", help="train SAC with one intervention on one dm-control task",
                       description="Train Soft Actor-Critic on a dm-control task with one of the "
                       "thesis's methods, logging its diagnostics to OUT/TASK/METHOD/seedN.")
    p.add_argument("--resume", metavar="RUN_DIR", type=Path,
                   help="continue the run in RUN_DIR from its last checkpoint (only --steps may "
                   "change, to extend it)")
    p.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                   help="show a progress bar (default: when stderr is a terminal)")
    add_arguments(p)
    p.set_defaults(run=_train)


def _resumed_config(args: argparse.Namespace) -> TrainConfig:
    run_dir: Path = args.resume
    config_path = run_dir / "config.json"
    if not config_path.exists():
        raise ValueError(f"--resume {run_dir}: no config.json there; not a run directory")
    base = TrainConfig.from_json(config_path.read_text())
    given = {f.name for f in dataclasses.fields(TrainConfig) if hasattr(args, f.name)} - {"steps"}
    if given:
        raise ValueError(f"--resume takes the run's own config; only --steps may be given, not "
                         f"{', '.join('--' + g.replace('_', '-') for g in sorted(given))}")
    # The run may have moved: its directory is OUT/TASK/METHOD/seedN wherever it now is.
    cfg = dataclasses.replace(from_arguments(args, base), out=str(run_dir.resolve().parents[2]))
    if cfg.run_dir().resolve() != run_dir.resolve():
        raise ValueError(f"--resume {run_dir}: its config names {cfg.task}/{cfg.method}/seed{cfg.seed}")
    return cfg


def _train(args: argparse.Namespace) -> int:
    from fgsf.checkpoint import CheckpointError
    from fgsf.train import RunInterrupted, Trainer, TrainingDiverged

    try:
        cfg = _resumed_config(args) if args.resume else from_arguments(args)
        trainer = Trainer(cfg, resume=args.resume is not None, progress=args.progress)
    except (ValueError, FileExistsError, CheckpointError) as e:
        print(f"fgsf train: error: {e}", file=sys.stderr)
        return 2
    try:
        summary = trainer.run()
    except RunInterrupted as e:
        print(f"fgsf train: {e}", file=sys.stderr)
        return 128 + e.signum
    except TrainingDiverged as e:
        print(f"fgsf train: error: {e}", file=sys.stderr)
        return 1
    print(f"{cfg.run_dir()}: {summary['steps']} steps, final eval return "
          f"{summary['final_eval_return']:.1f}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="fgsf", description="Fisher-guided selective forgetting "
                                     "against the primacy bias in deep RL.")
    sub = parser.add_subparsers(required=True, metavar="COMMAND")
    _train_parser(sub)
    args = parser.parse_args(argv)
    return int(args.run(args))


if __name__ == "__main__":
    sys.exit(main())
