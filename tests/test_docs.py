"""The docs are checked, not trusted: every command block is run here or says why not, the
generated reference pages hold everything they describe, and the examples run as written.

CI also builds the site with ``mkdocs build --strict`` (no broken link, no missing reference).
"""

from __future__ import annotations

import importlib.util
import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import run_cli

ROOT = Path(__file__).resolve().parents[1]
# What the site shows (docs/, and the pages its hooks take from the repository) and the README.
PAGES = sorted(
    [ROOT / "README.md", ROOT / "benches" / "README.md"]
    + list((ROOT / "docs").rglob("*.md"))
    + list((ROOT / "results").glob("*/README.md"))
)
COMMANDS = {"", "bash", "sh", "shell", "console"}  # fence languages of command blocks
FENCE = re.compile(r"^```(\S*)\n(.*?)^```", re.M | re.S)
MARK = re.compile(r"<!-- (run|not run: (?P<why>.+?)) -->\s*$")


def _hooks():
    spec = importlib.util.spec_from_file_location("docs_hooks", ROOT / "docs" / "hooks.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _blocks() -> list[tuple[Path, int, str, str | None]]:
    """Every command block: (page, line, text, its mark: "run", a reason, or None)."""
    found = []
    for page in PAGES:
        text = page.read_text()
        for m in FENCE.finditer(text):
            if m.group(1) not in COMMANDS:
                continue
            before = text[: m.start()].rstrip("\n").rsplit("\n", 1)[-1]
            mark = MARK.search(before)
            label = None if mark is None else ("run" if mark.group(1) == "run" else mark["why"])
            found.append((page, text[: m.start()].count("\n") + 1, m.group(2), label))
    return found


def test_every_command_block_is_run_or_says_why_not() -> None:
    blocks = _blocks()
    assert len(blocks) >= 10  # the parser sees the blocks
    unmarked = [f"{p.relative_to(ROOT)}:{line}" for p, line, _, mark in blocks if mark is None]
    assert not unmarked, f"command blocks with neither <!-- run --> nor a reason: {unmarked}"


RUN = [(p, line, text) for p, line, text, mark in _blocks() if mark == "run"]


@pytest.mark.parametrize(
    ("page", "line", "block"), RUN, ids=[f"{p.name}:{line}" for p, line, _ in RUN]
)
def test_a_command_block_marked_run_runs(page: Path, line: int, block: str, tmp_path) -> None:
    for command in block.strip().splitlines():
        args = shlex.split(command, comments=True)
        assert args[0] == "fgsf", f"{page.name}:{line}: only fgsf commands are run here"
        result = run_cli(*args[1:], cwd=tmp_path)
        assert result.returncode == 0, f"{page.name}:{line}: {command}\n{result.stderr}"


@pytest.mark.slow
def test_the_readme_quick_start_trains(tmp_path: Path) -> None:
    readme = (ROOT / "README.md").read_text()
    command = readme.split("## Quick start", 1)[1].split("```bash\n", 1)[1].split("\n", 1)[0]
    train = command.split("&& ", 1)[1]  # the install is what the tests run in
    args = shlex.split(train.replace("--steps 4000", "--steps 1500"))
    assert args[:2] == ["fgsf", "train"] and "--steps" in args
    result = run_cli(*args[1:], cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    summary = json.loads((tmp_path / "runs/cartpole-balance/fgsf/seed0/summary.json").read_text())
    assert summary["steps"] == 1500


def test_the_own_loop_example_runs() -> None:
    result = subprocess.run(
        [sys.executable, str(ROOT / "docs" / "examples" / "own_loop.py")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.count("median noise std") == 4


@pytest.mark.slow
def test_the_gymnasium_sac_example_runs_with_fgsf_in_five_lines() -> None:
    """docs/examples/sac_pendulum.py: five lines carry FGSF, and it trains (a few hundred
    steps, scrubbing both networks every 10 updates)."""
    path = ROOT / "docs" / "examples" / "sac_pendulum.py"
    marked = [ln for ln in path.read_text().splitlines() if ln.rstrip().endswith("# FGSF")]
    assert len(marked) == 5
    result = subprocess.run(
        [sys.executable, str(path), "--steps", "1000", "--learning-starts", "800"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    assert "step 1000: mean return of the last 5 episodes" in result.stdout
    assert result.stderr == ""


def test_the_generated_pages_hold_every_method_setting_study_and_column() -> None:
    from fgsf.rl import methods
    from fgsf.rl.config import TrainConfig
    from fgsf.rl.metrics import COLUMNS
    from fgsf.rl.options import settings_of
    from fgsf.study.spec import BUILTIN

    hooks = _hooks()
    page = hooks.methods_page()
    for name in methods.names():
        assert f"## `{name}`" in page
        for s in settings_of(methods.get(name).options):
            assert (
                f"`--{s.name.replace('_', '-')}` | `{s.default!r}` | {hooks._cell(s.help)}" in page
            )
    train = hooks.train_page()
    for f in TrainConfig.__dataclass_fields__.values():
        if f.name != "options":
            assert f"`--{f.name.replace('_', '-')}` | `{f.default!r}`" in train
    studies = hooks.studies_page()
    assert all(f"## `{name}`" in studies for name in BUILTIN)
    assert "| runs | 72 |" in studies  # the dose study's count, as the spec expands it
    metrics = hooks.metrics_page()
    assert all(f"| `{c}` |" in metrics for c in COLUMNS)
    assert all(
        f"| `{c}` | {m} |" in metrics for m in methods.names() for c in methods.get(m).columns
    )
