"""What the report reads off a run's metrics: resets, drops at them, update KL, late Tr(F),
steps to SAC's level."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from conftest import run_cli
from fgsf.rl.config import TrainConfig
from fgsf.study.intervals import seed_interval
from fgsf.study.report import _late_trace, _mean, _reached, _sac_level, comparisons
from fgsf.study.results import (
    Group,
    RunRecord,
    area_per_step,
    curve_area,
    eval_curve,
    final_return,
    first_above_first,
    load_study_dir,
    moved_energy,
    reset_drops,
    reset_steps,
    steps_to_fraction,
    update_kl,
)


def _reset_run(returns: list[float]) -> RunRecord:
    """Rows every 100 steps from learning start (100); resets after priming (at 100) and at
    300 and 600, each counted from the next row on; an evaluation every 100 steps."""
    cfg = TrainConfig(method="reset", learning_starts=100, reset_every=300, eval_every=100)
    metrics = {
        "step": np.arange(100, 801, 100),
        "resets": np.array([0, 1, 1, 2, 2, 2, 3, 3]),
        "eval_return": np.array(returns, float),
    }
    return RunRecord("default", cfg, metrics, True)


def test_the_drop_at_a_reset_is_the_return_before_it_minus_the_first_after_it() -> None:
    run = _reset_run([10, 20, 500, 100, 300, 450, 50, 400])
    assert reset_steps(run) == [300, 600]  # priming's reset, at learning start, is not one
    assert reset_drops(run) == [500 - 100, 450 - 50]
    # A reset whose next evaluation did not happen yet has no drop.
    late = _reset_run([10, 20, 500, 100, 300, 450, math.nan, math.nan])
    assert reset_steps(late) == [300, 600] and reset_drops(late) == [400]


def test_a_run_without_resets_has_no_drops() -> None:
    cfg = TrainConfig(method="sac", learning_starts=100, eval_every=100)
    metrics = {"step": np.arange(100, 401, 100), "resets": np.zeros(4), "eval_return": np.ones(4)}
    run = RunRecord("default", cfg, metrics, True)
    assert reset_steps(run) == [] and reset_drops(run) == []
    assert math.isnan(_mean(reset_drops(run)))


def test_the_update_kl_is_read_after_learning_starts_as_a_level_and_its_spikes() -> None:
    cfg = TrainConfig(method="sac", learning_starts=100)
    # The row at learning start (step 100) is left out, whatever it holds; a NaN row is too.
    kl = [1000.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, math.nan, 1.0, 1.0, 1.0, 1.0]
    kl += [1.0, 1.0, 1.0, 1.0, 1.0, 21.0]  # 19 finite rows, one a spike of 21
    metrics = {"step": np.arange(100, 100 * (len(kl) + 1), 100), "kl_critic": np.array(kl)}
    run = RunRecord("default", cfg, metrics, True)
    median, spikes = update_kl(run, "critic")
    # numpy's linear 95th percentile of 18 ones and a 21 lies at rank 17.1: 1 + 0.1 × 20 = 3.
    assert median == 1.0 and spikes == pytest.approx(3.0)
    flat = RunRecord("default", cfg, {**metrics, "kl_critic": np.full(len(kl), 0.5)}, True)
    assert update_kl(flat, "critic") == (0.5, 1.0)
    assert all(math.isnan(x) for x in update_kl(run, "actor"))  # no such column


def test_the_late_trace_is_the_median_over_the_last_quarter_of_the_run() -> None:
    cfg = TrainConfig(method="sac", steps=800, learning_starts=100)
    trace = np.array([1e2, 1e6, 1e6, 1e5, 1e5, 1e5, 3e4, math.nan, 1e4, 2e4], float)
    metrics = {"step": np.array([0, 100, 200, 300, 400, 500, 600, 650, 700, 800])}
    run = RunRecord("default", cfg, {**metrics, "trace_critic": trace}, True)
    # The rows after step 600 (the last quarter of 800): NaN, 1e4 and 2e4; 3e4 at 600 is out.
    assert _late_trace(run, "critic") == 1.5e4


def _eval_run(variant: str, method: str, returns: list[float]) -> RunRecord:
    cfg = TrainConfig(method=method, task="cheetah-run", eval_every=100)
    metrics = {"step": np.arange(100, 100 * (len(returns) + 1), 100)}
    return RunRecord(variant, cfg, {**metrics, "eval_return": np.array(returns, float)}, True)


def test_steps_to_sac_level_measures_every_arm_against_the_default_sacs_final_return() -> None:
    sac = [_eval_run("default", "sac", r) for r in ([0, 90, 150, 200], [0, 50, 120, 180])]
    sac.append(_eval_run("default", "sac", [0, 60, 190, 220]))
    fgsf = [_eval_run("default", "fgsf", r) for r in ([0, 180, 170, 175], [0, 10, 20, 30])]
    # An arm of another variant without a SAC of its own is measured against the default's.
    noise = [_eval_run("noise_match=fgsf", "gaussian", [0, 0, 0, 181])]
    groups = {
        Group("default", "cheetah-run", "sac"): sac,
        Group("default", "cheetah-run", "fgsf"): fgsf,
        Group("noise_match=fgsf", "cheetah-run", "gaussian"): noise,
    }
    rows = [
        {"variant": g.variant, "task": g.task, "method": g.method}
        | {"final_return_interval": seed_interval([final_return(r) for r in runs])}
        for g, runs in groups.items()
    ]
    _sac_level(groups, rows)
    # SAC's finals 200, 180, 220: their mean (below 5 seeds) 200, the target 180.
    assert [row["sac_level"]["target"] for row in rows] == pytest.approx([180.0] * 3)
    sac_level, fgsf_level, noise_level = (row["sac_level"] for row in rows)
    assert sac_level["steps"]["mean"] == pytest.approx((400 + 400 + 300) / 3)
    # fgsf's first run reaches it at step 200; its second never does and is not averaged.
    assert fgsf_level["steps"]["n"] == 1 and fgsf_level["steps"]["mean"] == 200.0
    assert _reached(fgsf_level) == "200 ± 0 (1 of 2 reach 180)"
    assert noise_level["steps"]["mean"] == 400.0
    # Its own final return is reached only at the end of a rising curve, as the table says.
    assert steps_to_fraction(noise[0]) == steps_to_fraction(fgsf[1]) == 400.0
    # A task without a SAC has no target.
    alone = {Group("default", "walker-run", "fgsf"): fgsf}
    row = {"variant": "default", "task": "walker-run", "method": "fgsf"}
    _sac_level(alone, [row])
    assert _reached(row["sac_level"]) == "–" and row["sac_level"]["steps"]["n"] == 0


def test_comparisons_read_every_arm_against_its_reference_by_one_rule() -> None:
    sac = [_eval_run("default", "sac", [100, 150, f]) for f in (200.0, 180.0, 220.0)]
    fgsf = [_eval_run("default", "fgsf", [100, 250, f]) for f in (300.0, 310.0, 305.0)]
    clip = [_eval_run("log_std=clip", "sac", [100, 150, f]) for f in (190.0, 230.0, 210.0)]
    groups = {
        Group("default", "cheetah-run", "sac"): sac,
        Group("default", "cheetah-run", "fgsf"): fgsf,
        Group("log_std=clip", "cheetah-run", "sac"): clip,
    }
    rows = comparisons(groups, "sac", {"default/fgsf/final_return": 200.0})
    by = {(c["arm"], c["metric"]): c for c in rows}
    assert {c["reference"] for c in rows} == {"default/sac"}  # SAC of another variant too
    assert len(rows) == 4  # two arms × two metrics; the reference is not read against itself
    fgsf_final = by["default/fgsf", "final_return"]
    assert (fgsf_final["verdict"], fgsf_final["p"], fgsf_final["n"]) == ("differs", 0.05, 3)
    assert fgsf_final["difference"] == pytest.approx(105.0)
    # +105 measured against the +200 claimed: all three seeds of SAC + 200 are above FGSF's.
    assert fgsf_final["claim_p"] == pytest.approx(0.05) and "does not hold" in fgsf_final["text"]
    assert by["log_std=clip/sac", "final_return"]["verdict"] == "cannot be told"
    # A reference that ends below its first evaluation has not learned: no verdict at this scale.
    fell = {
        g: [_eval_run(g.variant, g.method, [400, 150, 100 + i]) for i in range(3)] for g in groups
    }
    assert {c["verdict"] for c in comparisons(fell, "sac", {})} == {"scale"}
    # ... unless it was primed there on purpose.
    for runs in fell.values():
        for r in runs:
            r.config = dataclasses.replace(r.config, prime_updates=100)
    assert "scale" not in {c["verdict"] for c in comparisons(fell, "sac", {})}
    named = comparisons(groups, "log_std=clip/sac", {})
    assert {c["reference"] for c in named} == {"log_std=clip/sac"} and len(named) == 4


def test_a_run_leaves_its_first_evaluation_at_the_first_return_above_it() -> None:
    assert first_above_first(_eval_run("default", "sac", [5.0, 3.0, 5.0, 6.0, 9.0])) == 400
    assert first_above_first(_eval_run("default", "sac", [5.0, 5.0, 4.0])) == math.inf


CLIP = Path(__file__).resolve().parents[1] / "results" / "thesis-clip"


def _clip_study(tmp_path: Path) -> Path:
    """results/thesis-clip's SAC seeds 0 and 1 (finished, 10⁵ steps), seed 1 cut back to its
    rows up to 60,000 with its summary gone: a run in progress there."""
    study = tmp_path / "study"
    for seed in (0, 1):
        rel = Path("runs/default/cheetah-run/sac") / f"seed{seed}"
        shutil.copytree(CLIP / rel, study / rel, ignore=shutil.ignore_patterns("checkpoints"))
    cut = study / "runs/default/cheetah-run/sac/seed1"
    lines = (cut / "metrics.csv").read_text().splitlines(keepends=True)
    (cut / "metrics.csv").write_text(
        "".join([lines[0], *(x for x in lines[1:] if int(x.split(",")[0]) <= 60_000)])
    )
    (cut / "summary.json").unlink()
    return study


def test_a_study_read_at_a_step_is_every_run_cut_there(tmp_path: Path) -> None:
    study = _clip_study(tmp_path)
    full = {r.config.seed: r for r in load_study_dir(study)}
    at = {r.config.seed: r for r in load_study_dir(study, at=50_000)}
    assert [full[s].finished for s in (0, 1)] == [True, False]
    assert [at[s].finished for s in (0, 1)] == [True, True]  # seed 1 has reached 50,000
    for seed, r in at.items():
        steps, returns = eval_curve(full[seed])
        assert r.config.steps == 50_000 and r.last_step == 50_000
        assert final_return(r) == returns[steps == 50_000][0]
        assert curve_area(r) == pytest.approx(
            area_per_step(steps[steps <= 50_000], returns[steps <= 50_000])
        )
    assert not load_study_dir(study, at=70_000)[1].finished  # seed 1 has not
    fresh = study / "runs/default/cheetah-run/sac/seed2"  # started, no metrics row yet
    fresh.mkdir()
    shutil.copy(study / "runs/default/cheetah-run/sac/seed0/config.json", fresh)
    assert not load_study_dir(study, at=50_000)[2].finished
    shutil.rmtree(fresh)
    with pytest.raises(ValueError, match=r"--at 200000 is not a step of .*seed0.*100,000 steps"):
        load_study_dir(study, at=200_000)


def test_fgsf_report_at_a_step_writes_its_own_report_beside_the_full_one(tmp_path: Path) -> None:
    study = _clip_study(tmp_path)
    done = run_cli("report", str(study), "--at", "5e4")
    assert done.returncode == 0, done.stderr
    text = (study / "report_at_50000.md").read_text()
    assert "read at step 50,000" in text and "2 finished runs; 0 in progress" in text
    report = json.loads((study / "report_at_50000.json").read_text())
    assert report["at"] == 50_000 and report["groups"][0]["steps"] == 50_000
    assert not (study / "report.md").exists()  # the full report is not written over
    for bad in ("0", "1.5", "nan", "x"):
        refused = run_cli("report", str(study), "--at", bad)
        assert refused.returncode == 2 and "a step is a whole number" in refused.stderr


def _lose(study: Path, seed: int, n: int, up_to: int) -> Path:
    """results/thesis-clip's SAC seed ``seed`` up to step ``up_to``, kept as the study's lost
    record ``n`` of that run (as fgsf.study.runner.clear leaves one: no summary, no checkpoint)."""
    rel = Path("default/cheetah-run/sac") / f"seed{seed}"
    record = study / "lost" / rel / str(n)
    shutil.copytree(CLIP / "runs" / rel, record, ignore=shutil.ignore_patterns("checkpoints"))
    lines = (record / "metrics.csv").read_text().splitlines(keepends=True)
    (record / "metrics.csv").write_text(
        "".join([lines[0], *(x for x in lines[1:] if int(x.split(",")[0]) <= up_to)])
    )
    (record / "summary.json").unlink()
    return record


def test_a_study_read_at_a_step_with_lost_records_reads_the_newest_that_reached_it(
    tmp_path: Path,
) -> None:
    study = _clip_study(tmp_path)  # seed 0 finished; seed 1 in progress at 60,000
    older, newer = _lose(study, 1, 1, 90_000), _lose(study, 1, 2, 70_000)
    only = _lose(study, 2, 1, 80_000)  # a run the study holds no directory of any more

    def read(at: int) -> dict[int, RunRecord]:
        return {r.config.seed: r for r in load_study_dir(study, at=at, lost=True)}

    at = read(80_000)
    assert [at[s].lost for s in (0, 1, 2)] == [None, older, only]
    assert all(r.finished and r.last_step == 80_000 for r in at.values())
    whole = next(r for r in load_study_dir(CLIP) if (r.config.method, r.config.seed) == ("sac", 1))
    steps, returns = eval_curve(whole)
    assert final_return(at[1]) == returns[steps == 80_000][0]
    assert at[1].variant == "default" and at[1].config.steps == 80_000
    assert read(65_000)[1].lost == newer  # both reached it: the newest
    late = read(95_000)  # no record of seeds 1 and 2 reached it
    assert (late[1].lost, late[1].finished, late[1].last_step) == (None, False, 60_000)
    assert (late[2].lost, late[2].finished, late[2].last_step) == (only, False, 80_000)
    assert sorted(r.config.seed for r in load_study_dir(study, at=80_000)) == [0, 1]
    with pytest.raises(ValueError, match="a lost record is a run that did not finish"):
        load_study_dir(study, lost=True)


def test_fgsf_report_and_plot_with_lost_write_beside_the_lost_records(tmp_path: Path) -> None:
    study = _clip_study(tmp_path)
    _lose(study, 1, 1, 90_000)
    done = run_cli("report", str(study), "--at", "8e4", "--lost")
    assert done.returncode == 0, done.stderr
    text = (study / "lost/report_at_80000.md").read_text()
    assert "2 finished runs; 0 in progress" in text
    assert "default/cheetah-run/sac/seed1 from `lost/default/cheetah-run/sac/seed1/1`" in text
    report = json.loads((study / "lost/report_at_80000.json").read_text())
    assert [p["record"] for p in report["lost"]] == ["lost/default/cheetah-run/sac/seed1/1"]
    assert not (study / "report_at_80000.md").exists()
    refused = run_cli("report", str(study), "--lost")
    assert refused.returncode == 2 and "read it at a step (--at)" in refused.stderr
    drawn = run_cli("plot", str(study), "--at", "8e4", "--lost")
    assert drawn.returncode == 0, drawn.stderr
    assert (study / "lost/figures_at_80000/learning_curves.png").stat().st_size > 0


def test_the_energy_a_method_moved_is_each_rows_doses_times_its_squared_norm() -> None:
    cfg = TrainConfig(method="fgsf")
    nan = math.nan
    metrics = {
        "step": np.arange(1, 5) * 1000,
        "dose_total_critic": np.array([nan, 0.1, 0.3, 0.3]),  # none before learning starts
        "weight_norm_critic": np.array([1.0, 2.0, 3.0, 4.0]),
        "dose_total_actor": np.array([nan, nan, nan, nan]),  # a network never scrubbed
        "weight_norm_actor": np.ones(4),
    }
    run = RunRecord("default", cfg, metrics, True)
    assert moved_energy(run, "critic") == pytest.approx(0.1 * 2.0**2 + 0.2 * 3.0**2)
    assert math.isnan(moved_energy(run, "actor"))
    assert math.isnan(
        moved_energy(RunRecord("default", cfg, {"step": metrics["step"]}, True), "actor")
    )


def test_the_report_reads_the_noise_the_weights_keep_against_the_references_norm(
    tmp_path: Path,
) -> None:
    """On copies of committed runs (thesis-clip, seed 0 of SAC and of FGSF): the share kept is
    (‖θ‖² − SAC's ‖θ‖²) / Σ‖Δθ‖², from each run's own last row; SAC, which adds no noise, has
    no row in the table."""
    study = tmp_path / "study"
    for method in ("sac", "fgsf"):
        rel = Path("runs/default/cheetah-run") / method / "seed0"
        shutil.copytree(CLIP / rel, study / rel, ignore=shutil.ignore_patterns("checkpoints"))
    done = run_cli("report", str(study))
    assert done.returncode == 0, done.stderr
    rows = {g["method"]: g for g in json.loads((study / "report.json").read_text())["groups"]}
    sac, fgsf = (load_study_dir(study)[i] for i in (1, 0))
    assert (sac.config.method, fgsf.config.method) == ("sac", "fgsf")
    for net in ("critic", "actor"):
        norm_sq = {
            m: float(r.metrics[f"weight_norm_{net}"][-1]) ** 2
            for m, r in (("sac", sac), ("fgsf", fgsf))
        }
        w = rows["fgsf"]["weights"][net]
        assert w["moved"]["mean"] == pytest.approx(moved_energy(fgsf, net))
        assert w["kept"]["mean"] == pytest.approx(
            (norm_sq["fgsf"] - norm_sq["sac"]) / moved_energy(fgsf, net)
        )
        assert rows["sac"]["weights"][net]["moved"]["n"] == 0
    text = (study / "report.md").read_text()
    assert (
        "## The noise the weights keep" in text
        and "| default | cheetah-run | sac |"
        not in (text.split("## The noise the weights keep")[1].split("##")[0])
    )
