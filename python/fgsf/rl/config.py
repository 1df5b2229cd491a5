"""One typed configuration for a training run: the settings every run has, and its method's own.

The shared fields are ``fgsf train`` flags; their help lives in ``metadata["help"]`` and becomes
the CLI's ``--help``. A method's settings are its typed record (:mod:`fgsf.rl.options`), one per
part of the method, parsed once where the config is made (from flags, a study's values or a
``config.json``) and handed as that record to the method: ``cfg.settings["fgsf"].lam``.
:attr:`TrainConfig.options` is their flat view by name, ``config.json``'s ``options``.
``validate`` refuses bad values before any work starts.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path

from fgsf.rl import layout, methods
from fgsf.rl.networks import LOG_STD_RANGES
from fgsf.rl.options import Options, coerce, settings_of
from fgsf.rl.sac import CRITIC_FISHERS, SACConfig

__all__ = [
    "TrainConfig",
    "add_arguments",
    "field_names",
    "from_arguments",
    "given_settings",
    "to_flags",
    "unowned",
]

POSITIVE = (
    "steps",
    "batch_size",
    "buffer_size",
    "eval_every",
    "eval_episodes",
    "log_every",
    "checkpoint_every",
    "probe_size",
    "torch_threads",
)


def _f(default: object, help: str, **kw: object) -> typing.Any:
    return field(default=default, metadata={"help": help, **kw})


def _values(record: Options) -> dict[str, typing.Any]:
    """A settings record's values by field name."""
    return {s.name: getattr(record, s.name) for s in settings_of(type(record))}


def _records(
    method: str, made: dict[str, Options], given: dict[str, typing.Any]
) -> tuple[dict[str, Options], dict[str, typing.Any]]:
    """``method``'s settings records, by part: each part's record parsed from ``given`` over
    the one ``made`` holds for it (a copy's), over its defaults; and the names in ``given`` no
    registered method has, for :meth:`TrainConfig.validate` to name. Settings of other
    registered methods are dropped (a study's overrides and an ensemble's flags reach the
    methods that have them)."""
    try:
        parts = methods.parts(method)
    except ValueError:
        return {}, dict(given)  # an unknown method: validate says so
    records = {}
    for m in parts:
        own = {s.name for s in settings_of(m.options)}
        kept = made.get(m.name)
        values = _values(kept) if isinstance(kept, m.options) else {}
        records[m.name] = m.options.parse({**values, **{k: given[k] for k in own & set(given)}})
    known = methods.all_options()
    return records, {k: v for k, v in given.items() if k not in known}


@dataclass(init=False)
class TrainConfig:
    """Everything that defines a run; written to ``config.json`` in the run directory.

    ``TrainConfig(**values)`` takes the shared fields and any method's settings by name
    (``options``, or keywords), each value coerced to its declared type
    (:func:`fgsf.rl.options.coerce`, the one place) into the method's records; ``settings``
    takes records already made (``dataclasses.replace`` passes them).
    """

    task: str = _f(
        "cheetah-run",
        "dm-control suite task as domain-task, e.g. walker-walk; or gym:ENV_ID, a registered "
        "Gymnasium id with a bounded Box action space, e.g. gym:HalfCheetah-v5",
    )
    task_kwargs: str = _f(
        "",
        "a gym: task's constructor keywords as a JSON object, e.g. "
        "'{\"forward_reward_weight\": 2.0}'",
    )
    method: str = _f(
        "sac",
        "intervention: a registered method (fgsf.rl.methods), or several joined by + (reset+fgsf)",
    )
    steps: int = _f(1_000_000, "environment steps to train for")
    seed: int = _f(
        0, "seeds python, numpy, torch, the environment, the update's and the scrub's noise"
    )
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
    fisher: str = _f(
        "mc",
        "critic Fisher: mc (sampled Gaussian targets), exact (Gauss-Newton), "
        "empirical (replay TD targets)",
        choices=CRITIC_FISHERS,
    )
    log_std: str = _f(
        "clip",
        "the actor's log σ head: clip (clamped to [-20, 2], Stable-Baselines3's; a fresh "
        "actor's σ ≈ 1) or tanh (squashed smoothly into [-5, 2], pytorch_sac's; σ ≈ 0.22; "
        "the default until 2026-12-18, and every committed result's)",
        choices=tuple(LOG_STD_RANGES),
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
    # The method's settings: each part's record, by the part's name (``fgsf`` of reset+fgsf).
    settings: dict[str, Options] = field(default_factory=dict, metadata={"help": ""})

    def __init__(
        self,
        options: dict[str, typing.Any] | None = None,
        settings: dict[str, Options] | None = None,
        **values: typing.Any,
    ):
        hints = _hints()
        for f in dataclasses.fields(TrainConfig):
            if f.name != "settings":
                value = values.pop(f.name) if f.name in values else f.default
                setattr(self, f.name, coerce(hints[f.name], value, f.name))
        given = {**(options or {}), **values}
        self.settings, self._unowned = _records(self.method, settings or {}, given)

    @property
    def options(self) -> dict[str, typing.Any]:
        """The method's settings by name, every one of them: a view of :attr:`settings`,
        ``config.json``'s ``options``."""
        return {k: v for record in self.settings.values() for k, v in _values(record).items()}

    def agent_config(self) -> SACConfig:
        """The agent's own settings."""
        return SACConfig(
            hidden=self.hidden,
            lr=self.lr,
            gamma=self.gamma,
            tau=self.tau,
            critic_fisher=self.fisher,
            log_std=self.log_std,
        )

    def intervention(self) -> methods.Intervention[typing.Any]:
        """The run's method, each part given its own settings and the run's seed and sizes (a
        method reads no ``TrainConfig``)."""
        context = methods.RunContext(
            seed=self.seed,
            steps=self.steps,
            replay_ratio=self.replay_ratio,
            batch_size=self.batch_size,
            hidden=self.hidden,
        )
        return methods.make_intervention(self.method, self.settings, context)

    def run_dir(self) -> Path:
        return layout.run_dir(self.out, self.task, self.method, self.seed)

    def validate(self) -> None:
        """Raises ``ValueError`` listing every field whose value is invalid."""
        problems = []

        def need(ok: bool, name: str, what: str) -> None:
            if not ok:
                problems.append(f"--{name.replace('_', '-')} {what}, got {getattr(self, name)!r}")

        problems += self._task_problems()
        try:
            parts = methods.parts(self.method)
        except ValueError as e:
            problems.append(f"--method: {e}")
            parts = []
        if parts:
            for name in self._unowned:
                problems.append(
                    f"--{name.replace('_', '-')} is not an option of --method {self.method}"
                )
        if parts and not self._unowned:
            for record in self.settings.values():
                problems += record.problems()
        need(self.fisher in CRITIC_FISHERS, "fisher", f"must be one of {', '.join(CRITIC_FISHERS)}")
        need(
            self.log_std in LOG_STD_RANGES,
            "log_std",
            f"must be one of {', '.join(LOG_STD_RANGES)}",
        )
        for name in POSITIVE:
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
            self.device == "auto" or self.device == "cpu" or self.device.startswith("cuda"),
            "device",
            "must be auto, cpu or cuda[:N]",
        )
        if problems:
            raise ValueError("invalid configuration:\n  " + "\n  ".join(problems))

    def _task_problems(self) -> list[str]:
        """What is wrong with the task and its keywords (made once, only to check them)."""
        from fgsf.rl import gym_env
        from fgsf.rl.envs import task_names  # dm-control loads slowly; only when validating

        if self.task.startswith(gym_env.PREFIX):
            try:
                problem = gym_env.check_task(self.task, gym_env.parse_kwargs(self.task_kwargs))
            except ValueError as e:
                problem = str(e)
            return [] if problem is None else [f"--task: {problem}"]
        if self.task not in task_names():
            return [
                f"--task must be a dm-control suite task ({', '.join(task_names())}) or "
                f"gym:ENV_ID, got {self.task!r}"
            ]
        if self.task_kwargs:
            return [f"--task-kwargs is for gym: tasks, not the suite's {self.task!r}"]
        return []

    def to_dict(self) -> dict[str, typing.Any]:
        """Every setting as ``config.json`` holds them, ``out`` too: the shared fields and,
        under ``options``, the method's settings by name."""
        return {**{name: getattr(self, name) for name in field_names()}, "options": self.options}

    def portable(self) -> dict[str, typing.Any]:
        """The settings as a run records them: without ``out``, the machine's path of its
        directory, which the directory's own place gives (:func:`fgsf.rl.layout.out_of`)."""
        data = self.to_dict()
        del data["out"]
        if not data["options"]:
            del data["options"]  # a method without settings: as configs always read
        if not data["task_kwargs"]:
            del data["task_kwargs"]  # as configs read before gym: tasks
        return data

    def to_json(self) -> str:
        return json.dumps(self.portable(), indent=2)

    @classmethod
    def from_json(cls, text: str) -> TrainConfig:
        """A ``config.json``, of this version or an earlier one, whose settings were all flat
        fields (each method's among them, for every run): those of other methods are dropped,
        and a run from before the relative law ran the absolute one; one from before
        ``log_std`` had the tanh head, then the only one. Without ``out`` (as runs write them
        now) it is the default: the caller knows where the file lies."""
        data = json.loads(text)
        data.setdefault("log_std", "tanh")
        flat = "options" not in data
        options = dict(data.pop("options", {}))
        known = set(field_names()) | set(methods.all_options())
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown config keys {unknown}")
        options.update({k: data.pop(k) for k in list(data) if k not in field_names()})
        if flat:
            options.setdefault("law", "absolute")
        return cls(options=options, **data)


def _hints() -> dict[str, typing.Any]:
    return typing.get_type_hints(TrainConfig)


def unowned(given: typing.Iterable[str], method_names: typing.Iterable[str]) -> list[str]:
    """The settings in ``given`` that none of ``method_names`` has, as flags."""
    owned = {s for m in method_names for s in methods.options_of(m)}
    return [f"--{g.replace('_', '-')}" for g in given if g not in owned]


def _flag_type(hint: typing.Any) -> dict[str, typing.Any]:
    """argparse keywords of a field: values stay text (nargs for tuples), coerced later."""
    if hint is bool:
        return {"action": argparse.BooleanOptionalAction}
    if hint == tuple[int, ...]:
        return {"nargs": "+", "metavar": "N"}
    if hint == typing.Optional[float] or hint == float | None:
        return {"metavar": "X|none"}
    return {}


def add_arguments(parser: argparse._ActionsContainer, *, skip: tuple[str, ...] = ()) -> None:
    """One flag per shared field and per registered method setting, with its help and default.

    Flags left out do not appear in the parsed namespace (``SUPPRESS``), so an explicit
    ``--max-std none`` still overrides a base config.
    """
    hints = _hints()
    for f in dataclasses.fields(TrainConfig):
        if f.name in skip or f.name == "settings":
            continue
        help_text = f"{f.metadata['help']} (default: {f.default})"
        if f.name == "method":  # the registry's methods, plugins included, as registered now
            listed = "; ".join(f"{m}: {methods.get(m).description}" for m in methods.names())
            help_text = f"{listed}; or several joined by + (reset+fgsf) (default: {f.default})"
        parser.add_argument(
            "--" + f.name.replace("_", "-"),
            default=argparse.SUPPRESS,
            choices=f.metadata.get("choices"),
            help=help_text.replace("%", "%%"),  # argparse formats help with %
            **_flag_type(hints[f.name]),
        )
    for s in methods.all_options().values():
        owners = ", ".join(methods.owners(s.name))
        parser.add_argument(
            "--" + s.name.replace("_", "-"),
            dest=s.name,
            default=argparse.SUPPRESS,
            choices=s.choices,
            help=f"method {owners}: {s.help} (default: {s.default})".replace("%", "%%"),
            **_flag_type(s.hint),
        )


def given_settings(args: argparse.Namespace) -> dict[str, typing.Any]:
    """The methods' settings given as flags."""
    return {name: getattr(args, name) for name in methods.all_options() if hasattr(args, name)}


def from_arguments(args: argparse.Namespace, base: TrainConfig | None = None) -> TrainConfig:
    """The config from parsed flags: the ones given override ``base`` (or the defaults)."""
    base = base or TrainConfig()
    given = {name: getattr(args, name) for name in field_names() if hasattr(args, name)}
    merged = {**base.to_dict(), **given}
    merged["options"] = {**base.options, **given_settings(args)}
    return TrainConfig(**merged)


def field_names() -> tuple[str, ...]:
    """The settings every run has (a method's own aside)."""
    return tuple(f.name for f in dataclasses.fields(TrainConfig) if f.name != "settings")


def to_flags(cfg: TrainConfig) -> list[str]:
    """The ``fgsf train`` flags that recreate ``cfg`` exactly."""
    flags = []
    settings = cfg.to_dict()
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
