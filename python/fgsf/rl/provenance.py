"""What made a run: the code, the libraries and the machine, in the run's ``provenance.json``.

A run records one entry when it starts and one more each time a resume has restored it and has
steps to train (``from_step`` says where that part began), so a run resumed by other code, or on
another CPU, says so; a resume that fails, or trains nothing, leaves no entry of a part not made.
The git commit is that of the checkout the ``fgsf`` package is imported from (an editable
install), with ``dirty`` when its code differs from the commit; for an installed wheel it is
the commit the wheel was built from (``build.rs``), and ``null`` for one built outside a
checkout. ``built_from`` is always the extension's build commit: in an editable install it
says whether the Rust kernels were rebuilt since the Python changed.
Nothing here is a path of the machine.
"""

from __future__ import annotations

import json
import platform
import subprocess
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fgsf import _native
from fgsf.rl import layout

__all__ = ["collect", "dirty", "read", "record", "signature"]

# The files of a checkout that make the code (results/ and docs/ do not).
CODE = ("python", "rust", "build.rs", "Cargo.toml", "Cargo.lock", "pyproject.toml")


def _version(package: str) -> str | None:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return None


def _git(root: Path, *args: str) -> str | None:
    try:
        done = subprocess.run(
            ["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    return done.stdout.strip() if done.returncode == 0 else None


def _built_from() -> str | None:
    """The commit the Rust extension was built from, ``+dirty`` where its code had changed."""
    if _native.BUILD_COMMIT is None:
        return None
    return _native.BUILD_COMMIT + ("+dirty" if _native.BUILD_DIRTY else "")


def _code() -> dict[str, Any]:
    """The commit of the checkout whose ``python/fgsf`` is the imported package, or else the
    one the installed package was built from."""
    package = Path(__file__).resolve().parents[1]
    top = _git(package, "rev-parse", "--show-toplevel")
    if top is None or (Path(top) / "python" / "fgsf").resolve() != package:
        return {"commit": _native.BUILD_COMMIT, "dirty": _native.BUILD_DIRTY}
    changed = _git(Path(top), "status", "--porcelain", "--untracked-files=no", "--", *CODE)
    return {"commit": _git(Path(top), "rev-parse", "HEAD"), "dirty": bool(changed)}


def _cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def collect(task: str = "") -> dict[str, Any]:
    """This process's code, libraries and machine; for a Gymnasium task, Gymnasium's version
    too (a suite task's entries stay as they were)."""
    gym = {"gymnasium": _version("gymnasium")} if task.startswith("gym:") else {}
    return {
        "fgsf": _version("fgsf"),
        **_code(),
        "built_from": _built_from(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "mujoco": _version("mujoco"),
        "dm_control": _version("dm-control"),
        **gym,
        "cpu": _cpu(),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "torch_threads": torch.get_num_threads(),
        "cuda": torch.cuda.get_device_name() if torch.cuda.is_available() else None,
    }


def read(run_dir: Path) -> list[dict[str, Any]]:
    """The run's entries, oldest first ([] for a run made before fgsf recorded them)."""
    path = run_dir / layout.PROVENANCE
    return list(json.loads(path.read_text())) if path.exists() else []


def record(run_dir: Path, from_step: int, task: str, rebuilt: dict[str, Any] | None = None) -> None:
    """Appends this process's entry for the part of the run of ``task`` that starts at
    ``from_step``; ``rebuilt``: what rebuilding its replay from the portable state found."""
    entry = {"from_step": from_step, **collect(task)}
    if rebuilt is not None:
        entry["rebuilt_from_portable"] = rebuilt
    entries = read(run_dir) + [entry]
    path = run_dir / layout.PROVENANCE
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(entries, indent=2))
    tmp.replace(path)


def signature(entry: dict[str, Any]) -> dict[str, str]:
    """What of an entry can make two runs' numbers differ, by kind, as a report lists them: the
    fgsf version with its commit (``+dirty`` where changed), the extension's build, the Python,
    the libraries, torch's thread count (it orders the float sums) and the CPU with torch's
    capability on it."""
    commit, built = entry.get("commit"), entry.get("built_from")
    code = f"fgsf {entry.get('fgsf')}"
    if commit:
        code += f" @ {commit[:10]}{'+dirty' if entry.get('dirty') else ''}"
    build = "outside a checkout"
    if built:
        head, _, tail = built.partition("+")
        build = f"from {head[:10]}" + (f"+{tail}" if tail else "")
    libraries = ["torch", "numpy", "mujoco", "dm_control"]
    if "gymnasium" in entry:  # a Gymnasium task's
        libraries.append("gymnasium")
    machine = f"{entry.get('cpu')} ({entry.get('cpu_capability')})"
    if entry.get("cuda"):
        machine += f", {entry['cuda']}"
    return {
        "code": code,
        "build": build,
        "python": str(entry.get("python")),
        "libraries": ", ".join(f"{lib} {entry.get(lib)}" for lib in libraries),
        "threads": str(entry.get("torch_threads")),
        "machine": machine,
    }


def dirty(entry: dict[str, Any]) -> bool:
    """Whether the entry's code, or its extension's, differed from the commit it names: then
    the commit alone does not give back the code that made the part."""
    return bool(entry.get("dirty")) or str(entry.get("built_from") or "").endswith("+dirty")
