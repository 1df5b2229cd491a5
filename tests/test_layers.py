"""The package's layers import in one direction only: kernel ← rl ← study ← cli, and no
modules import each other in a cycle, inside a layer either.

Every ``import`` in every module counts, those inside functions too (a lazy import is still a
dependency), read from the source with ``ast`` rather than from what happens to be loaded; only
``if TYPE_CHECKING:`` blocks, which never run, are left out of the cycle check.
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
NAMES = {module_name(p) for p in MODULES}


def _type_checking_only(tree: ast.AST) -> set[ast.AST]:
    """The import nodes inside ``if TYPE_CHECKING:`` blocks."""
    skipped: set[ast.AST] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and ast.unparse(node.test).endswith("TYPE_CHECKING"):
            for child in node.body:
                skipped |= set(ast.walk(child))
    return skipped


def runtime_edges(path: Path) -> set[str]:
    """The package's modules that ``path`` imports when it runs (``from fgsf.rl import x``
    names the module ``fgsf.rl.x`` where there is one), TYPE_CHECKING blocks aside."""
    tree = ast.parse(path.read_text(), str(path))
    skipped = _type_checking_only(tree)
    found: set[str] = set()
    for node in ast.walk(tree):
        if node in skipped:
            continue
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                found.add(sub if sub in NAMES else node.module)
    me = module_name(path)
    return {m for m in found if m in NAMES and m != me and not me.startswith(m + ".")}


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
    graph = {module_name(p): runtime_edges(p) for p in MODULES}
    assert find_cycle(graph) is None, " → ".join(find_cycle(graph) or [])


def test_the_cycle_check_sees_a_cycle() -> None:
    """Not vacuous: a → b → c → a is found; an import under TYPE_CHECKING (the interventions'
    of the config, for annotations) is no edge, a lazy one (the config's of dm-control's
    task list through fgsf.rl.envs) is."""
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None
    interventions = PACKAGE / "rl" / "methods" / "base.py"
    assert "fgsf.rl.config" in {m for _, m in imports(interventions)}
    assert "fgsf.rl.config" not in runtime_edges(interventions)
    assert "fgsf.rl.envs" in runtime_edges(PACKAGE / "rl" / "config.py")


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
