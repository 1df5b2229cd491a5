"""Studies end to end through `fgsf study/report/plot`: real runs, local workers and Ray."""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import TINY
from fgsf.study.plots import FIGURES

pytestmark = pytest.mark.slow  # every test here trains

SETTINGS = {k: v for k, v in TINY.items() if k not in ("task", "steps")}
TASKS = ("cartpole-balance", "pendulum-swingup")
METHODS = ("sac", "reset", "fgsf")


def _toml(
    path: Path,
    *,
    tasks: tuple[str, ...] = TASKS,
    methods: tuple[str, ...] = METHODS,
    seeds: int = 2,
    steps: int = 600,
) -> Path:
    def value(v: object) -> str:
        if isinstance(v, bool):
            return str(v).lower()
        if isinstance(v, tuple):
            return "[" + ", ".join(map(str, v)) + "]"
        return repr(v)

    overrides = "\n".join(f"{k} = {value(v)}" for k, v in SETTINGS.items() if k != "torch_threads")
    path.write_text(
        f'name = "tiny"\nmethods = {list(methods)!r}\ntasks = {list(tasks)!r}\n'
        f"seeds = {seeds}\nsteps = {steps}\n[overrides]\n{overrides}\n".replace("'", '"')
    )
    return path


def _study(*args: str, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "fgsf.cli", "study", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, "RAYON_NUM_THREADS": "1"},
    )


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "fgsf.cli", *args], capture_output=True, text=True, timeout=300
    )


def _summaries(root: Path) -> list[Path]:
    return sorted((root / "runs").glob("*/*/*/seed*/summary.json"))


def _attempts(root: Path) -> dict[str, int]:
    return {
        p.name: p.read_text().count("\n== ") + p.read_text().startswith("== ")
        for p in (root / "logs").glob("*.log")
    }


def _working_in(out: Path) -> list[int]:
    """The processes working in ``out``: a study's runs, which work in its directory."""
    pids = []
    for proc in Path("/proc").iterdir():
        try:
            if proc.name.isdigit() and Path(os.readlink(proc / "cwd")) == out.resolve():
                pids.append(int(proc.name))
        except OSError:
            pass  # gone, or not ours to read
    return pids


def _holding_path(out: Path) -> list[Path]:
    """The files under ``out`` that hold its path, read as bytes (checkpoints, events too)."""
    paths = {str(out).encode(), str(out.resolve()).encode()}
    return [p for p in out.rglob("*") if p.is_file() and any(s in p.read_bytes() for s in paths)]


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def finished_study(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The issue's tiny study, 2 tasks × 3 methods × 2 seeds, on two local workers."""
    root = tmp_path_factory.mktemp("study")
    result = _study(str(_toml(root / "tiny.toml")), "--out", str(root / "out"), "--workers", "2")
    assert result.returncode == 0, result.stderr
    assert "12/12 runs done" in result.stdout
    return root


def test_local_study_runs_every_run_once_and_a_rerun_skips_them(finished_study: Path) -> None:
    out = finished_study / "out"
    assert len(_summaries(out)) == 12
    before = {p: p.stat().st_mtime_ns for p in _summaries(out)}
    again = _study(str(finished_study / "tiny.toml"), "--out", str(out), "--workers", "2")
    assert again.returncode == 0 and "12/12 runs done" in again.stdout
    assert {p: p.stat().st_mtime_ns for p in _summaries(out)} == before
    assert set(_attempts(out).values()) == {1}
    cfg = json.loads((out / "runs/default/pendulum-swingup/reset/seed1/config.json").read_text())
    assert cfg["torch_threads"] == max(1, len(os.sched_getaffinity(0)) // 2)


def test_report_numbers_match_the_csvs(finished_study: Path) -> None:
    out = finished_study / "out"
    result = _cli("report", str(out))
    assert result.returncode == 0, result.stderr
    report = json.loads((out / "report.json").read_text())
    text = (out / "report.md").read_text()
    assert report["finished_runs"] == 12 and report["in_progress"] == []
    assert len(report["groups"]) == len(TASKS) * len(METHODS)
    for g in report["groups"]:
        finals, areas, totals = [], [], []
        run_dir = out / "runs" / g["variant"] / g["task"] / g["method"]
        per_seed = [_rows(run_dir / f"seed{seed}" / "metrics.csv") for seed in (0, 1)]
        for rows in per_seed:
            at = [
                (int(r["step"]), float(r["eval_return"]))
                for r in rows
                if int(r["step"]) % TINY["eval_every"] == 0
            ]
            evals = [e for _, e in at]
            finals.append(evals[-1])
            areas.append(
                sum((s1 - s0) * (e0 + e1) / 2 for (s0, e0), (s1, e1) in zip(at, at[1:]))
                / (at[-1][0] - at[0][0])
            )
            totals.append(float(rows[-1]["time_total"]))
        # The intervals: below 5 seeds, the mean and the seeds' range.
        for name, values in (("final_return_interval", finals), ("curve_area_interval", areas)):
            low, high = min(values), max(values)
            assert (g[name]["centre"], g[name]["low"], g[name]["high"]) == pytest.approx(
                (np.mean(values), low, high), rel=1e-12
            )
            assert g[name]["interval"] == "range"
            assert f"{np.mean(values):.1f} [{low:.1f}, {high:.1f}]" in text
        assert g["final_return"]["mean"] == pytest.approx(np.mean(finals), rel=1e-12)
        assert g["final_return"]["std"] == pytest.approx(
            np.std(finals, ddof=1), rel=1e-12, abs=1e-12
        )
        assert (g["final_return"]["min"], g["final_return"]["max"]) == (min(finals), max(finals))
        assert g["time_total"]["mean"] == pytest.approx(np.mean(totals), rel=1e-12)
        spread = f"({min(finals):.1f}–{max(finals):.1f})"
        shown = f"{np.mean(finals):.1f} ± {np.std(finals, ddof=1):.1f} {spread}"
        assert f"| {g['task']} | {g['method']} | 2 | {shown}" in text.replace("**", "")
        # One training segment per seed; two with the reset at step 500.
        assert g["primacy"]["critic"]["of"] == (4 if g["method"] == "reset" else 2)
        update = [
            sum(float(seed[-1][c]) for c in ("time_update", "time_fisher", "time_scrub"))
            for seed in per_seed
        ]
        assert g["time_update"]["mean"] == pytest.approx(np.mean(update), rel=1e-12)
        if g["method"] != "fgsf":  # methods without noise record no scrub columns
            assert not any(c.startswith("scrub_") for r in per_seed for c in r[0])
        capped = [
            np.mean([float(r["scrub_capped_critic"]) for r in seed if r["critic_loss"] != "nan"])
            if g["method"] == "fgsf"
            else float("nan")
            for seed in per_seed
        ]
        if g["method"] == "fgsf":
            assert g["scrub"]["critic"]["capped"]["mean"] == pytest.approx(
                np.mean(capped), rel=1e-12
            )
            assert 0 < g["scrub"]["critic"]["capped"]["mean"] < 0.5
            assert f"| {g['task']} | fgsf | 2 | critic | {np.mean(capped):.3f}" in text
        else:
            assert g["scrub"]["critic"]["capped"]["n"] == 0
        # The dose per application and the count, from the cumulative columns' last row.
        applied = [float(seed[-1]["applied_critic"]) for seed in per_seed]
        dose = [float(seed[-1]["dose_total_critic"]) / n for seed, n in zip(per_seed, applied) if n]
        expected = {"sac": 0, "reset": 1, "fgsf": int(per_seed[0][-1]["updates"]) // 10}
        assert applied == [expected[g["method"]]] * 2
        assert g["dose"]["critic"]["per_application"]["n"] == len(dose)
        if dose:
            assert g["dose"]["critic"]["per_application"]["mean"] == pytest.approx(np.mean(dose))
            assert g["dose"]["critic"]["applications"]["mean"] == applied[0]
        erank = [float(seed[-1]["erank_critic"]) for seed in per_seed]
        assert g["plasticity"]["critic"]["erank"]["mean"] == pytest.approx(np.mean(erank))
        assert 1 <= min(erank) and max(erank) <= TINY["hidden"][-1]
    assert "## Dose" in text and "## Plasticity" in text
    sac = {g["task"]: g["time_total"]["mean"] for g in report["groups"] if g["method"] == "sac"}
    sac_update = {
        g["task"]: g["time_update"]["mean"] for g in report["groups"] if g["method"] == "sac"
    }
    for g in report["groups"]:
        assert g["time_vs_sac"] == pytest.approx(g["time_total"]["mean"] / sac[g["task"]])
        assert g["update_time_vs_sac"] == pytest.approx(
            g["time_update"]["mean"] / sac_update[g["task"]]
        )
    assert text.startswith(f"# Study `tiny`: {', '.join(sorted(TASKS))}")
    assert "**Caveat:** as few as 2 seeds and 600 steps" in text
    assert report["dimensions"]["cartpole-balance"] == {"obs_dim": 5, "act_dim": 1}
    # Strict JSON: the NaNs of methods without a scrub are nulls.
    json.loads((out / "report.json").read_text(), parse_constant=lambda c: pytest.fail(f"bare {c}"))


def test_every_figure_is_a_valid_image(finished_study: Path) -> None:
    import matplotlib.image

    out = finished_study / "out"
    result = _cli("plot", str(out))
    assert result.returncode == 0, result.stderr
    plasticity = [f"plasticity_{task}" for task in TASKS]
    for name in [f.name for f in FIGURES] + ["phase_analysis", "dose_response", *plasticity]:
        png, pdf = out / "figures" / f"{name}.png", out / "figures" / f"{name}.pdf"
        image = matplotlib.image.imread(png)
        assert image.shape[0] > 200 and image.shape[1] > 400
        assert image[..., :3].std() > 0.01  # not a blank canvas
        data = pdf.read_bytes()
        assert data.startswith(b"%PDF") and b"%%EOF" in data[-64:] and len(data) > 2000


def test_same_study_on_a_local_ray_instance_gives_the_same_runs(
    finished_study: Path, tmp_path: Path
) -> None:
    result = _study(
        str(finished_study / "tiny.toml"),
        "--out",
        str(tmp_path / "ray"),
        "--backend",
        "ray",
        "--cpus-per-run",
        "1",
    )
    assert result.returncode == 0, result.stderr
    assert len(_summaries(tmp_path / "ray")) == 12
    local = finished_study / "out" / "runs"
    for path in (tmp_path / "ray" / "runs").glob("*/*/*/seed*/metrics.csv"):
        rows, expected = _rows(path), _rows(local / path.relative_to(tmp_path / "ray" / "runs"))
        drop = [c for c in rows[0] if c.startswith("time_")]
        strip = lambda rs: [{k: v for k, v in r.items() if k not in drop} for r in rs]  # noqa: E731
        assert strip(rows) == strip(expected), path


@pytest.mark.parametrize("backend", ["local", "ray"])
def test_a_study_packs_its_runs_into_ensembles(
    finished_study: Path, tmp_path: Path, backend: str
) -> None:
    """--ensemble 3: per task, 3 methods x 2 seeds share one schedule, so two packs of three;
    every run still gets its own directory, and a rerun finds them done."""
    out = tmp_path / backend
    args = [str(finished_study / "tiny.toml"), "--out", str(out), "--ensemble", "3"]
    args += ["--workers", "2"] if backend == "local" else ["--backend", "ray"]
    result = _study(*args)
    assert result.returncode == 0, result.stderr
    assert "12/12 runs done" in result.stdout
    assert len(_summaries(out)) == 12
    logs = sorted((out / "logs").glob("*.log"))
    assert len(logs) == 4 and all(" ensemble --members " in p.read_text() for p in logs)
    listed = [json.loads(p.read_text()) for p in (out / "logs").glob("*.members.json")]
    assert sorted(len(m) for m in listed) == [3, 3, 3, 3]
    assert _holding_path(out) == []
    again = _study(*args)
    assert again.returncode == 0 and "12/12 runs done" in again.stdout
    report = _cli("report", str(out))
    assert report.returncode == 0, report.stderr


def test_a_private_ray_instance_listens_on_loopback_only() -> None:
    from fgsf.study.runner import RayBackend

    backend = RayBackend(None, cpus=1, gpus=0, threads=1)
    import ray  # after the backend: it sets Ray's loopback switch before the first import

    try:
        assert ray.get_runtime_context().gcs_address.startswith("127.0.0.1:")
        assert {n["NodeManagerAddress"] for n in ray.nodes()} == {"127.0.0.1"}
        assert backend.slots == len(os.sched_getaffinity(0))
    finally:
        backend.close()
    with pytest.raises(ValueError, match="cannot fit one run"):
        RayBackend(None, cpus=1, gpus=1, threads=1)
    assert not ray.is_initialized()


def _wait_for(predicate, timeout: float = 240) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.5)


def test_interrupted_and_killed_study_completes_without_redoing_finished_runs(
    tmp_path: Path,
) -> None:
    toml = _toml(tmp_path / "t.toml", tasks=("cartpole-balance",), steps=1500)
    out = tmp_path / "out"
    argv = [
        sys.executable,
        "-m",
        "fgsf.cli",
        "study",
        str(toml),
        "--out",
        str(out),
        "--workers",
        "2",
    ]

    # Ctrl-C: running runs checkpoint, the study exits 130 and says how to continue.
    def logging_unfinished() -> bool:  # a run past its first metrics row, not yet done
        return any(
            len(p.read_text().splitlines()) > 1 and not (p.parent / "summary.json").exists()
            for p in (out / "runs").glob("*/*/*/seed*/metrics.csv")
        )

    # SIGINT at its default in the child even when this test runs under nohup or in a
    # background job (where it is ignored, and Python would then ignore Ctrl-C too).
    proc = subprocess.Popen(
        argv,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    _wait_for(lambda: len(_summaries(out)) >= 2 and logging_unfinished())
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130 and "rerun the same command" in err
    finished = {p: p.stat().st_mtime_ns for p in _summaries(out)}
    report = _cli("report", str(out))
    assert report.returncode == 0, report.stderr
    data = json.loads((out / "report.json").read_text())
    assert data["finished_runs"] == len(finished) and len(data["in_progress"]) >= 1

    # SIGKILL of the study itself: its runs get SIGTERM from the kernel and checkpoint too.
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _wait_for(lambda: len(_summaries(out)) >= len(finished) + 1 and logging_unfinished())
    proc.kill()
    proc.wait()
    _wait_for(lambda: not _working_in(out), timeout=60)

    done = _study(str(toml), "--out", str(out), "--workers", "2")
    assert done.returncode == 0, done.stderr
    assert len(_summaries(out)) == 6
    for path, mtime in finished.items():
        assert path.stat().st_mtime_ns == mtime, f"{path} was redone"
    attempts = _attempts(out)
    assert max(attempts.values()) >= 2  # some run was resumed ...
    logs = "".join(p.read_text() for p in (out / "logs").glob("*.log"))
    assert "--resume" in logs  # ... from its checkpoint


def test_a_run_whose_checkpoints_are_gone_keeps_its_record_and_starts_again(
    tmp_path: Path,
) -> None:
    """A study moved to another machine brings its run directories without their (ignored)
    checkpoints: each unfinished run starts again from 0, and what it had logged is kept."""
    toml = _toml(tmp_path / "t.toml", tasks=("cartpole-balance",), methods=("sac",), seeds=1)
    out = tmp_path / "out"
    assert _study(str(toml), "--out", str(out)).returncode == 0
    run = out / "runs/default/cartpole-balance/sac/seed0"
    before = _rows(run / "metrics.csv")
    for lost in (1, 2):  # the second time, the first record stays where it is
        shutil.rmtree(run / "checkpoints")
        (run / "summary.json").unlink()  # an unfinished run has none
        logged = (run / "metrics.csv").read_bytes()
        again = _study(str(toml), "--out", str(out))
        assert again.returncode == 0, again.stderr
        where = f"lost/default/cartpole-balance/sac/seed0/{lost}"
        assert f"logged {int(before[-1]['step']):,} steps but holds no checkpoint" in again.stderr
        assert f"its record moved to {where}, starting again from step 0" in again.stderr
        assert (out / where / "metrics.csv").read_bytes() == logged
        log = (out / "logs/default__cartpole-balance__sac__seed0.log").read_text()
        assert "--resume" not in log.split("\n== ")[-1]  # the last attempt started afresh
        after = _rows(run / "metrics.csv")  # trained again from 0: the same run on this CPU
        assert [{k: v for k, v in r.items() if not k.startswith("time")} for r in after] == [
            {k: v for k, v in r.items() if not k.startswith("time")} for r in before
        ]


def test_a_failing_run_is_retried_reported_and_does_not_stop_the_others(tmp_path: Path) -> None:
    toml = _toml(tmp_path / "t.toml", tasks=("cartpole-balance",), methods=("sac",), steps=600)
    out = tmp_path / "out"
    assert _study(str(toml), "--out", str(out), "--workers", "2").returncode == 0
    # Extending the study resumes both runs; seed1's checkpoints are all damaged, so it cannot.
    for ckpt in (out / "runs/default/cartpole-balance/sac/seed1/checkpoints").glob("*.pt"):
        ckpt.write_bytes(ckpt.read_bytes()[:1000])
    result = _study(
        str(toml), "--out", str(out), "--workers", "2", "--steps", "900", "--retries", "1"
    )
    assert result.returncode == 1
    assert "seed1 failed" in result.stderr and "corrupted or truncated" in result.stderr
    assert (
        json.loads((out / "runs/default/cartpole-balance/sac/seed0/summary.json").read_text())[
            "steps"
        ]
        == 900
    )
    failures = [json.loads(line) for line in (out / "failures.jsonl").read_text().splitlines()]
    assert [f["attempt"] for f in failures] == [1, 2] and {f["returncode"] for f in failures} == {2}

    # A rerun with a different setting is refused before anything starts.
    attempts = _attempts(out)
    clash = _study(str(toml), "--out", str(out), "--gamma", "0.9")
    assert (
        clash.returncode == 2
        and "holds a different run (gamma: on disk 0.99, study 0.9)" in clash.stderr
    )
    assert _attempts(out) == attempts


def test_a_failure_says_how_to_resume_from_the_study_and_no_file_holds_its_path(
    tmp_path: Path,
) -> None:
    """A run stopped from outside the study (SIGTERM, as at a machine's shutdown) is a failure
    whose message names its directory relative to the study's; neither it nor any other file
    the study and its report write, checkpoints and TensorBoard events included, holds the
    study's path on this machine."""
    toml = _toml(
        tmp_path / "t.toml", tasks=("cartpole-balance",), methods=("sac",), seeds=1, steps=1500
    )
    toml.write_text(toml.read_text().replace("tensorboard = false", "tensorboard = true"))
    out = tmp_path / "out"
    argv = [sys.executable, "-m", "fgsf.cli", "study", str(toml), "--out", str(out)]
    proc = subprocess.Popen(
        [*argv, "--workers", "1", "--retries", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "RAYON_NUM_THREADS": "1"},
    )
    metrics = out / "runs/default/cartpole-balance/sac/seed0/metrics.csv"
    _wait_for(lambda: metrics.exists() and len(metrics.read_text().splitlines()) > 1)
    (run,) = _working_in(out)
    os.kill(run, signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 1, err
    (failure,) = [json.loads(ln) for ln in (out / "failures.jsonl").read_text().splitlines()]
    assert failure["returncode"] == 128 + signal.SIGTERM and not failure["interrupted"]
    assert failure["error"].endswith(
        "; resume with: fgsf train --resume runs/default/cartpole-balance/sac/seed0"
    )
    assert _working_in(out) == []
    done = _study(str(toml), "--out", str(out), "--workers", "1")
    assert done.returncode == 0, done.stderr
    assert (
        "--resume runs/default/cartpole-balance/sac/seed0 "
        in next((out / "logs").glob("*.log")).read_text()
    )
    assert _cli("report", str(out)).returncode == 0
    written = [p.name for p in out.rglob("*") if p.is_file()]
    assert any(n.endswith(".pt") for n in written) and any("tfevents" in n for n in written)
    assert _holding_path(out) == []


def test_dry_run_lists_every_run_with_its_state(finished_study: Path) -> None:
    result = _study(
        str(finished_study / "tiny.toml"),
        "--out",
        str(finished_study / "out"),
        "--dry-run",
        "--tasks",
        "cartpole-balance",
        "--seeds",
        "3",
    )
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert sum(" done " in ln for ln in lines) == 6 and sum(" new " in ln for ln in lines) == 3
    assert "9 runs, 3 to do" in result.stdout
