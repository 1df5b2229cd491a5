"""mkdocs hooks: the reference pages made from the code, and the pages that live beside it.

Generated at every build, so they cannot drift from what they describe:

- ``reference/train.md``: the settings every run has (``TrainConfig``'s fields, help, defaults);
- ``reference/methods.md``: the method registry, each method's settings and its columns;
- ``reference/studies.md``: the built-in study specs;
- ``reference/metrics.md``: the ``metrics.csv`` schema.

Taken as they are from the repository: ``benches/README.md`` (the benchmarks page) and each
``results/NAME/`` study's README, report and figures. ``tests/test_docs.py`` checks what the
generated pages hold.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def _cell(value: object) -> str:
    text = "none" if value is None else str(value)
    return text.replace("|", "\\|").replace("\n", " ")


def _table(header: list[str], rows: list[list[object]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(_cell(c) for c in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def _flag(name: str) -> str:
    return "`--" + name.replace("_", "-") + "`"


def train_page() -> str:
    from fgsf.rl.config import TrainConfig

    fields = [f for f in dataclasses.fields(TrainConfig) if f.name != "options"]
    rows = [[_flag(f.name), f"`{f.default!r}`", f.metadata["help"]] for f in fields]
    return (
        "# `fgsf train` settings\n\n"
        "The settings every run has: the fields of `fgsf.rl.config.TrainConfig`, each an "
        "`fgsf train` flag (and a study override of the same name). A method's own settings "
        "are on the [methods page](methods.md). Generated from the code.\n\n"
        + _table(["flag", "default", "meaning"], rows)
    )


def methods_page() -> str:
    from fgsf.rl import methods
    from fgsf.rl.options import settings_of

    out = [
        "# Methods\n",
        "Every registered method (`--method NAME`), its settings (flags, study settings and "
        "`config.json`'s `options`) and the columns it adds to `metrics.csv`. Generated from "
        "the method registry (`fgsf.rl.methods`); `--method a+b` composes two.\n",
    ]
    for name in methods.names():
        m = methods.get(name)
        out.append(f"## `{name}`\n\n{m.description}.\n")
        settings = settings_of(m.options)
        if settings:
            out.append(
                _table(
                    ["flag", "default", "meaning"],
                    [[_flag(s.name), f"`{s.default!r}`", s.help] for s in settings],
                )
            )
        else:
            out.append("No settings of its own.\n")
        if m.columns:
            cols = ", ".join(f"`{c}`" for c in m.columns)
            out.append(f"Records: {cols} ([metrics](metrics.md#method-columns)).\n")
    return "\n".join(out)


def studies_page() -> str:
    from fgsf.study.spec import BUILTIN

    out = [
        "# Built-in studies\n",
        "`fgsf study NAME --out DIR` runs one; `--dry-run` lists its runs with their time "
        "and memory. Generated from `fgsf.study.spec.BUILTIN`.\n",
    ]
    for name, study in BUILTIN.items():
        runs = len(study.runs(Path("/study")))
        rows: list[list[object]] = [
            ["methods", ", ".join(study.methods)],
            ["tasks", ", ".join(study.tasks)],
            ["seeds", ", ".join(map(str, study.seeds))],
            ["steps", f"{study.steps:,}"],
            ["runs", runs],
        ]
        rows += [[f"grid `{k}`", ", ".join(map(str, v))] for k, v in study.grid.items()]
        rows += [[f"override `{k}`", v] for k, v in study.overrides.items()]
        rows += [
            [f"arm `{a.label}`", f"{', '.join(a.methods)}: {_settings(a.settings)}"]
            for a in study.arms
        ]
        out.append(f"## `{name}`\n\n{study.description}.\n")
        out.append(_table(["axis", "value"], rows))
    return "\n".join(out)


def _settings(settings: dict[str, Any]) -> str:
    return ", ".join(f"{k} = {v}" for k, v in settings.items()) or "–"


def metrics_page() -> str:
    from fgsf.rl import methods
    from fgsf.rl.metrics import COLUMN_HELP

    own = [
        [f"`{col}`", name, meaning]
        for name in methods.names()
        for col, meaning in methods.get(name).columns.items()
    ]
    return (
        "# `metrics.csv`\n\n"
        "One row every `--log-every` environment steps (and during priming, rows with "
        "`priming` = 1). The schema is open: a row holds what was recorded for it by name, the "
        "columns every run records first, then the method's own in the order first recorded; "
        "a name first recorded after some rows rewrites the file with that column, NaN in the "
        "earlier rows. The diagnostics draw their batches with their own generators, so "
        "logging more or less often never changes training. TensorBoard gets the same names. "
        "Generated from `fgsf.rl.metrics.COLUMN_HELP` and the method records.\n\n"
        "## Every run's columns\n\n"
        + _table(["column", "meaning"], [[f"`{c}`", m] for c, m in COLUMN_HELP.items()])
        + "\n## Method columns\n\n"
        + _table(["column", "method", "meaning"], own)
    )


GENERATED = {
    "reference/train.md": train_page,
    "reference/methods.md": methods_page,
    "reference/studies.md": studies_page,
    "reference/metrics.md": metrics_page,
}


def _beside() -> list[str]:
    """The repository's pages the site shows as they are: paths relative to the root."""
    paths = ["benches/README.md"]
    for study in sorted((ROOT / "results").glob("*/README.md")):
        d = study.parent
        paths += [str(p.relative_to(ROOT)) for p in (study, d / "report.md") if p.exists()]
        paths += [str(p.relative_to(ROOT)) for p in sorted(d.rglob("*.png"))]  # sb3/ too
    return paths


def on_files(files: Any, config: Any) -> Any:
    from mkdocs.structure.files import File

    for uri, page in GENERATED.items():
        files.append(File.generated(config, uri, content=page()))
    for path in _beside():
        files.append(
            File(path, str(ROOT), config["site_dir"], config["use_directory_urls"])
        )
    return files
