"""Every run records the code and machine that made it, part by part, and no path of the
machine; a study's report lists them and says when its runs mix them."""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest
import torch

import fgsf
from conftest import TINY, run_cli
from fgsf import _native
from fgsf.rl import checkpoint, layout, provenance
from fgsf.rl.config import TrainConfig, to_flags
from fgsf.rl.envs import Episode
from fgsf.rl.train import Trainer
from fgsf.study.report import build_report, render


def _code_commit() -> str | None:
    """HEAD of the checkout the imported package comes from, where it comes from one; else the
    commit the installed package was built from."""
    root = Path(fgsf.__file__).resolve().parents[2]
    if not (root / ".git").exists() or not (root / "python" / "fgsf").is_dir():
        return _native.BUILD_COMMIT
    return subprocess.run(
        ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, check=True
    ).stdout.strip()


@pytest.mark.slow
def test_a_run_records_each_part_and_no_path_of_the_machine(tiny_config, tmp_path):
    cfg = tiny_config(steps=300, checkpoint_every=150)
    assert run_cli("train", *to_flags(cfg)).returncode == 0
    resumed = run_cli("train", "--resume", str(cfg.run_dir()), "--steps", "450")
    assert resumed.returncode == 0, resumed.stderr
    again = run_cli("train", "--resume", str(cfg.run_dir()), "--steps", "450")
    assert again.returncode == 0, again.stderr  # the run's own steps: nothing to train
    entries = provenance.read(cfg.run_dir())
    assert [e["from_step"] for e in entries] == [0, 300]
    for e in entries:
        assert e["torch"] == torch.__version__ and e["torch_threads"] == 1
        assert e["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
        assert e["cpu"] and e["python"] and e["numpy"] and e["mujoco"] and e["dm_control"]
        assert e["commit"] == _code_commit()
        assert e["dirty"] in ((None,) if e["commit"] is None else (True, False))
        commit, dirty = _native.BUILD_COMMIT, _native.BUILD_DIRTY
        built = None if commit is None else commit + ("+dirty" if dirty else "")
        assert e["built_from"] == built
    # No file of the run, checkpoints included, holds the machine's path of its directory.
    for path in cfg.run_dir().rglob("*"):
        if path.is_file():
            assert str(tmp_path).encode() not in path.read_bytes(), path
    assert "out" not in json.loads((cfg.run_dir() / layout.CONFIG).read_text())


@pytest.mark.slow
def test_the_report_lists_what_made_a_study_and_says_when_it_mixes(tiny_config, tmp_path):
    study = tmp_path / "study"
    for seed in (0, 1):
        cfg = tiny_config(steps=300, seed=seed, out=str(study / "runs" / "default"))
        assert run_cli("train", *to_flags(cfg)).returncode == 0
    runs = layout.find_runs(study / "runs" / "default")
    report = build_report(study)
    made = report["provenance"]
    assert made["mixed"] == [] and made["unrecorded"] == []
    assert list(made["machine"].values()) == [2]
    assert "## Provenance" in render(report) and "Mixed provenance" not in render(report)

    other = runs[1] / layout.PROVENANCE  # the second run resumed on another CPU
    entries = json.loads(other.read_text())
    entries.append({**entries[0], "from_step": 150, "cpu": "Another CPU"})
    other.write_text(json.dumps(entries))
    report = build_report(study)
    assert report["provenance"]["mixed"] == ["machine"]
    assert re.search(r"\*\*Mixed provenance:\*\* more than one machine", render(report))

    (runs[0] / layout.PROVENANCE).unlink()  # a run from before provenance was recorded
    made = build_report(study)["provenance"]
    assert made["unrecorded"] == ["default/cartpole-balance/sac/seed0"]
    assert "unrecorded" in made["mixed"]
    other.unlink()
    assert "provenance" not in build_report(study)  # a study of old runs reads as it did


def _cfg(out: Path, **overrides: object) -> TrainConfig:
    return TrainConfig(**{**TINY, "steps": 300, "out": str(out), **overrides})


def test_a_resume_records_a_part_only_once_restored_and_with_steps_to_train(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = _cfg(tmp_path / "runs")
    Trainer(cfg, progress=False).run()
    Trainer(cfg, resume=True, progress=False).run()  # at its steps already: trains nothing
    assert [e["from_step"] for e in provenance.read(cfg.run_dir())] == [0]

    def unreplayable(self: Episode, saved: dict[str, object]) -> None:
        raise ValueError("the episode cannot be replayed")

    longer = dataclasses.replace(cfg, steps=450)
    with monkeypatch.context() as m:
        m.setattr(Episode, "load_state_dict", unreplayable)
        with pytest.raises(checkpoint.CheckpointError, match="cannot be replayed"):
            Trainer(longer, resume=True, progress=False)
    assert [e["from_step"] for e in provenance.read(cfg.run_dir())] == [0]
    Trainer(longer, resume=True, progress=False).run()
    assert [e["from_step"] for e in provenance.read(cfg.run_dir())] == [0, 300]


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A study of two runs too short to update (fast), their entries alike and clean."""
    study = tmp_path_factory.mktemp("two") / "study"
    for seed in (0, 1):
        cfg = _cfg(study / "runs" / "default", seed=seed)
        Trainer(cfg, progress=False).run()
        path = cfg.run_dir() / layout.PROVENANCE
        entries = [
            {**e, "dirty": False, "built_from": e["commit"]} for e in provenance.read(cfg.run_dir())
        ]
        path.write_text(json.dumps(entries))
    return study


def _copy(study: Path, tmp_path: Path) -> tuple[Path, list[Path]]:
    shutil.copytree(study, tmp_path / "study")
    return tmp_path / "study", layout.find_runs(tmp_path / "study" / "runs" / "default")


def _edit(run: Path, **fields: object) -> None:
    path = run / layout.PROVENANCE
    path.write_text(json.dumps([{**e, **fields} for e in json.loads(path.read_text())]))


def test_a_report_names_the_runs_that_record_nothing(two_runs: Path, tmp_path: Path) -> None:
    study, runs = _copy(two_runs, tmp_path)
    (runs[1] / layout.PROVENANCE).unlink()
    report = build_report(study)
    text = render(report)  # was KeyError: 'unrecorded'
    assert report["provenance"]["unrecorded"] == ["default/cartpole-balance/sac/seed1"]
    assert re.search(
        r"\*\*Mixed provenance:\*\* 1 runs that record nothing of what made them "
        r"\(default/cartpole-balance/sac/seed1\)",
        text,
    )
    assert "| no provenance recorded: default/cartpole-balance/sac/seed1 | 1 |" in text


@pytest.mark.parametrize(
    "field, value, kind, words",
    [
        ("torch_threads", 4, "threads", "torch thread count"),
        ("python", "3.12.1", "python", "Python"),
        ("built_from", "0123456789" * 4, "build", "build of the Rust extension"),
    ],
)
def test_a_report_says_when_its_runs_mix_threads_pythons_or_builds(
    two_runs: Path, tmp_path: Path, field: str, value: object, kind: str, words: str
) -> None:
    study, runs = _copy(two_runs, tmp_path)
    assert build_report(study)["provenance"]["mixed"] == []
    _edit(runs[1], **{field: value})
    report = build_report(study)
    assert report["provenance"]["mixed"] == [kind]
    assert f"**Mixed provenance:** more than one {words} (see" in render(report)


def test_a_report_flags_a_study_made_wholly_on_one_dirty_commit(
    two_runs: Path, tmp_path: Path
) -> None:
    study, runs = _copy(two_runs, tmp_path)
    assert "Uncommitted code" not in render(build_report(study))
    _edit(runs[0], dirty=True)
    made = build_report(study)["provenance"]
    assert made["dirty"] == ["default/cartpole-balance/sac/seed0"] and made["mixed"] == ["code"]
    _edit(runs[1], dirty=True)
    report = build_report(study)
    assert report["provenance"]["mixed"] == []  # one version of the code, but not a commit's
    assert report["provenance"]["dirty"] == [
        "default/cartpole-balance/sac/seed0",
        "default/cartpole-balance/sac/seed1",
    ]
    assert "**Uncommitted code:** all 2 runs were made by code with changes" in render(report)
    for run in runs:  # an extension built from uncommitted code is flagged alike
        _edit(run, dirty=False, built_from="0123456789" * 4 + "+dirty")
    assert len(build_report(study)["provenance"]["dirty"]) == 2


def test_the_build_script_watches_the_code_provenance_calls_the_code() -> None:
    """build.rs's dirty flag for a wheel and provenance's for a checkout read the same files."""
    text = (Path(__file__).parents[1] / "build.rs").read_text()
    listed = re.search(r"const CODE: \[&str; \d+\] = \[(.*?)\];", text, re.S)
    assert listed is not None, "build.rs has no CODE list"
    assert tuple(re.findall(r'"([^"]+)"', listed[1])) == provenance.CODE
