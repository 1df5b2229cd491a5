"""Every run records the code and machine that made it, part by part, and no path of the
machine; a study's report lists them and says when its runs mix them."""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

import pytest
import torch

import fgsf
from conftest import run_cli
from fgsf import _native
from fgsf.rl import layout, provenance
from fgsf.rl.config import to_flags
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
    assert made["mixed"] == [] and made["unrecorded"] == 0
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
    assert made["unrecorded"] == 1 and "unrecorded" in made["mixed"]
    other.unlink()
    assert "provenance" not in build_report(study)  # a study of old runs reads as it did


def test_the_build_script_watches_the_code_provenance_calls_the_code() -> None:
    """build.rs's dirty flag for a wheel and provenance's for a checkout read the same files."""
    text = (Path(__file__).parents[1] / "build.rs").read_text()
    listed = re.search(r"const CODE: \[&str; \d+\] = \[(.*?)\];", text, re.S)
    assert listed is not None, "build.rs has no CODE list"
    assert tuple(re.findall(r'"([^"]+)"', listed[1])) == provenance.CODE
