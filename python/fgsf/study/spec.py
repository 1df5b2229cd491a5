"""A study is a grid of training runs: tasks × methods × seeds × settings.

The thesis's five studies (§4.3.1–4.3.5) are built in, beside priming, dose, high-rr and
structure; a custom one is a TOML file with the same axes::

    name = "my-study"
    methods = ["sac", "fgsf"]
    tasks = ["cheetah-run", "walker-walk"]
    seeds = 3                 # or a list: [0, 1, 2]
    steps = 100000
    reference = "sac"         # what fgsf report reads each arm against (or VARIANT/METHOD)
    compare = [["matched/gaussian", "default/sac"]]  # more pairs to test: [ARM, AGAINST]

    [overrides]               # any `fgsf train` setting, for every run
    learning_starts = 2000

    [grid]                    # every combination is its own variant
    lam = [5e-6, 5e-7]

    [[arms]]                  # a variant of its own for some methods, beside the grid
    label = "matched"
    methods = ["gaussian"]
    settings = { noise_match = "fgsf" }
    seeds = [0, 1]            # optional: some of the study's tasks and seeds only

    [claims]                  # a difference over the reference that a claim names, tested
    "default/fgsf/final_return" = 200.0   # VARIANT/METHOD/METRIC (final_return, curve_area)

Runs of one variant live under ``STUDY/runs/VARIANT/TASK/METHOD/seedN`` (the ``fgsf train``
layout below ``runs/VARIANT``); VARIANT is ``default`` without a grid, else ``lam=5e-07`` and
so on. Each run directory is the only record of its run.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import itertools
import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fgsf.rl import layout
from fgsf.rl import methods as registry
from fgsf.rl.config import TrainConfig, field_names

__all__ = ["BUILTIN", "ELEVEN_TASKS", "RUN_AXES", "Arm", "StudyRun", "Study", "load_study"]

# One standard task per domain of the thesis's Table 4.1, as in Nikishin et al. (2022)'s DMC
# set where the domain is there (acrobot, cheetah, finger, fish, hopper, humanoid, pendulum,
# quadruped, reacher, swimmer, walker).
ELEVEN_TASKS = (
    "humanoid-run",
    "quadruped-run",
    "fish-swim",
    "walker-run",
    "cheetah-run",
    "swimmer-swimmer6",
    "hopper-hop",
    "finger-turn_hard",
    "reacher-hard",
    "acrobot-swingup",
    "pendulum-swingup",
)
STRONG_PB_TASKS = ("humanoid-run", "quadruped-run")  # §4.3.2–4.3.4: "the strongest PB"

PRIME_UPDATES = 10_000  # the priming study's: in a pilot, enough to put SAC below random play
PRIMED_SAC = f"prime_updates={PRIME_UPDATES}/sac"  # what a primed study's arms are read against
# The actor head of every study whose runs are committed (results/): fgsf's default until
# 2026-12-18, kept so that those studies resume and rerun as they ran.
COMMITTED_HEAD = {"log_std": "tanh"}
# The priming protocol both priming studies share (beside each one's steps and arms).
PRIMING: dict[str, Any] = {
    **COMMITTED_HEAD,
    "learning_starts": 1000,
    "prime_transitions": 100,
    "eval_every": 1000,
    "eval_episodes": 5,
    "log_every": 250,
    "checkpoint_every": 5000,
}
# The dose study's FGSF λ: a noise std ∝ λ^(1/4) makes the dose per scrub ∝ λ^(1/2), about
# 7e-5 at 5e-9 and 1 at 1 in a pilot on cartpole-balance (the default λ is 5e-7).
DOSE_LAMS = (1.0, 5e-3, 5e-5, 5e-7, 5e-9)
# The second part: FGSF and its matched Gaussian with --scrub-shrink, whose dose per scrub does
# not fall as 1/k (the first part's noise piled up; results/dose/README.md). In the order they
# run: 5e-3 first, the first part's best λ; 1 last, where a scrub replaces the weights whole.
DOSE_SHRINK_LAMS = (5e-3, 5e-7, 1.0)
# Shrink & Perturb (α, p): Ash & Adams's, BBF's and SR-SPR's.
DOSE_SHRINKS = ((0.4, 0.1), (0.5, 0.5), (0.8, 0.2))
DOSE_REDO_TAUS = (0.025, 0.1)


def _sp_arm(alpha: float, perturb: float, every: int, base: dict[str, Any]) -> Arm:
    return Arm(
        f"sp={alpha},{perturb}",
        ("shrink-perturb",),
        {**base, "sp_alpha": alpha, "sp_perturb": perturb, "sp_every": every},
    )


def _redo_arm(tau: float, base: dict[str, Any]) -> Arm:
    return Arm(f"redo_tau={tau}", ("redo",), {**base, "redo_tau": tau})


def _noise_arm(
    lam: float, methods: tuple[str, ...], base: dict[str, Any], shrink: bool = False
) -> Arm:
    """FGSF and/or the Gaussian of its energy at ``lam``, with ``scrub_shrink`` if asked."""
    settings = {**base, "lam": lam, "noise_match": "fgsf"}
    if shrink:
        return Arm(f"lam={lam},shrink", methods, {**settings, "scrub_shrink": True})
    return Arm(f"lam={lam}", methods, settings)


def _dose_arms() -> tuple[Arm, ...]:
    """The dose study's arms, the anchors first (a partial run of the study has them)."""
    primed = {"prime_updates": PRIME_UPDATES}
    return (
        Arm("prime_updates=0", ("sac",), {"prime_updates": 0}),
        Arm("reset", ("reset",), primed),
        # Every 10,000 updates: at the last priming update (as a reset when priming ends),
        # and once more 10,000 updates later.
        *(_sp_arm(a, p, PRIME_UPDATES, primed) for a, p in DOSE_SHRINKS),
        *(_redo_arm(t, primed) for t in DOSE_REDO_TAUS),
        *(_noise_arm(lam, ("fgsf", "gaussian"), primed) for lam in DOSE_LAMS),
        *(_noise_arm(lam, ("fgsf", "gaussian"), primed, True) for lam in DOSE_SHRINK_LAMS),
    )


# The second setting (high-rr): a high replay ratio at a small budget, D'Oro et al. (2023)'s
# and Nikishin et al. (2022)'s other way to the bias. 10 updates per step over 3,000 learning
# steps: 30,000 updates, as many as the dose study's priming and training together, so a run
# costs the same. Each forgetting method at its best dose of the dose study: FGSF, its matched
# Gaussian and ReDo at their cadence throughout; the reset after 14,000 updates (step 2,400),
# S&P then and once more 14,000 updates later (step 3,800), as in the dose study.
HIGH_RR = 10.0
HIGH_RR_TASK = "cartpole-balance"
HIGH_RR_STEPS = 4000
HIGH_RR_ACT = 14_000  # updates before the first reset or shrink


def _high_rr_arms() -> tuple[Arm, ...]:
    """SAC at replay ratio 1 (the learner without the bias's cause), then each forgetting
    method at its best curve area in results/dose, at the high replay ratio of the grid's SAC
    and reset: FGSF with the Gaussian of its energy, and the Gaussian at its own best too."""
    rr = {"replay_ratio": HIGH_RR}
    return (
        Arm("replay_ratio=1", ("sac",), {"replay_ratio": 1.0}),
        _sp_arm(0.4, 0.1, HIGH_RR_ACT, rr),
        _redo_arm(0.025, rr),
        _noise_arm(5e-3, ("fgsf", "gaussian"), rr),
        _noise_arm(5e-5, ("gaussian",), rr),
    )


# The selective study: Fisher-guided Shrink & Perturb against uniform S&P at equal dose, on
# the dose study's protocol; S&P acts as there (at the last priming update, and 10,000 updates
# later). The controls at Ash & Adams's (0.4, 0.1) only.
SELECTIVE_SHRINKS = ((0.4, 0.1), (0.8, 0.2))
# Uniform S&P at the doses of the selective arms more than 20% from their uniform arm's, for
# comparisons at equal dose: a uniform shrink moves the weights by about (1 − α)² of their
# norm per application (plus p²‖θ_fresh‖²/‖θ‖², 0.005 at p = 0.1, 0.019 at p = 0.2), so these
# α give the critic doses the first seeds measured: 0.48 (shuffled) and 0.68 (inverse) at
# (0.4, 0.1), 0.073 (fisher-sp) at (0.8, 0.2).
SELECTIVE_MATCHED = {(0.4, 0.1): ((0.31, 0.1), (0.18, 0.1)), (0.8, 0.2): ((0.77, 0.2),)}


def _fisher_sp_arm(
    alpha: float, perturb: float, base: dict[str, Any], select: str = "fisher"
) -> Arm:
    """The uniform S&P arm of the same (α, p) with each weight's strength chosen by ``select``:
    every other setting is the uniform arm's."""
    uniform = _sp_arm(alpha, perturb, PRIME_UPDATES, base)
    label = "f" + uniform.label + ("" if select == "fisher" else f",{select}")
    return Arm(label, ("fisher-sp",), {**uniform.settings, "sp_select": select})


def _selective_arms() -> tuple[Arm, ...]:
    """33 runs beside the grid's primed SAC, in the order they answer the question: uniform
    and Fisher-selective S&P at (0.4, 0.1) with the controls and uniform S&P at the controls'
    doses, then both at (0.8, 0.2) and uniform S&P at fisher-sp's dose there, then the
    anchors the dose study measured already (unprimed SAC, a reset)."""
    primed = {"prime_updates": PRIME_UPDATES}
    return (
        *(
            arm
            for a, p in SELECTIVE_SHRINKS
            for arm in (
                _sp_arm(a, p, PRIME_UPDATES, primed),
                _fisher_sp_arm(a, p, primed),
                *(
                    _fisher_sp_arm(a, p, primed, select)
                    for select in ("shuffled", "inverse")
                    if (a, p) == SELECTIVE_SHRINKS[0]
                ),
                *(_sp_arm(am, pm, PRIME_UPDATES, primed) for am, pm in SELECTIVE_MATCHED[(a, p)]),
            )
        ),
        Arm("prime_updates=0", ("sac",), {"prime_updates": 0}),
        Arm("reset", ("reset",), primed),
    )


# A variant's runs live under STUDY/runs/VARIANT, in the fgsf train layout (fgsf.rl.layout).
RUNS = "runs"
LOST = "lost"  # where a run's record goes when its checkpoints are gone (runner.clear)
# The run's identity comes from the study's axes, not from overrides.
RUN_AXES = ("task", "method", "seed", "steps", "out")
# Settings that change how a run executes, not what it computes; they may differ on a rerun.
EXECUTION = ("torch_threads", "device")


@dataclass(frozen=True)
class StudyRun:
    """One training run of a study: its variant label and its full configuration."""

    variant: str
    config: TrainConfig

    @property
    def name(self) -> str:
        c = self.config
        return f"{self.variant}/{layout.task_folder(c.task)}/{c.method}/seed{c.seed}"

    @property
    def dir(self) -> Path:
        return self.config.run_dir()


@dataclass(frozen=True)
class Arm:
    """A variant outside the grid: ``methods`` with ``settings`` on top of the overrides, on
    every seed and every task of the study, or those of ``tasks`` and ``seeds`` (e.g. the noise
    study's Gaussian noise matched to FGSF's energy)."""

    label: str
    methods: tuple[str, ...]
    settings: dict[str, Any] = field(default_factory=dict)
    tasks: tuple[str, ...] = ()
    seeds: tuple[int, ...] = ()


@dataclass
class Study:
    """The axes of a grid; :meth:`runs` expands it under a study directory."""

    name: str
    methods: tuple[str, ...]
    tasks: tuple[str, ...]
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    steps: int = 1_000_000
    overrides: dict[str, Any] = field(default_factory=dict)
    grid: dict[str, tuple[Any, ...]] = field(default_factory=dict)
    arms: tuple[Arm, ...] = ()
    description: str = ""
    # Parts run one after the other (fgsf study --part N): part N holds the runs whose name
    # (VARIANT/TASK/METHOD/seedN) matches one of its fnmatch patterns and no earlier part's;
    # the runs no part names come last, as one more part.
    parts: tuple[tuple[str, ...], ...] = ()
    # What fgsf report reads every arm against: a method (of the arm's variant, else of the
    # default one) or one VARIANT/METHOD group; and the differences over it that claims name,
    # by VARIANT/METHOD/METRIC (final_return, curve_area), each tested beside the comparison.
    reference: str = "sac"
    claims: dict[str, float] = field(default_factory=dict)
    # Pairs (VARIANT/METHOD of an arm, VARIANT/METHOD of what it is read against) that fgsf
    # report compares beside the reference and every control against its arm.
    compare: tuple[tuple[str, str], ...] = ()

    def validate(self) -> None:
        """Raises ``ValueError`` naming every bad axis (values are checked per run later)."""
        known = {
            *field_names(),
            *registry.all_options(),
        }
        problems = []
        if not self.methods or not all(map(_is_method, self.methods)):
            problems.append(
                f"methods must be among the registered methods "
                f"({', '.join(registry.names())}) or compositions of them, "
                f"got {list(self.methods)}"
            )
        if not self.tasks:
            problems.append("tasks must name at least one task")
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            problems.append(f"seeds must be distinct and at least one, got {list(self.seeds)}")
        for arm in self.arms:
            if not arm.methods or not all(map(_is_method, arm.methods)):
                problems.append(
                    f"arm {arm.label!r}: methods must be among the registered "
                    f"methods ({', '.join(registry.names())}), got {list(arm.methods)}"
                )
        for arm in self.arms:
            for axis in ("tasks", "seeds"):
                foreign = set(getattr(arm, axis)) - set(getattr(self, axis))
                if foreign:
                    problems.append(
                        f"arm {arm.label!r}: {axis} {sorted(foreign)} are not the study's"
                    )
        labels = [a.label for a in self.arms]
        if len(set(labels)) != len(labels) or set(labels) & {v for v, _ in self.variants()}:
            problems.append(f"arm labels must be distinct and differ from the grid's, got {labels}")
        arm_settings = [(f"arm {a.label!r}", a.settings) for a in self.arms]
        for where, keys in (("overrides", self.overrides), ("grid", self.grid), *arm_settings):
            for k in keys:
                if k not in known:
                    problems.append(f"{where}: {k!r} is not a fgsf train setting")
                elif k in RUN_AXES:
                    axis = {"out": "directory (--out)", "steps": "steps"}.get(k, k + "s")
                    problems.append(f"{where}: {k!r} is a study axis; set the study's {axis}")
        for k, values in self.grid.items():
            if not values:
                problems.append(f"grid: {k!r} has no values")
        if set(self.overrides) & set(self.grid):
            problems.append(
                f"{sorted(set(self.overrides) & set(self.grid))} both overridden and in the grid"
            )
        if problems:
            raise ValueError(f"study {self.name!r}:\n  " + "\n  ".join(problems))

    def variants(self) -> list[tuple[str, dict[str, Any]]]:
        """``(label, settings)`` for every combination of the grid, in grid order."""
        if not self.grid:
            return [("default", {})]
        keys = list(self.grid)
        combos = itertools.product(*(self.grid[k] for k in keys))
        return [
            (",".join(f"{k}={_label(v)}" for k, v in zip(keys, values)), dict(zip(keys, values)))
            for values in combos
        ]

    def runs(self, root: Path) -> list[StudyRun]:
        """Every run, variant-major then task, method, seed; each config validated."""
        self.validate()
        runs, problems = [], []
        variants = [
            (label, settings, self.methods, self.tasks, self.seeds)
            for label, settings in self.variants()
        ]
        variants += [
            (a.label, a.settings, a.methods, a.tasks or self.tasks, a.seeds or self.seeds)
            for a in self.arms
        ]
        for label, settings, methods, tasks, seeds in variants:
            for task, method, seed in itertools.product(tasks, methods, seeds):
                values = {
                    **self.overrides,
                    **settings,
                    "task": task,
                    "method": method,
                    "seed": seed,
                    "steps": self.steps,
                    "out": str(root / RUNS / label),
                }
                cfg = _config(values)
                try:
                    cfg.validate()
                except ValueError as e:
                    problems.append(f"{label}/{task}/{method}/seed{seed}: {e}")
                    continue
                runs.append(StudyRun(label, cfg))
        if problems:
            raise ValueError(f"study {self.name!r} has invalid runs:\n" + "\n".join(problems))
        return runs

    def part_of(self, run: StudyRun) -> int:
        """The part (1, 2, …) ``run`` belongs to; 1 in a study without parts."""
        for number, patterns in enumerate(self.parts, 1):
            if any(fnmatch.fnmatchcase(run.name, p) for p in patterns):
                return number
        return len(self.parts) + 1

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2)


def _is_method(name: str) -> bool:
    try:
        registry.parts(name)
    except ValueError:
        return False
    return True


def _label(value: object) -> str:
    if isinstance(value, (list, tuple)):
        return "x".join(map(str, value))
    return "none" if value is None else str(value)


def _config(values: dict[str, Any]) -> TrainConfig:
    """A run's config from the study's values: shared fields and methods' settings by name,
    each coerced to its type; settings of methods other than the run's are left out."""
    return TrainConfig(**values)


def identity(cfg: TrainConfig) -> dict[str, Any]:
    """What must match for an existing run directory to be this run (steps may grow)."""
    d = cfg.to_dict()
    for k in (*EXECUTION, "steps", "out"):
        d.pop(k)
    d["hidden"] = list(d["hidden"])
    return d


UNPRIMED_SAC = "prime_updates=0/sac"  # what undoing priming is measured up to


def _primed_study(
    name: str, arms: tuple[Arm, ...], description: str, compare: tuple[tuple[str, str], ...]
) -> Study:
    """A study on the dose study's protocol: primed SAC on cartpole-balance as the grid, the
    priming protocol, 15,000 steps, 3 seeds, and ``arms`` beside it."""
    return Study(
        name,
        ("sac",),
        ("cartpole-balance",),
        seeds=(0, 1, 2),
        steps=15_000,
        grid={"prime_updates": (PRIME_UPDATES,)},
        reference=PRIMED_SAC,
        overrides=PRIMING,
        arms=arms,
        description=description,
        compare=compare,
    )


# The thesis on its own tasks (§5), at the scale two cores allow: 10^5 steps, a reset every
# 2×10^4 (the thesis's 2×10^5 of 10^6: five segments), 3 seeds, the thesis's settings otherwise
# (λ 5e-7, a scrub every 10 updates on both networks, replay ratio 1). An evaluation every
# 5,000 steps on 10 episodes: 20 points for the curve area and the steps to 90% of the final
# return. The pilot (thesis-pilot) chooses the quadruped task; cheetah-run is the thesis's
# Walker-or-Cheetah task that has a number (830 ± 20, §5.1.1).
THESIS_STEPS = 100_000
THESIS_PROTOCOL = {"reset_every": 20_000, "eval_every": 5000, "eval_episodes": 10,
                   "checkpoint_every": 10_000, **COMMITTED_HEAD}  # fmt: skip
THESIS_PILOT_TASKS = ("quadruped-walk", "quadruped-run")
THESIS_QUADRUPED = "quadruped-walk"  # by the pilot's rule: results/thesis/README.md
THESIS_TASKS = (THESIS_QUADRUPED, "cheetah-run")


def _thesis_arms() -> tuple[Arm, ...]:
    """The controls beside the grid's SAC, reset and FGSF: isotropic noise of FGSF's energy on
    both tasks; on cheetah-run, SAC with Stable-Baselines3's log σ head (part 5 found it the
    cause of SB3's SAC's lead there; every other arm has the tanh head); on the quadruped
    only, the thesis's own Gaussian N(0, 0.001 μ) (§5.4), FGSF on the critic only (§5.2), at
    λ 5e-6 and 5e-8 (§5.3.1), and with the thesis's absolute law."""
    q = (THESIS_QUADRUPED,)
    return (
        Arm("noise_match=fgsf", ("gaussian",), {"noise_match": "fgsf"}),
        Arm("log_std=clip", ("sac",), {"log_std": "clip"}, tasks=(THESIS_TASKS[1],)),
        Arm("thesis-noise", ("gaussian",), tasks=q),
        Arm("scrub=critic", ("fgsf",), {"scrub": "critic"}, tasks=q),
        Arm("law=absolute", ("fgsf",), {"law": "absolute"}, tasks=q),
        *(Arm(f"lam={lam}", ("fgsf",), {"lam": lam}, tasks=q) for lam in (5e-6, 5e-8)),
    )


def _thesis_parts() -> tuple[tuple[str, ...], ...]:
    """Parts of about 150 minutes on two workers of an AMD EPYC (6 runs), in the issue's
    order: SAC on the quadruped (SB3's runs beside it), §5.1.1 with the matched control on
    both tasks, then the rest of §5 on the quadruped; the λ arms are the last part. Part 5
    (3 runs) was put in after part 4 ran: SB3's log σ head, the check of SB3's lead on
    cheetah-run, read before the parts after it."""
    q, c = THESIS_TASKS
    return (
        (f"default/{q}/sac/*",),
        (f"default/{q}/reset/*", f"default/{q}/fgsf/*"),
        (f"noise_match=fgsf/{q}/*", f"default/{c}/sac/*"),
        (f"default/{c}/reset/*", f"default/{c}/fgsf/*"),
        (f"log_std=clip/{c}/*",),
        (f"noise_match=fgsf/{c}/*", f"thesis-noise/{q}/*"),
        (f"scrub=critic/{q}/*", f"law=absolute/{q}/*"),
    )


# The headline at its own scale (issue 39). thesis-clip: cheetah-run at the thesis study's
# protocol on the default SAC (SB3's clip head, which learns it as SB3's does), 5 seeds; its
# SAC seeds 0-2 are the thesis study's log_std=clip runs, copied (SAC's streams are the same
# in fgsf 0.1.0 and 0.2.0, tested). thesis-1m: quadruped-walk at the thesis's 10^6 steps with
# its protocol exactly (a reset every 2×10^5, an evaluation of 10 episodes every 10^4), a
# checkpoint every 2.5×10^4 steps (at most about 10 minutes of a run on an AMD EPYC, under 3%
# of one on the Intel Xeon: benches/bench_checkpoint.py), in parts
# of two runs side by side: SAC and FGSF seed by seed, then the resets with FGSF on the critic
# only, seed 0, in the spare worker; then FGSF with --scrub-shrink, seeds 0-2 (added after
# part 1 started, before any of its runs: the thesis's FGSF keeps every scrub's noise, its
# excess ‖θ‖² over SAC's 0.75-1.14 of the energy it injected in all 12 runs of results/thesis
# and thesis-clip, and shrink makes each scrub replace weight energy instead).
# results/thesis-1m/README.md says what each part decides.
CLIP_HEAD = {"log_std": "clip"}
THESIS_CLIP_TASK = THESIS_TASKS[1]
THESIS_1M_STEPS = 1_000_000
THESIS_1M_PROTOCOL = {**CLIP_HEAD, "reset_every": 200_000, "eval_every": 10_000,
                      "eval_episodes": 10, "checkpoint_every": 25_000}  # fmt: skip


SHRINK_ARM = "scrub_shrink=true"


def _thesis_1m_parts() -> tuple[tuple[str, ...], ...]:
    q = THESIS_QUADRUPED
    seeds = tuple((f"default/{q}/sac/seed{s}", f"default/{q}/fgsf/seed{s}") for s in range(3))
    return (*seeds, (f"default/{q}/reset/*", f"scrub=critic/{q}/*"), (f"{SHRINK_ARM}/{q}/*",))


BUILTIN: dict[str, Study] = {
    "baseline": Study(
        "baseline",
        ("sac", "reset", "fgsf"),
        ELEVEN_TASKS,
        description="§4.3.1: SAC, periodic resets and FGSF on the eleven domains",
    ),
    "components": Study(
        "components",
        ("fgsf",),
        STRONG_PB_TASKS,
        grid={"scrub": ("critic", "both")},
        description="§4.3.2: FGSF on the critic only vs on actor and critic",
    ),
    "lambda": Study(
        "lambda",
        ("fgsf",),
        STRONG_PB_TASKS,
        grid={"lam": (5e-6, 5e-7, 5e-8, 5e-9)},
        description="§4.3.3: sensitivity to the scrubbing coefficient λ",
    ),
    "replay-ratio": Study(
        "replay-ratio",
        ("sac", "reset", "fgsf"),
        STRONG_PB_TASKS,
        grid={"replay_ratio": (2.0, 4.0)},
        description="§4.3.4: the methods at replay ratios 2 and 4 (the target "
        "network is updated once per environment step, i.e. every RR updates)",
    ),
    "noise": Study(
        "noise",
        ("sac", "fgsf", "gaussian"),
        ELEVEN_TASKS,
        arms=(Arm("noise_match=fgsf", ("gaussian",), {"noise_match": "fgsf"}),),
        description="§4.3.5: Fisher-shaped vs isotropic Gaussian noise (the thesis's "
        "N(0, 0.001 μ), and noise of FGSF's energy at every scrub), against SAC",
    ),
    "priming": Study(
        "priming",
        ("sac", "reset", "fgsf"),
        ("cartpole-balance",),
        seeds=(0, 1, 2),
        steps=20_000,
        grid={"prime_updates": (PRIME_UPDATES,)},
        overrides=PRIMING,
        reference=PRIMED_SAC,
        arms=(
            Arm("prime_updates=0", ("sac",), {"prime_updates": 0}),
            Arm(
                f"prime_updates={PRIME_UPDATES},noise_match=fgsf",
                ("gaussian",),
                {"prime_updates": PRIME_UPDATES, "noise_match": "fgsf"},
            ),
        ),
        description="the primacy bias made to show (Nikishin et al. 2022's heavy "
        f"priming, scaled down): {PRIME_UPDATES} updates on the first 100 transitions "
        "right after learning starts, then SAC, a reset, FGSF and FGSF-matched "
        "Gaussian noise, against unprimed SAC; sized for two cores",
        compare=tuple(
            (f"prime_updates={PRIME_UPDATES}/{m}", UNPRIMED_SAC) for m in ("reset", "fgsf")
        ),
    ),
    "dose": _primed_study(
        "dose",
        _dose_arms(),
        "FGSF against the field's forgetting methods on primed agents, dose by "
        "dose (the priming study's protocol, 15,000 steps): FGSF at five λ, each with "
        "isotropic noise of its energy, and both with --scrub-shrink at three; Shrink & "
        "Perturb at three (α, p); ReDo at τ 0.025 and 0.1; a reset; primed and unprimed SAC; "
        "in two parts (the shrink arms second)",
        (
            ("reset/reset", UNPRIMED_SAC),
            ("sp=0.4,0.1/shrink-perturb", UNPRIMED_SAC),
            ("reset/reset", "sp=0.4,0.1/shrink-perturb"),
        ),
    ),
    "selective": _primed_study(
        "selective",
        _selective_arms(),
        "Fisher-guided Shrink & Perturb (fisher-sp) against uniform S&P at "
        "(0.4, 0.1) and (0.8, 0.2) on primed agents (the dose study's protocol), with the "
        "inverse and shuffled selections as controls; primed and unprimed SAC and a reset "
        "as anchors",
        # Each Fisher selection against uniform S&P of its dose (the shuffled's and the
        # inverse's matched to theirs), as the study was designed to read them.
        (
            ("fsp=0.4,0.1/fisher-sp", "sp=0.4,0.1/shrink-perturb"),
            ("fsp=0.8,0.2/fisher-sp", "sp=0.77,0.2/shrink-perturb"),
            ("fsp=0.4,0.1,shuffled/fisher-sp", "sp=0.31,0.1/shrink-perturb"),
            ("fsp=0.4,0.1,inverse/fisher-sp", "sp=0.18,0.1/shrink-perturb"),
        ),
    ),
    "thesis-pilot": Study(
        "thesis-pilot",
        ("sac",),
        THESIS_PILOT_TASKS,
        seeds=(0,),
        steps=THESIS_STEPS,
        overrides=THESIS_PROTOCOL,
        description="the thesis study's pilot: SAC on quadruped-walk and quadruped-run at "
        "its protocol, one seed each, to choose the quadruped task in which SAC learns "
        "visibly within 10^5 steps",
    ),
    "thesis": Study(
        "thesis",
        ("sac", "reset", "fgsf"),
        THESIS_TASKS,
        seeds=(0, 1, 2),
        steps=THESIS_STEPS,
        overrides=THESIS_PROTOCOL,
        arms=_thesis_arms(),
        parts=_thesis_parts(),
        description="§5 on the thesis's own tasks at 10^5 steps (a reset every 2×10^4): "
        "SAC, reset and FGSF with the energy-matched Gaussian on a quadruped task and "
        "cheetah-run; SAC with SB3's log σ head on cheetah-run; on the quadruped the thesis's "
        "Gaussian, FGSF on the critic only, at λ 5e-6 and 5e-8 and with the absolute law; "
        "in eight parts",
    ),
    "thesis-clip": Study(
        "thesis-clip",
        ("sac", "fgsf"),
        (THESIS_CLIP_TASK,),
        steps=THESIS_STEPS,
        overrides={**THESIS_PROTOCOL, **CLIP_HEAD},
        arms=(Arm("noise_match=fgsf", ("gaussian",), {"noise_match": "fgsf"}),),
        description="§5.1.1 and §5.4 on cheetah-run at the thesis study's protocol (10^5 "
        "steps) on the default SAC (SB3's log σ head): SAC, FGSF and isotropic noise of FGSF's "
        "energy, 5 seeds; SAC's seeds 0-2 are the thesis study's log_std=clip runs",
    ),
    "thesis-1m": Study(
        "thesis-1m",
        ("sac", "fgsf", "reset"),
        (THESIS_QUADRUPED,),
        seeds=(0, 1, 2),
        steps=THESIS_1M_STEPS,
        overrides=THESIS_1M_PROTOCOL,
        arms=(
            Arm("scrub=critic", ("fgsf",), {"scrub": "critic"}, seeds=(0,)),
            Arm(SHRINK_ARM, ("fgsf",), {"scrub_shrink": True}),
        ),
        parts=_thesis_1m_parts(),
        # §5.1.1: FGSF 850 ± 30, reset 780 ± 35, SAC 650 ± 25
        claims={"default/fgsf/final_return": 200.0, "default/reset/final_return": 130.0},
        description="§5.1 at the thesis's scale: SAC, FGSF and a reset every 2×10^5 steps "
        "on quadruped-walk for 10^6 steps, 3 seeds, the default SAC; FGSF on the critic only "
        "(seed 0) fills the fourth part's spare worker; FGSF with --scrub-shrink, 3 seeds, "
        "in a fifth; in five parts",
    ),
    "high-rr": Study(
        "high-rr",
        ("sac", "reset"),
        (HIGH_RR_TASK,),
        seeds=(0, 1, 2),
        steps=HIGH_RR_STEPS,
        grid={"replay_ratio": (HIGH_RR,)},
        overrides={
            **COMMITTED_HEAD,
            "learning_starts": PRIMING["learning_starts"],
            "eval_every": 500,
            "eval_episodes": PRIMING["eval_episodes"],
            "log_every": PRIMING["log_every"],
            "checkpoint_every": 1000,
            "reset_every": PRIMING["learning_starts"] + HIGH_RR_ACT // round(HIGH_RR),
        },
        arms=_high_rr_arms(),
        reference=f"replay_ratio={HIGH_RR}/sac",  # every arm runs at the high replay ratio
        description="the dose study's methods at their best doses in a second setting: "
        f"replay ratio {HIGH_RR:g} over {HIGH_RR_STEPS:,} steps, no priming; SAC at replay "
        "ratio 1 as the learner without the cause of the bias",
    ),
    "structure": Study(
        "structure",
        ("fgsf",),
        STRONG_PB_TASKS,
        grid={"fisher_structure": ("diag", "kfac"), "lam_schedule": ("constant", "adaptive")},
        description="beyond the thesis: diagonal vs Kronecker-factored Fisher, "
        "constant vs trace-adaptive λ",
    ),
}


def load_study(name_or_path: str) -> Study:
    """A built-in study by name, or a custom one from a TOML file."""
    if name_or_path in BUILTIN:
        return dataclasses.replace(BUILTIN[name_or_path])
    path = Path(name_or_path)
    if not path.is_file():
        raise ValueError(
            f"{name_or_path!r} is neither a built-in study ({', '.join(BUILTIN)}) nor a TOML file"
        )
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{path}: not valid TOML: {e}") from None
    allowed = {
        "name",
        "methods",
        "tasks",
        "seeds",
        "steps",
        "overrides",
        "grid",
        "arms",
        "description",
        "parts",
        "reference",
        "claims",
        "compare",
    }
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise ValueError(f"{path}: unknown keys {unknown}; a study has {sorted(allowed)}")
    missing = sorted({"methods", "tasks"} - set(data))
    if missing:
        raise ValueError(f"{path}: missing {missing}")
    seeds = data.get("seeds", 5)
    grid = data.get("grid", {})
    if not isinstance(grid, dict) or not all(isinstance(v, list) for v in grid.values()):
        raise ValueError(f"{path}: [grid] maps each setting to a list of values")
    arms = data.get("arms", [])
    if not isinstance(arms, list) or not all(
        isinstance(a, dict)
        and {"label", "methods"} <= set(a)
        and set(a) <= {"label", "methods", "settings", "tasks", "seeds"}
        for a in arms
    ):
        raise ValueError(
            f"{path}: each [[arms]] has a label, methods and optional settings, tasks and seeds"
        )
    parts = data.get("parts", [])
    if not isinstance(parts, list) or not all(
        isinstance(p, list) and all(isinstance(x, str) for x in p) for p in parts
    ):
        raise ValueError(f"{path}: parts is a list of lists of run-name patterns")
    return Study(
        name=str(data.get("name", path.stem)),
        methods=tuple(data["methods"]),
        tasks=tuple(data["tasks"]),
        seeds=tuple(range(seeds)) if isinstance(seeds, int) else tuple(seeds),
        steps=int(data.get("steps", 1_000_000)),
        overrides=dict(data.get("overrides", {})),
        grid={k: tuple(v) for k, v in grid.items()},
        arms=tuple(
            Arm(
                str(a["label"]),
                tuple(a["methods"]),
                dict(a.get("settings", {})),
                tuple(a.get("tasks", ())),
                tuple(a.get("seeds", ())),
            )
            for a in arms
        ),
        description=str(data.get("description", "")),
        parts=tuple(tuple(p) for p in parts),
        reference=str(data.get("reference", "sac")),
        claims={str(k): float(v) for k, v in data.get("claims", {}).items()},
        compare=tuple((str(a), str(b)) for a, b in _pairs(data.get("compare", []), path)),
    )


def _pairs(value: Any, path: Path) -> list[list[Any]]:
    if not isinstance(value, list) or not all(
        isinstance(p, list) and len(p) == 2 and all(isinstance(x, str) and x for x in p)
        for p in value
    ):
        raise ValueError(f"{path}: compare is a list of [ARM, AGAINST] pairs of VARIANT/METHOD")
    return value
