"""One typed configuration for a training run; every field is a `fgsf train` flag.

Field docstrings live in ``metadata["help"]`` and become the CLI's ``--help``. ``validate``
refuses bad values before any work starts. Settings of a registered method of its own
(:class:`fgsf.rl.methods.Option`) are flags too and live in ``options``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path

from fgsf.kernels import LAWS, LawKeywords, ScrubOptions
from fgsf.rl import layout
from fgsf.rl.sac import SACConfig

__all__ = ["TrainConfig", "add_arguments", "field_names", "from_arguments", "to_flags"]

SCRUB_TARGETS = ("both", "critic", "actor")
FISHER_KINDS = ("mc", "exact", "empirical")
FISHER_STRUCTURES = ("diag", "kfac")
LAM_SCHEDULES = ("constant", "adaptive")
NOISE_MATCHES = ("none", "fgsf")

# The noise law and its constants, chosen by the calibration in README.md ("Choosing the noise
# law"); the absolute law's damping is Golatkar et al.'s.
DEFAULT_LAW = "relative"
DEFAULT_FLOOR = 1e-3
DEFAULT_SAMPLES = 1e7
DEFAULT_DAMPING = 1e-8
DEFAULT_MAX_STD: float | None = None


def _f(default: object, help: str, **kw: object) -> typing.Any:
    return field(default=default, metadata={"help": help, **kw})


@dataclass
class TrainConfig:
    """Everything that defines a run; written to ``config.json`` in the run directory."""

    task: str = _f("cheetah-run", "dm-control suite task as domain-task, e.g. walker-walk")
    method: str = _f(
        "sac",
        "intervention: a registered method (fgsf.rl.methods), or several joined by + (reset+fgsf)",
    )
    steps: int = _f(1_000_000, "environment steps to train for")
    seed: int = _f(0, "seeds python, numpy, torch, the environment and the scrub noise")
    replay_ratio: float = _f(1.0, "SAC updates per environment step (0.5, 1, 2, 4, ...)")
    lr: float = _f(3e-4, "Adam learning rate of actor, critics and temperature")
    gamma: float = _f(0.99, "discount factor")
    tau: float = _f(0.005, "Polyak coefficient of the target critics, per environment step")
    batch_size: int = _f(256, "minibatch size")
    hidden: tuple[int, ...] = _f((256, 256), "hidden layer widths of actor and critics")
    buffer_size: int = _f(1_000_000, "replay buffer capacity in transitions")
    learning_starts: int = _f(5000, "uniformly random actions before the first update")
    prime_updates: int = _f(
        0,
        "priming (Nikishin et al. 2022): right after learning starts, this "
        "many updates on the first --prime-transitions transitions only, then "
        "training goes on as usual; interventions act during priming too",
    )
    prime_transitions: int = _f(
        0,
        "priming: the first this many transitions (0: all those collected before learning starts)",
    )
    reset_every: int = _f(200_000, "method reset: environment steps between full agent resets")
    lam: float = _f(5e-7, "method fgsf: forgetting strength lambda")
    sigma: float = _f(1.0, "method fgsf: sigma of the scrub, enters as (lam sigma^2)^(1/4)")
    scrub_every: int = _f(10, "methods fgsf, gaussian: updates between two noise injections")
    scrub: str = _f(
        "both", "method fgsf: networks to scrub: " + ", ".join(SCRUB_TARGETS), choices=SCRUB_TARGETS
    )
    fisher: str = _f(
        "mc",
        "critic Fisher: mc (sampled Gaussian targets), exact (Gauss-Newton), "
        "empirical (replay TD targets)",
        choices=FISHER_KINDS,
    )
    fisher_structure: str = _f(
        "diag",
        "method fgsf: the Fisher that shapes the noise: diag (per "
        "weight) or kfac (Kronecker-factored per nn.Linear)",
        choices=FISHER_STRUCTURES,
    )
    kfac_every: int = _f(
        20,
        "fisher structure kfac: scrubs between two samples of the factors "
        "(and recomputations of their inverse fourth roots); noise every scrub",
    )
    kfac_decay: typing.Optional[float] = _f(
        0.9,
        "fisher structure kfac: EMA decay of the factors over their samples (none: running mean)",
    )
    lam_schedule: str = _f(
        "constant",
        "method fgsf: constant lambda, or adaptive (follows the "
        "Fisher-trace phases, see fgsf.rl.schedule)",
        choices=LAM_SCHEDULES,
    )
    law: str = _f(
        DEFAULT_LAW,
        "method fgsf: noise law: relative, std = c (samples max(F / "
        "layer mean of F, floor))^(-1/4), or absolute, the thesis's c (F + damping)^(-1/4); "
        "c = (lam sigma^2)^(1/4)",
        choices=LAWS,
    )
    floor: float = _f(
        DEFAULT_FLOOR,
        "law relative: lower bound on F / (the layer's mean F); "
        "the largest std is floor^(-1/4) times that at mean F",
    )
    samples: float = _f(
        DEFAULT_SAMPLES,
        "law relative: the layer-mean Fisher counts as that of "
        "this many samples: a weight of mean F gets std c samples^(-1/4)",
    )
    damping: float = _f(
        DEFAULT_DAMPING,
        "method fgsf, law absolute: added to every Fisher entry "
        "(kfac: split between the two factors)",
    )
    max_std: typing.Optional[float] = _f(
        DEFAULT_MAX_STD, "method fgsf: cap on the per-weight noise std (none: no cap)"
    )
    noise_std: typing.Optional[float] = _f(
        None, "method gaussian: noise std (none: sqrt(0.001 |mean of the network's parameters|))"
    )
    noise_match: str = _f(
        "none",
        "method gaussian: none, or fgsf: at each scrub isotropic noise "
        "with the energy the fgsf scrub (same Fisher, law and lam) would add",
        choices=NOISE_MATCHES,
    )
    eval_every: int = _f(10_000, "environment steps between evaluations")
    eval_episodes: int = _f(10, "episodes per evaluation, with the mean action")
    log_every: int = _f(1000, "environment steps between two metrics.csv rows")
    checkpoint_every: int = _f(50_000, "environment steps between checkpoints")
    probe_size: int = _f(
        1024,
        "states in the probe batch of the dormant and policy-KL diagnostics, drawn afresh from "
        "the replay buffer at every metrics row",
    )
    out: str = _f("runs", "root of the run directories (OUT/TASK/METHOD/seedN)")
    device: str = _f("auto", "torch device: auto (cuda when present), cpu, cuda, cuda:1, ...")
    torch_threads: int = _f(2, "torch intra-op threads (the scrub kernel uses as many)")
    tensorboard: bool = _f(True, "also write TensorBoard events")
    # The settings of registered methods' own options (fgsf.rl.methods.Option), by name.
    options: dict[str, typing.Any] = field(default_factory=dict, metadata={"help": ""})

    def option(self, name: str) -> typing.Any:
        """A method option's value in this run: as given, else its registered default."""
        from fgsf.rl import methods

        found = methods.option_of(name)
        if found is None:
            raise KeyError(f"no registered method has an option {name!r}")
        return self.options.get(name, found.default)

    def agent_config(self) -> SACConfig:
        """The agent's own settings."""
        return SACConfig(
            hidden=self.hidden,
            lr=self.lr,
            gamma=self.gamma,
            tau=self.tau,
            critic_fisher=self.fisher,
        )

    def law_options(self) -> LawKeywords:
        """The keywords of :func:`fgsf.scrub_` that this run's noise law takes."""
        return {
            "sigma": self.sigma,
            "damping": self.damping,
            "max_std": self.max_std,
            "law": self.law,
            "floor": self.floor,
            "samples": self.samples,
        }

    def run_dir(self) -> Path:
        return layout.run_dir(self.out, self.task, self.method, self.seed)

    def validate(self) -> None:
        """Raises ``ValueError`` listing every field whose value is invalid."""
        problems = []

        def need(ok: bool, name: str, what: str) -> None:
            if not ok:
                problems.append(f"--{name.replace('_', '-')} {what}, got {getattr(self, name)!r}")

        from fgsf.rl.envs import task_names  # dm-control loads slowly; only when validating

        need(
            self.task in task_names(),
            "task",
            f"must be a dm-control suite task ({', '.join(task_names())})",
        )
        from fgsf.rl import methods

        try:
            parts = methods.parts(self.method)
        except ValueError as e:
            problems.append(f"--method: {e}")
            parts = []
        own = {o.name: o for m in parts for o in m.options}
        for name, value in self.options.items():
            if name not in own:
                problems.append(
                    f"--{name.replace('_', '-')} is not an option of --method {self.method}"
                )
                continue
            try:
                own[name].parse(value)
            except ValueError as e:
                problems.append(str(e))
        for m in parts:
            problems += m.check(self) if m.check is not None else []
        need(self.scrub in SCRUB_TARGETS, "scrub", f"must be one of {', '.join(SCRUB_TARGETS)}")
        need(self.fisher in FISHER_KINDS, "fisher", f"must be one of {', '.join(FISHER_KINDS)}")
        need(
            self.fisher_structure in FISHER_STRUCTURES,
            "fisher_structure",
            f"must be one of {', '.join(FISHER_STRUCTURES)}",
        )
        need(
            self.lam_schedule in LAM_SCHEDULES,
            "lam_schedule",
            f"must be one of {', '.join(LAM_SCHEDULES)}",
        )
        need(
            self.kfac_decay is None or 0 <= self.kfac_decay < 1,
            "kfac_decay",
            "must be in [0, 1) or none",
        )
        for name in (
            "steps",
            "batch_size",
            "buffer_size",
            "reset_every",
            "scrub_every",
            "kfac_every",
            "eval_every",
            "eval_episodes",
            "log_every",
            "checkpoint_every",
            "probe_size",
            "torch_threads",
        ):
            need(getattr(self, name) >= 1, name, "must be >= 1")
        need(self.learning_starts >= 0, "learning_starts", "must be >= 0")
        need(self.prime_updates >= 0, "prime_updates", "must be >= 0")
        need(
            0 <= self.prime_transitions <= self.learning_starts,
            "prime_transitions",
            f"must be in [0, --learning-starts = {self.learning_starts}]",
        )
        need(
            self.prime_updates == 0 or 1 <= self.learning_starts <= self.buffer_size,
            "prime_updates",
            "needs 1 <= --learning-starts <= --buffer-size (the transitions it primes on must be "
            "in the buffer)",
        )
        need(0 <= self.seed < 2**31, "seed", "must be in [0, 2^31)")
        need(
            math.isfinite(self.replay_ratio) and self.replay_ratio > 0,
            "replay_ratio",
            "must be > 0",
        )
        need(math.isfinite(self.lr) and self.lr > 0, "lr", "must be > 0")
        need(0 <= self.gamma < 1, "gamma", "must be in [0, 1)")
        need(0 < self.tau <= 1, "tau", "must be in (0, 1]")
        need(
            len(self.hidden) >= 1 and all(h >= 1 for h in self.hidden),
            "hidden",
            "must be one or more widths >= 1",
        )
        need(self.batch_size <= self.buffer_size, "batch_size", "must not exceed --buffer-size")
        need(
            self.noise_std is None or (math.isfinite(self.noise_std) and self.noise_std > 0),
            "noise_std",
            "must be > 0 or none",
        )
        need(self.law in LAWS, "law", f"must be one of {', '.join(LAWS)}")
        need(
            self.noise_match in NOISE_MATCHES,
            "noise_match",
            f"must be one of {', '.join(NOISE_MATCHES)}",
        )
        need(
            self.noise_match == "none" or self.noise_std is None,
            "noise_std",
            "must be none with --noise-match fgsf (the match sets the std)",
        )
        need(
            self.device == "auto" or self.device == "cpu" or self.device.startswith("cuda"),
            "device",
            "must be auto, cpu or cuda[:N]",
        )
        try:
            ScrubOptions(**self.law_options()).check(self.lam)
        except ValueError as e:
            problems.append(f"scrub settings: {e}")
        if problems:
            raise ValueError("invalid configuration:\n  " + "\n  ".join(problems))

    def to_json(self) -> str:
        data = dataclasses.asdict(self)
        if not data["options"]:
            del data["options"]  # the built-in methods' configs read as they always have
        return json.dumps(data, indent=2)

    @classmethod
    def from_json(cls, text: str) -> TrainConfig:
        data = json.loads(text)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown config keys {unknown}")
        data["hidden"] = tuple(data.get("hidden", cls.hidden))
        data.setdefault("law", "absolute")  # configs from before the relative law ran this one
        return cls(**data)


def _optional_float(text: str) -> float | None:
    return None if text.lower() == "none" else float(text)


def add_arguments(parser: argparse._ActionsContainer, *, skip: tuple[str, ...] = ()) -> None:
    """One flag per field, with its type, default and help; defaults print in ``--help``.

    Flags left out do not appear in the parsed namespace (``SUPPRESS``), so an explicit
    ``--max-std none`` still overrides a base config.
    """
    from fgsf.rl import methods

    hints = typing.get_type_hints(TrainConfig)
    for f in dataclasses.fields(TrainConfig):
        if f.name in skip or f.name == "options":
            continue
        flag = "--" + f.name.replace("_", "-")
        kind = hints[f.name]
        help_text = f"{f.metadata['help']} (default: {f.default})"
        if f.name == "method":  # the registry's methods, plugins included, as registered now
            listed = "; ".join(f"{m}: {methods.get(m).description}" for m in methods.names())
            listed = listed.replace("%", "%%")  # argparse formats help with %
            help_text = f"{listed}; or several joined by + (reset+fgsf) (default: {f.default})"
        if kind is bool:
            parser.add_argument(
                flag,
                action=argparse.BooleanOptionalAction,
                default=argparse.SUPPRESS,
                help=help_text,
            )
        elif kind == tuple[int, ...]:
            parser.add_argument(
                flag, type=int, nargs="+", default=argparse.SUPPRESS, metavar="N", help=help_text
            )
        elif kind == typing.Optional[float]:
            parser.add_argument(
                flag,
                type=_optional_float,
                default=argparse.SUPPRESS,
                metavar="X|none",
                help=help_text,
            )
        else:
            parser.add_argument(
                flag,
                type=kind,
                default=argparse.SUPPRESS,
                choices=f.metadata.get("choices"),
                help=help_text,
            )
    for name in methods.names():
        for o in methods.get(name).options:
            parser.add_argument(
                "--" + o.name.replace("_", "-"),
                dest=o.name,
                type=type(o.default),
                default=argparse.SUPPRESS,
                help=f"method {name}: {o.help} (default: {o.default})",
            )


def from_arguments(args: argparse.Namespace, base: TrainConfig | None = None) -> TrainConfig:
    """The config from parsed flags: the ones given override ``base`` (or the defaults)."""
    from fgsf.rl import methods

    base = base or TrainConfig()
    given = {name: getattr(args, name) for name in field_names() if hasattr(args, name)}
    if "hidden" in given:
        given["hidden"] = tuple(given["hidden"])
    options = {name: getattr(args, name) for name in methods.all_options() if hasattr(args, name)}
    return dataclasses.replace(base, **given, options={**base.options, **options})


def field_names() -> tuple[str, ...]:
    """The settings every run has (a method's own options aside)."""
    return tuple(f.name for f in dataclasses.fields(TrainConfig) if f.name != "options")


def to_flags(cfg: TrainConfig) -> list[str]:
    """The ``fgsf train`` flags that recreate ``cfg`` exactly."""
    flags = []
    settings = dataclasses.asdict(cfg)
    for name, value in [*((k, settings[k]) for k in field_names()), *cfg.options.items()]:
        flag = "--" + name.replace("_", "-")
        if isinstance(value, bool):
            flags.append(flag if value else "--no-" + flag[2:])
        elif isinstance(value, (tuple, list)):
            flags += [flag, *map(str, value)]
        else:
            flags += [
                flag,
                "none"
                if value is None
                else repr(value)
                if isinstance(value, float)
                else str(value),
            ]
    return flags
