"""The package's layers import in one direction only: kernel ← rl ← study ← cli, no modules
import each other in a cycle, inside a layer either, and a method imports no run configuration.

Every ``import`` in every module counts, read from the source with ``ast`` rather than from
what happens to be loaded: those inside functions too (a lazy import is still a dependency),
and those under ``if TYPE_CHECKING:`` (an annotation's import is still a loop to a reader).
"""

from __future__ import annotations

import ast
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "python" / "fgsf"
RANK = {"kernel": 0, "rl": 1, "study": 2, "cli": 3}


def layer(module: str) -> str:
    """``fgsf.rl.sac`` → rl; ``fgsf.cli`` → cli; ``fgsf``, ``fgsf.kernels``, ... → kernel."""
    parts = module.split(".")
    if len(parts) > 1 and parts[1] in ("rl", "study", "cli"):
        return parts[1]
    return "kernel"


def module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(path: Path) -> list[tuple[int, str]]:
    """(line, module) of every fgsf module ``path`` imports."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            # `from fgsf import x` may name a submodule: count it as `fgsf.x`.
            base = node.module
            found += [
                (node.lineno, f"{base}.{a.name}" if base == "fgsf" else base) for a in node.names
            ]
    return [(line, m) for line, m in found if m == "fgsf" or m.startswith("fgsf.")]


MODULES = sorted(PACKAGE.rglob("*.py"))
# The compiled kernel counts as a module of its own (by its stub): `from fgsf import _native`
# imports it, not the package that contains it.
NAMES = {module_name(p) for p in [*MODULES, *PACKAGE.rglob("*.pyi")]}


def edges(path: Path) -> set[str]:
    """The package's modules that ``path`` imports (``from fgsf.rl import x`` names the module
    ``fgsf.rl.x`` where there is one), ``if TYPE_CHECKING:`` blocks and functions included."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                found.add(sub if sub in NAMES else node.module)
    return found & NAMES


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of ``graph`` (module → modules it imports), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return [*path[path.index(nxt) :], nxt]
            if nxt not in state and (cycle := visit(nxt)) is not None:
                return cycle
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)) is not None:
            return cycle
    return None


def test_no_module_imports_another_in_a_cycle() -> None:
    graph = {module_name(p): edges(p) for p in MODULES}
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle: " + " → ".join(cycle or [])


def test_the_cycle_check_sees_a_cycle(tmp_path: Path) -> None:
    """Not vacuous: a → b → c → a is found; an import under TYPE_CHECKING is an edge, and so
    is a lazy one (the config's of dm-control's task list through fgsf.rl.envs)."""
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None
    annotated = tmp_path / "annotated.py"
    annotated.write_text(
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n    from fgsf.rl.config import TrainConfig\n"
    )
    assert edges(annotated) == {"fgsf.rl.config"}
    assert "fgsf.rl.envs" in edges(PACKAGE / "rl" / "config.py")


def test_no_method_imports_the_run_configuration() -> None:
    """A method is read without the whole configuration: it gets its settings and the run's
    seed and sizes (fgsf.rl.methods.RunContext), and the config composes the methods'."""
    methods = sorted((PACKAGE / "rl" / "methods").glob("*.py"))
    assert len(methods) >= 8, "the methods package was not found"
    config = [module_name(p) for p in methods if "fgsf.rl.config" in edges(p)]
    assert not config, f"{config} import fgsf.rl.config"


def test_every_module_is_in_a_layer() -> None:
    assert {layer(module_name(p)) for p in MODULES} == set(RANK)
    assert len(MODULES) > 20, "the package was not found"


@pytest.mark.parametrize("path", MODULES, ids=lambda p: module_name(p))
def test_imports_point_down(path: Path) -> None:
    me = layer(module_name(path))
    upward = [
        f"line {line}: {m} ({layer(m)})" for line, m in imports(path) if RANK[layer(m)] > RANK[me]
    ]
    assert not upward, f"{module_name(path)} ({me}) imports upward: {upward}"


def test_the_checker_sees_an_upward_import(tmp_path: Path) -> None:
    """The check is not vacuous: an rl module importing the study layer is caught."""
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from fgsf.study import runner\n    import fgsf.cli\n")
    found = [(m, layer(m)) for _, m in imports(bad)]
    assert found == [("fgsf.study", "study"), ("fgsf.cli", "cli")]


def test_requires_python_is_what_ci_runs() -> None:
    """``requires-python`` is honest: this interpreter satisfies it, and CI (``CI`` set) runs
    the oldest version it claims, so that version is the one tested."""
    text = (PACKAGE.parents[1] / "pyproject.toml").read_text()
    match = re.search(r'requires-python\s*=\s*">=(\d+)\.(\d+)"', text)
    assert match, "requires-python must read >=X.Y"
    oldest = (int(match[1]), int(match[2]))
    assert sys.version_info[:2] >= oldest
    if os.environ.get("CI"):
        assert sys.version_info[:2] == oldest, f"CI runs {sys.version_info[:2]}, claims {oldest}"


def test_the_kernel_loads_without_the_harness() -> None:
    """``import fgsf`` (the kernel wheel's API) pulls in none of the harness's dependencies
    beyond what numpy and torch load themselves: numpy and torch are all ``scrub_`` needs."""
    code = (
        "import sys, numpy, torch; before = set(sys.modules); import fgsf; "
        "new = {m.split('.')[0] for m in set(sys.modules) - before}; "
        "print(sorted(new & {'dm_control', 'mujoco', 'scipy', 'matplotlib', 'tqdm', "
        "'tensorboard', 'ray'}))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
