"""Study specifications: the built-in grids, TOML files, and what is refused."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import time
from pathlib import Path

import pytest

from conftest import TINY
from fgsf.rl.config import TrainConfig
from fgsf.study.estimate import busy, estimate, makespan
from fgsf.study.runner import inspect, usable_cpus
from fgsf.study.spec import (
    BUILTIN,
    ELEVEN_TASKS,
    RUN_AXES,
    Arm,
    Study,
    identity,
    load_study,
)

SETTINGS = {k: v for k, v in TINY.items() if k not in RUN_AXES}


def test_the_dose_study_primes_every_arm_but_one_and_sets_each_methods_knob(
    tmp_path: Path,
) -> None:
    runs = BUILTIN["dose"].runs(tmp_path)
    unprimed = {r.name for r in runs if r.config.prime_updates == 0}
    assert unprimed == {f"prime_updates=0/cartpole-balance/sac/seed{s}" for s in range(3)}
    knobs = {
        (r.config.method, r.variant): {
            "shrink-perturb": lambda c: (
                c.options["sp_alpha"],
                c.options["sp_perturb"],
                c.options["sp_every"],
            ),
            "redo": lambda c: c.options["redo_tau"],
            "fgsf": lambda c: c.options["lam"],
            "gaussian": lambda c: (c.options["lam"], c.options["noise_match"]),
        }.get(r.config.method, lambda c: None)(r.config)
        for r in runs
    }
    assert knobs[("shrink-perturb", "sp=0.4,0.1")] == (0.4, 0.1, 10_000)
    assert knobs[("shrink-perturb", "sp=0.5,0.5")] == (0.5, 0.5, 10_000)
    assert knobs[("redo", "redo_tau=0.025")] == 0.025
    assert knobs[("gaussian", "lam=5e-07")] == (5e-7, "fgsf")
    plain = sorted(v for (m, arm), v in knobs.items() if m == "fgsf" and "shrink" not in arm)
    assert plain == [5e-9, 5e-7, 5e-5, 5e-3, 1.0]
    shrinking = {
        (r.config.method, r.config.options["lam"])
        for r in runs
        if r.config.options.get("scrub_shrink")
    }
    assert shrinking == {(m, lam) for m in ("fgsf", "gaussian") for lam in (5e-7, 5e-3, 1.0)}


def test_the_high_rr_study_runs_every_method_at_the_high_replay_ratio_but_its_reference(
    tmp_path: Path,
) -> None:
    runs = {(r.variant, r.config.method): r.config for r in BUILTIN["high-rr"].runs(tmp_path)}
    assert {(v, c.replay_ratio) for (v, _), c in runs.items() if c.replay_ratio != 10.0} == {
        ("replay_ratio=1", 1.0)
    }
    assert {c.prime_updates for c in runs.values()} == {0}
    # The reset and the first shrink act at the same update: 14,000 after learning starts.
    reset, sp = runs[("replay_ratio=10.0", "reset")], runs[("sp=0.4,0.1", "shrink-perturb")]
    assert (
        (reset.options["reset_every"] - reset.learning_starts) * reset.replay_ratio
        == sp.options["sp_every"]
        == 14_000
    )
    # Each method at a dose of the dose study, under the dose study's label for it.
    dose = {(r.variant, r.config.method) for r in BUILTIN["dose"].runs(tmp_path)}
    knobs = {k for k in runs if k[0] not in ("replay_ratio=1", "replay_ratio=10.0")}
    assert knobs <= dose and {m for _, m in knobs} == {"shrink-perturb", "redo", "fgsf", "gaussian"}
    fgsf, gaussian = runs[("lam=0.005", "fgsf")], runs[("lam=0.005", "gaussian")]
    assert (
        fgsf.options["lam"] == gaussian.options["lam"] and gaussian.options["noise_match"] == "fgsf"
    )


def test_the_selective_study_pairs_each_fisher_arm_with_uniform_sp(tmp_path: Path) -> None:
    runs = {(r.variant, r.config.method): r.config for r in BUILTIN["selective"].runs(tmp_path)}
    for a, p in ((0.4, 0.1), (0.8, 0.2)):
        uniform, fisher = (
            runs[(f"sp={a},{p}", "shrink-perturb")],
            runs[(f"fsp={a},{p}", "fisher-sp")],
        )
        for cfg in (uniform, fisher):
            assert (
                cfg.options["sp_alpha"],
                cfg.options["sp_perturb"],
                cfg.options["sp_every"],
            ) == (a, p, 10_000)
            assert cfg.prime_updates == 10_000 and cfg.steps == 15_000
        assert fisher.options["sp_select"] == "fisher" and fisher.options["sp_power"] == -0.25
    for select in ("inverse", "shuffled"):
        assert runs[(f"fsp=0.4,0.1,{select}", "fisher-sp")].options["sp_select"] == select
    for a, p in ((0.31, 0.1), (0.18, 0.1), (0.77, 0.2)):  # uniform S&P at the selective doses
        assert runs[(f"sp={a},{p}", "shrink-perturb")].options["sp_every"] == 10_000
    assert runs[("prime_updates=0", "sac")].prime_updates == 0


def test_the_thesis_study_keeps_the_thesis_settings_scaled_to_its_horizon(tmp_path: Path) -> None:
    study = BUILTIN["thesis"]
    runs = study.runs(tmp_path)
    for r in runs:
        c = r.config
        assert (c.steps, c.replay_ratio, c.eval_every, c.eval_episodes) == (100_000, 1.0, 5000, 10)
        if c.method == "reset":  # five segments, as 2×10^5 of the thesis's 10^6
            assert c.steps // c.options["reset_every"] == 5
        if c.method == "fgsf" and r.variant == "default":
            assert (c.options["lam"], c.options["scrub_every"], c.options["scrub"]) == (
                5e-7,
                10,
                "both",
            )
    variants = {(r.variant, r.config.method, r.config.task) for r in runs}
    q = study.tasks[0]
    thesis_noise = next(r.config for r in runs if r.variant == "thesis-noise")
    assert (thesis_noise.options["noise_std"], thesis_noise.options["noise_match"]) == (
        None,
        "none",
    )  # N(0, 0.001 μ)
    assert {v for v, _, t in variants if t != q} == {"default", "noise_match=fgsf", "log_std=clip"}
    clip = [r.config for r in runs if r.variant == "log_std=clip"]
    assert {(c.method, c.log_std) for c in clip} == {("sac", "clip")}
    parts = [[r for r in runs if study.part_of(r) == n] for n in range(1, len(study.parts) + 2)]
    assert [len(p) for p in parts] == [3, 6, 6, 6, 3, 6, 6, 6]
    assert {(r.config.method, r.config.task) for r in parts[0]} == {("sac", q)}
    # The pilot's run of the chosen task is the study's SAC seed 0: copied in, it counts as done.
    pilot = {r.config.task: r for r in BUILTIN["thesis-pilot"].runs(tmp_path)}
    assert identity(pilot[q].config) == identity(parts[0][0].config)


def test_the_headline_studies_keep_the_thesis_protocol_at_its_own_scale(tmp_path: Path) -> None:
    """thesis-1m: the thesis's 10^6 steps, in parts of two runs, the critic-only arm on seed 0
    alone; thesis-clip: the thesis study's cheetah-run protocol on the clip head, whose SAC
    seeds 0-2 are that study's log_std=clip runs (the same configuration, so they count as
    done when copied in)."""
    study = BUILTIN["thesis-1m"]
    runs = study.runs(tmp_path)
    for r in runs:
        c = r.config
        assert (c.steps, c.buffer_size, c.batch_size, c.learning_starts) == (
            10**6,
            10**6,
            256,
            5000,
        )
        assert (c.eval_every, c.eval_episodes, c.log_std) == (10**4, 10, "clip")
        if c.method == "reset":  # the thesis's: five segments
            assert c.options["reset_every"] == 2 * 10**5
    parts = [sorted(r.name for r in runs if study.part_of(r) == n) for n in range(1, 7)]
    assert [len(p) for p in parts] == [2, 2, 2, 4, 3, 0]
    assert parts[0] == ["default/quadruped-walk/fgsf/seed0", "default/quadruped-walk/sac/seed0"]
    assert [r.config.seed for r in runs if r.variant == "scrub=critic"] == [0]
    shrink = [r.config for r in runs if study.part_of(r) == 5]
    assert {(c.method, c.options["scrub_shrink"], c.seed) for c in shrink} == {
        ("fgsf", True, s) for s in (0, 1, 2)
    }
    assert not any(r.config.options.get("scrub_shrink") for r in runs if study.part_of(r) < 5)
    clip = BUILTIN["thesis-clip"].runs(tmp_path)
    assert {(r.config.method, r.config.log_std) for r in clip} == {
        ("sac", "clip"),
        ("fgsf", "clip"),
        ("gaussian", "clip"),
    }
    assert len(clip) == 15
    thesis = {
        r.config.seed: r.config
        for r in BUILTIN["thesis"].runs(tmp_path)
        if r.variant == "log_std=clip"
    }
    for r in clip:
        if r.config.method == "sac" and r.config.seed < 3:
            assert identity(r.config) == identity(thesis[r.config.seed])


def test_an_arm_outside_the_studys_seeds_is_refused() -> None:
    study = Study(
        "s", ("sac",), ("cartpole-balance",), seeds=(0, 1), arms=(Arm("a", ("sac",), seeds=(2,)),)
    )
    with pytest.raises(ValueError, match=r"arm 'a': seeds \[2\] are not the study's"):
        study.validate()


def test_builtin_studies_expand_to_the_thesis_grids(tmp_path: Path) -> None:
    sizes = {name: len(study.runs(tmp_path)) for name, study in BUILTIN.items()}
    # 11 tasks × 3 methods × 5 seeds; 2 tasks × 2 targets × 5; 2 × 4 λ × 5; 2 × 2 RR × 3 × 5;
    # 11 × (3 methods + the matched Gaussian) × 5
    assert sizes == {
        "baseline": 165,
        "components": 20,
        "lambda": 40,
        "replay-ratio": 60,
        "noise": 220,
        "structure": 40,  # 2 tasks × 2 structures × 2 schedules × 5
        "priming": 15,  # (3 primed methods + unprimed SAC + matched Gaussian) × 3 seeds
        "dose": 72,  # ((5 + 3 shrinking) λ × fgsf and its Gaussian + 3 S&P + 2 ReDo + 3) × 3
        "high-rr": 24,  # (SAC at RR 10 and 1, reset, S&P, ReDo, FGSF, 2 matched Gaussians) × 3
        # (2 SAC, reset, 2 × (S&P, fisher-sp), inverse, shuffled, 3 dose-matched S&P) × 3
        "selective": 36,
        "thesis-pilot": 2,  # SAC on quadruped-walk and quadruped-run, one seed
        # (2 tasks × (SAC, reset, FGSF, matched Gaussian) + 5 quadruped arms + SB3's log σ
        # head on cheetah-run) × 3 seeds
        "thesis": 42,
        "thesis-clip": 15,  # (SAC, FGSF, matched Gaussian) × 5 seeds on cheetah-run
        "thesis-1m": 13,  # (SAC, FGSF, reset, FGSF with shrink) × 3 seeds + critic only, seed 0
    }
    assert len(set(ELEVEN_TASKS)) == 11 and len({t.split("-")[0] for t in ELEVEN_TASKS}) == 11
    lam = BUILTIN["lambda"].runs(tmp_path)
    assert sorted({r.config.options["lam"] for r in lam}) == [5e-9, 5e-8, 5e-7, 5e-6]
    assert {r.variant for r in lam} == {"lam=5e-06", "lam=5e-07", "lam=5e-08", "lam=5e-09"}
    first = lam[0]
    assert first.dir == tmp_path / "runs" / first.variant / first.config.task / "fgsf" / "seed0"
    rr = BUILTIN["replay-ratio"].runs(tmp_path)
    assert {r.config.replay_ratio for r in rr} == {2.0, 4.0}
    structure = BUILTIN["structure"].runs(tmp_path)
    assert {
        (r.config.options["fisher_structure"], r.config.options["lam_schedule"]) for r in structure
    } == {
        ("diag", "constant"),
        ("diag", "adaptive"),
        ("kfac", "constant"),
        ("kfac", "adaptive"),
    }
    assert "fisher_structure=kfac,lam_schedule=adaptive" in {r.variant for r in structure}
    noise = BUILTIN["noise"].runs(tmp_path)
    matched = [r for r in noise if r.config.options.get("noise_match") == "fgsf"]
    assert {r.config.method for r in matched} == {"gaussian"} and len(matched) == 55
    assert (
        matched[0].dir
        == tmp_path / "runs" / "noise_match=fgsf" / matched[0].config.task / "gaussian" / "seed0"
    )
    assert {r.config.method for r in noise if r.variant == "default"} == {"sac", "fgsf", "gaussian"}
    priming = {(r.variant, r.config.method): r.config for r in BUILTIN["priming"].runs(tmp_path)}
    assert priming[("prime_updates=0", "sac")].prime_updates == 0
    for method in ("sac", "reset", "fgsf"):
        assert priming[("prime_updates=10000", method)].prime_updates == 10_000
    matched_primed = priming[("prime_updates=10000,noise_match=fgsf", "gaussian")]
    assert (matched_primed.prime_updates, matched_primed.options["noise_match"]) == (10_000, "fgsf")
    assert {c.prime_transitions for c in priming.values()} == {100}


def test_toml_study_with_a_grid(tmp_path: Path) -> None:
    path = tmp_path / "s.toml"
    path.write_text(
        'methods = ["fgsf"]\ntasks = ["cartpole-balance"]\nseeds = [3, 7]\nsteps = 500\n'
        "[overrides]\nhidden = [16, 16]\nmax_std = 0.01\n[grid]\nlam = [1e-6, 1e-7]\n"
        'scrub = ["critic", "both"]\n'
    )
    study = load_study(str(path))
    runs = study.runs(tmp_path / "out")
    assert study.name == "s" and len(runs) == 2 * 2 * 2
    assert {r.config.seed for r in runs} == {3, 7}
    assert {r.config.hidden for r in runs} == {(16, 16)} and {
        r.config.options["max_std"] for r in runs
    } == {0.01}
    assert "lam=1e-06,scrub=critic" in {r.variant for r in runs}


@pytest.mark.parametrize(
    "text, message",
    [
        (
            'methods = ["fgsf"]\ntasks = ["cartpole-balance"]\ncolour = 1\n',
            "unknown keys ['colour']",
        ),
        ('tasks = ["cartpole-balance"]\n', "missing ['methods']"),
        ('methods = ["fgsf"\n', "not valid TOML"),
        ('methods = ["dqn"]\ntasks = ["cartpole-balance"]\n', "methods must be among"),
        (
            'methods = ["sac"]\ntasks = ["cartpole-balance"]\n[overrides]\nlearning_rate = 1\n',
            "'learning_rate' is not a fgsf train setting",
        ),
        (
            'methods = ["sac"]\ntasks = ["cartpole-balance"]\n[overrides]\nseed = 1\n',
            "'seed' is a study axis",
        ),
        (
            'methods = ["sac"]\ntasks = ["cartpole-balance"]\n[grid]\nlam = 1e-6\n',
            "maps each setting to a list",
        ),
        ('methods = ["sac"]\ntasks = ["cartpole-spin"]\n', "cartpole-spin/sac/seed0"),
        (
            'methods = ["sac"]\ntasks = ["cartpole-balance"]\n[overrides]\nlr = -1\n',
            "--lr must be > 0",
        ),
    ],
)
def test_bad_study_files_are_refused_by_name(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("(", r"\(")):
        load_study(str(path)).runs(tmp_path)


def test_unknown_study_name() -> None:
    with pytest.raises(ValueError, match="neither a built-in study"):
        load_study("baselin")


def test_identity_ignores_execution_settings_and_steps() -> None:
    study = Study("t", ("sac",), ("cartpole-balance",), seeds=(0,), steps=100, overrides=SETTINGS)
    cfg = study.runs(Path("/x"))[0].config
    same = dataclasses.replace(cfg, torch_threads=7, device="cpu", steps=5, out="/elsewhere")
    assert identity(same) == identity(cfg)
    assert identity(dataclasses.replace(cfg, method="fgsf", lam=1e-9)) != identity(
        dataclasses.replace(cfg, method="fgsf")
    )
    assert identity(dataclasses.replace(cfg, lam=1e-9)) == identity(cfg)  # sac has no lam


def test_estimate_scales_with_the_remaining_steps(tmp_path: Path) -> None:
    study = Study(
        "t",
        ("sac",),
        ("cartpole-balance",),
        seeds=(0, 1),
        steps=20_000,
        overrides={**SETTINGS, "eval_every": 10_000, "learning_starts": 1000},
    )
    fresh, halfway = study.runs(tmp_path)
    costs = estimate([fresh, halfway], {halfway.name: 10_000})  # one measurement for both
    full, half = costs[fresh.name], costs[halfway.name]
    assert full.seconds > 0 and 0.45 < half.seconds / full.seconds < 0.55
    assert full.bytes > 10_000 * 4 * (2 * 5 + 1 + 2)  # the process plus the filled buffer


def test_estimate_counts_the_priming_updates_until_priming_is_done(tmp_path: Path) -> None:
    study = Study(
        "t",
        ("sac",),
        ("cartpole-balance",),
        seeds=(0,),
        steps=20_000,
        overrides={**SETTINGS, "eval_every": 10_000, "learning_starts": 1000},
        grid={"prime_updates": (0, 19_000)},
    )
    plain, primed = study.runs(tmp_path)
    costs = estimate([plain, primed], {})
    # Priming doubles the updates, which cost most of a step: between 1.5× and 2× the time.
    assert 1.5 < costs[primed.name].seconds / costs[plain.name].seconds < 2.0
    later = estimate([plain, primed], {plain.name: 5000, primed.name: 5000})
    assert later[primed.name].seconds == later[plain.name].seconds


def test_the_docs_study_file_is_valid(tmp_path: Path) -> None:
    readme = (Path(__file__).parents[1] / "docs" / "harness.md").read_text()
    block = readme.split("```toml\n", 1)[1].split("```", 1)[0]
    (tmp_path / "readme.toml").write_text(block)
    runs = load_study(str(tmp_path / "readme.toml")).runs(tmp_path)
    # fgsf × 2 tasks × 3 seeds × 2 λ, and the arm: gaussian × its 1 task × 3 seeds.
    assert len(runs) == 1 * 2 * 3 * 2 + 1 * 3 and {r.config.learning_starts for r in runs} == {2000}
    arm = [r for r in runs if r.variant == "matched"]
    assert (
        {r.config.task for r in arm} == {"walker-stand"}
        and len(arm) == 3
        and {(r.config.method, r.config.options.get("noise_match")) for r in arm}
        == {("gaussian", "fgsf")}
    )


def test_bad_arms_are_refused_with_their_label(tmp_path: Path) -> None:
    from fgsf.study.spec import Arm

    base = Study("s", ("fgsf",), ("cartpole-balance",), seeds=(0,))
    cases = [
        (Arm("x", ("nope",)), "arm 'x': methods must be among"),
        (Arm("default", ("gaussian",)), "arm labels must be distinct and differ from the grid's"),
        (
            Arm("x", ("gaussian",), {"not_a_setting": 1}),
            "arm 'x': 'not_a_setting' is not a fgsf train setting",
        ),
        (Arm("x", ("gaussian",), {"seed": 3}), "arm 'x': 'seed' is a study axis"),
    ]
    for arm, message in cases:
        study = dataclasses.replace(base, arms=(arm,))
        with pytest.raises(ValueError, match=re.escape(message)):
            study.runs(tmp_path)
    bad = tmp_path / "bad.toml"
    bad.write_text('methods = ["fgsf"]\ntasks = ["cartpole-balance"]\n[[arms]]\nlabel = "x"\n')
    with pytest.raises(ValueError, match="each \\[\\[arms\\]\\] has a label, methods"):
        load_study(str(bad))


def _parted(tmp_path: Path) -> Study:
    return Study(
        "p",
        ("sac", "fgsf"),
        ("cartpole-balance", "walker-walk"),
        seeds=(0, 1),
        steps=2000,
        overrides=SETTINGS,
        arms=(Arm("lam=5e-06", ("fgsf",), {"lam": 5e-6}, tasks=("walker-walk",)),),
        parts=(("default/walker-walk/*",), ("default/*/fgsf/*", "lam=*")),
    )


def test_parts_take_their_runs_in_order_and_an_arm_its_own_tasks(tmp_path: Path) -> None:
    study = _parted(tmp_path)
    runs = study.runs(tmp_path)
    arm = [r for r in runs if r.variant == "lam=5e-06"]
    assert {r.config.task for r in arm} == {"walker-walk"} and len(arm) == 2
    parts = {r.name: study.part_of(r) for r in runs}
    assert parts["default/walker-walk/fgsf/seed0"] == 1  # the first part that names it
    assert parts["default/cartpole-balance/fgsf/seed1"] == 2
    assert parts["lam=5e-06/walker-walk/fgsf/seed0"] == 2
    assert parts["default/cartpole-balance/sac/seed0"] == 3  # named by no part: the last
    assert sorted(parts.values()).count(1) == 4 and sorted(parts.values()).count(2) == 4
    with pytest.raises(ValueError, match=r"tasks \['hopper-hop'\] are not the study's"):
        bad = Arm("x", ("sac",), tasks=("hopper-hop",))
        dataclasses.replace(study, arms=(bad,)).runs(tmp_path)


def test_a_study_file_takes_parts_and_arm_tasks(tmp_path: Path) -> None:
    path = tmp_path / "p.toml"
    path.write_text(
        'methods = ["sac"]\ntasks = ["cartpole-balance", "walker-walk"]\nseeds = 1\n'
        'parts = [["arm/*"]]\n'
        '[[arms]]\nlabel = "arm"\nmethods = ["fgsf"]\ntasks = ["walker-walk"]\n'
    )
    study = load_study(str(path))
    assert study.arms[0].tasks == ("walker-walk",) and study.parts == (("arm/*",),)
    assert [study.part_of(r) for r in study.runs(tmp_path)] == [2, 2, 1]


def test_the_estimate_counts_a_methods_own_work(tmp_path: Path) -> None:
    """FGSF's scrubs and Fisher tapes make its update dearer than SAC's, and a study's
    dry-run prices it so: a scrub every update costs more than one every 10."""
    # At 256 × 256 a scrub with its Fisher tapes costs a large part of an update, so scrubbing
    # every update is dearer than every 10 by far more than the timing noise of a loaded core.
    base = {**SETTINGS, "learning_starts": 1000, "hidden": (256, 256), "batch_size": 256}
    study = Study("t", ("sac", "fgsf"), ("cartpole-balance",), seeds=(0,), steps=3000,
                  overrides=base, arms=(Arm("every", ("fgsf",), {"scrub_every": 1}),))  # fmt: skip
    sac, fgsf, every = study.runs(tmp_path)
    costs = estimate([sac, fgsf, every], {})
    assert costs[sac.name].seconds < costs[every.name].seconds
    assert costs[fgsf.name].seconds < costs[every.name].seconds


def test_the_wall_time_of_a_part_counts_its_workers_rounds() -> None:
    hour = 3600.0
    assert makespan([hour] * 3, 2) == 2 * hour  # the third run waits for a worker
    assert makespan([hour] * 4, 2) == 2 * hour
    assert makespan([3 * hour, hour, hour, hour], 2) == 3 * hour  # the short ones fill the gap
    assert makespan([], 2) == 0.0 and makespan([hour], 8) == hour


def test_a_dry_run_on_busy_cores_says_its_times_read_high() -> None:
    assert busy(0.3, cores=2, threads=1) is None  # idle enough for a one-thread timing
    assert busy(1.0, cores=2, threads=1) is None  # one core taken, the other free
    warning = busy(2.1, cores=2, threads=1)  # a study on both cores
    assert warning is not None and "load 2.1 on 2 cores" in warning
    assert busy(1.0, cores=2, threads=2) is not None  # a two-thread timing needs both cores


# The committed studies (results/), each as its study.json names it: their runs were trained
# with the tanh head, before clip became the default.
COMMITTED = ("dose", "high-rr", "priming", "selective", "thesis", "thesis/pilot")


@pytest.mark.parametrize("where", COMMITTED)
def test_a_committed_study_still_holds_its_own_runs(where: str) -> None:
    root = Path(__file__).resolve().parents[1] / "results" / where
    name = json.loads((root / "study.json").read_text())["name"]
    runs = [r for r in BUILTIN[name].runs(root) if (r.dir / "config.json").exists()]
    assert len(runs) == len(list((root / "runs").rglob("config.json"))) >= 2  # each one the study's
    for run in runs:
        assert inspect(run).status == "done", run.name  # the same run, finished: no ValueError
    heads = {r.config.log_std for r in runs}
    assert heads == ({"tanh", "clip"} if name == "thesis" else {"tanh"})


def test_a_failure_raised_in_the_study_names_its_paths_relative_to_the_study(
    tmp_path: Path,
) -> None:
    from fgsf.study.runner import Outcome, _record_failure

    root = tmp_path / "study"
    root.mkdir()
    error = f"ValueError: {root}/runs/default/t/sac/seed0 holds a different run; not {tmp_path}/x"
    _record_failure(root, Outcome("default/t/sac/seed0", -1, False, error, 1.0), 1)
    (record,) = [json.loads(ln) for ln in (root / "failures.jsonl").read_text().splitlines()]
    assert record["error"] == (
        f"ValueError: runs/default/t/sac/seed0 holds a different run; not {tmp_path}/x"
    )


def test_a_run_of_a_study_is_given_paths_relative_to_the_study(tmp_path: Path) -> None:
    """Its process works in the study directory: nothing it writes names the machine's path."""
    from fgsf.study.runner import Pack, _command

    root = tmp_path / "study"
    study = Study(name="s", methods=("sac", "reset"), tasks=("cartpole-balance",), seeds=(0,))
    runs = study.runs(root)
    argv = _command(runs[0], root, root / "logs" / "a.log")
    assert str(root) not in " ".join(argv[1:])
    assert argv[argv.index("--out") + 1] == "runs/default"
    (root / "logs").mkdir(parents=True)
    argv = _command(Pack(tuple(runs)), root, root / "logs" / "b.log")
    assert argv[-2:] == ["--members", "logs/b.members.json"]
    listed = json.loads((root / "logs" / "b.members.json").read_text())
    assert {m["out"] for m in listed} == {"runs/default"}


def test_no_committed_result_holds_a_path_of_the_machine() -> None:
    import subprocess

    repo = Path(__file__).resolve().parents[1]
    listed = subprocess.run(
        ["git", "-C", str(repo), "ls-files", "-z", "results"], capture_output=True, text=True
    )
    if listed.returncode != 0 or not listed.stdout:
        pytest.skip("not a git checkout")
    for name in listed.stdout.split("\0"):
        if name:
            data = (repo / name).read_bytes()
            assert str(repo).encode() not in data and b"--resume /" not in data, name


def test_the_documented_toml_study_loads_with_its_reference_claims_and_arm_seeds(
    tmp_path: Path,
) -> None:
    import textwrap

    from fgsf.study import spec

    example = textwrap.dedent(spec.__doc__.split("::")[1].split("Runs of one variant")[0])
    (tmp_path / "my.toml").write_text(example)
    study = load_study(str(tmp_path / "my.toml"))
    assert (study.reference, study.claims) == ("sac", {"default/fgsf/final_return": 200.0})
    assert study.compare == (("matched/gaussian", "default/sac"),)
    matched = [r for r in study.runs(tmp_path) if r.variant == "matched"]
    assert sorted({r.config.seed for r in matched}) == [0, 1]


def test_the_estimate_counts_each_checkpoint_write_by_its_filled_buffer(tmp_path: Path) -> None:
    from fgsf.study.estimate import CHECKPOINT_BYTES_PER_S, _checkpoint_seconds

    (run,) = [r for r in BUILTIN["thesis-1m"].runs(tmp_path) if r.name.endswith("sac/seed0")]
    cfg, per = run.config, 680  # bytes a quadruped-walk transition holds, about
    # Every 25,000 steps to 10^6: 39 checkpoints on the way and one at the end, the buffer
    # holding 25k, 50k, …, 10^6 transitions: 25,000 · (1 + … + 40) of them written in all.
    want = 25_000 * sum(range(1, 41)) * per / CHECKPOINT_BYTES_PER_S
    assert _checkpoint_seconds(cfg, 0, per) == pytest.approx(want)
    assert _checkpoint_seconds(cfg, 990_000, per) == pytest.approx(
        10**6 * per / CHECKPOINT_BYTES_PER_S
    )


def test_a_runs_priced_stretches_add_up_to_the_whole_run(tmp_path: Path) -> None:
    from fgsf.study.estimate import Rates

    (run,) = [r for r in BUILTIN["thesis-1m"].runs(tmp_path) if r.name.endswith("sac/seed0")]
    cfg = run.config
    rates = Rates(env=1e-3, act=5e-4, update=1e-2, episode_length=1000, transition_bytes=680)
    # 10^6 steps, learning from 5,000, an evaluation of 10 episodes every 10^4 steps: 100.
    compute = 10**6 * 1e-3 + (10**6 - 5000) * (5e-4 + 1e-2) + 100 * 10 * 1000 * 1.5e-3
    assert rates.seconds(cfg, 0, checkpoints=False) == pytest.approx(compute)
    whole = rates.seconds(cfg, 0)
    cuts = [0, 4000, 200_000, 512_345, cfg.steps]  # one before learning starts, one off-grid
    stretches = [rates.seconds(cfg, a, b) for a, b in zip(cuts, cuts[1:])]
    assert sum(stretches) == pytest.approx(whole) and whole > compute


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc (Linux)")
def test_the_estimate_times_each_part_beside_the_studys_other_workers() -> None:
    from fgsf.study import estimate as est

    cfg = TrainConfig(**{**TINY, "torch_threads": 1})
    with est._beside(cfg, workers=2) as siblings:  # a second process doing SAC's updates
        assert len(siblings) == min(2, usable_cpus()) - 1
        for s in siblings:
            # Working, not waiting: a sibling blocked on its stdin gains no CPU time; one doing
            # updates gains about a core's share (0.1 s of 2 s leaves room for busy cores).
            before = _cpu_seconds(s.pid)
            time.sleep(2.0)
            assert _cpu_seconds(s.pid) - before > 0.1, "the sibling does no work"
    assert all(s.returncode == 0 for s in siblings)  # each gone, cleanly, once timing is done
    with est._beside(cfg, workers=1) as alone:
        assert alone == []
