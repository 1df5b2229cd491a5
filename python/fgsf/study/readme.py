"""The blocks of a study's README that ``fgsf report`` writes: its verdicts, never retyped.

A block is opened by a marker that says what to read, and closed by another::

    <!-- fgsf report: verdicts [--at STEP [--lost]] [--with DIR ...] -->
    ...
    <!-- end of what fgsf report writes: edits here fail fgsf report --check -->

Between them ``fgsf report STUDY`` writes the comparison table of the report the marker names
(the whole study, or every run as it stood at STEP, with ``--lost`` from the records under
``lost/``) and a line for each claim the study names; ``fgsf report STUDY --check`` renders
them again and names every block that differs. Prose outside the blocks interprets; the
numbers of a comparison come from here.

A study whose arms were run as studies of their own beside another's (``results/priming-lam``:
three folders of FGSF runs, read against ``results/priming``) reads them with ``--with DIR``
(relative to STUDY): each folder of STUDY holding runs, and each DIR, is read with its variants
named ``FOLDER:VARIANT``; the rows are those of STUDY's own folders, against the reference and
pairs of STUDY's ``study.json``.
"""

from __future__ import annotations

import dataclasses
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fgsf.study.intervals import ALPHA

__all__ = ["Block", "ReadmeError", "blocks", "check", "render_block", "update"]

README = "README.md"
_OPEN = re.compile(r"<!-- fgsf report: verdicts(?P<args>[^>]*?) -->")
CLOSE = "<!-- end of what fgsf report writes: edits here fail fgsf report --check -->"


class ReadmeError(ValueError):
    """A README's block markers are unbalanced or name what the report cannot read."""


@dataclass(frozen=True)
class Block:
    """One block: where its body lies in the README's text, and what it reads."""

    start: int  # the body's first character (just after the opening marker's line)
    end: int  # the closing marker's first character
    line: int  # the opening marker's line, from 1
    at: int | None
    lost: bool
    beside: tuple[str, ...] = ()  # --with: studies read beside, relative to the study

    @property
    def reads(self) -> str:
        return (
            "the whole study"
            if self.at is None
            else f"--at {self.at:,}" + (" --lost" if self.lost else "")
        )


def _arguments(text: str, where: str) -> tuple[int | None, bool, tuple[str, ...]]:
    words = text.split()
    at, lost, beside = None, False, []
    while words:
        word = words.pop(0)
        if word == "--at" and words and words[0].isdigit():
            at = int(words.pop(0))
        elif word == "--lost":
            lost = True
        elif word == "--with" and words:
            beside.append(words.pop(0))
        else:
            raise ReadmeError(
                f"{where}: a block reads --at STEP, --lost and --with DIR, not {word!r}"
            )
    if lost and at is None:
        raise ReadmeError(f"{where}: --lost reads records at a step: give --at STEP")
    return at, lost, tuple(beside)


def blocks(text: str, where: str = README) -> list[Block]:
    """The blocks of README ``text`` in order; :class:`ReadmeError` for a marker left open,
    closed twice or naming what a block cannot read."""
    found, at = [], 0
    while (m := _OPEN.search(text, at)) is not None:
        line = text.count("\n", 0, m.start()) + 1
        body = text.index("\n", m.end()) + 1 if "\n" in text[m.end() :] else len(text)
        end = text.find(CLOSE, body)
        nested = _OPEN.search(text, body)
        if end < 0 or (nested is not None and nested.start() < end):
            raise ReadmeError(f"{where}:{line}: the block opened here is not closed by {CLOSE}")
        found.append(Block(body, end, line, *_arguments(m["args"], f"{where}:{line}")))
        at = end + len(CLOSE)
    if text.count(CLOSE) != len(found):
        raise ReadmeError(f"{where}: {text.count(CLOSE)} closing markers for {len(found)} blocks")
    return found


def render_block(report: dict[str, Any]) -> str:
    """The body of a block: the report's comparison table and a line per claim it tests."""
    from fgsf.study.report import comparison_table

    out = []
    if report["at"] is not None:
        out += [f"Every run as it stood at step {report['at']:,}.", ""]
    out += comparison_table(report["comparisons"])
    claims = [c for c in report["comparisons"] if c["claimed"] is not None]
    if claims:
        out += ["The differences the study's claims name, each tested as written:", ""]
        out += [f"- {_claim(c)}" for c in claims]
        out.append("")
    return "\n".join(out)


def _claim(c: dict[str, Any]) -> str:
    named = (
        f"{c['task']}, {c['arm']} − {c['reference']} = {c['claimed']:+g} in "
        f"{c['metric'].replace('_', ' ')}"
    )
    if not c["reference_learned"]:
        return f"{named}: not tested at this scale (the reference has not learned)"
    held = "does not hold" if c["claim_p"] <= ALPHA else "is not refuted"
    return f"{named}: {held} (p = {c['claim_p']:.3g}, {c['n']} against {c['m']} seeds)"


def report_of(root: Path, block: Block) -> dict[str, Any]:
    """What ``block`` of study ``root``'s README reads: the study's report, or with ``--with``
    its folders' comparisons beside the studies it names (module docstring)."""
    from fgsf.study.report import build_report

    if not block.beside:
        return build_report(root, block.at, lost=block.lost)
    return {"at": block.at, "comparisons": _comparisons_beside(root, block)}


def _comparisons_beside(root: Path, block: Block) -> list[dict[str, Any]]:
    from fgsf.study.report import _reading, comparisons
    from fgsf.study.results import RUNS, group_runs, load_study_dir

    def named(folder: Path) -> list[Any]:
        records = load_study_dir(folder, block.at, lost=block.lost)
        return [dataclasses.replace(r, variant=f"{folder.name}:{r.variant}") for r in records]

    own = sorted(d for d in root.iterdir() if (d / RUNS).is_dir())
    if not own:
        raise ReadmeError(f"{root}: --with reads the study's folders of runs, and it has none")
    records = [r for d in own for r in named(d)]
    records += [r for name in block.beside for r in named((root / name).resolve())]
    study_json = root / "study.json"
    study = json.loads(study_json.read_text()) if study_json.exists() else {}
    mine = tuple(f"{d.name}:" for d in own)
    return [
        c for c in comparisons(group_runs(records), *_reading(study)) if c["arm"].startswith(mine)
    ]


def _rendered(text: str, where: str, root: Path) -> list[tuple[Block, str]]:
    reports: dict[Block, str] = {}
    out = []
    for b in blocks(text, where):
        key = dataclasses.replace(b, start=0, end=0, line=0)
        if key not in reports:
            reports[key] = render_block(report_of(root, b))
        out.append((b, reports[key]))
    return out


def update(readme: Path) -> int:
    """Writes every block of ``readme`` (of the study in its folder) anew from what it reads;
    returns the number of blocks that changed. A README without blocks is left as it is."""
    text = readme.read_text()
    rendered = _rendered(text, str(readme), readme.parent)
    changed = sum(text[b.start : b.end] != body for b, body in rendered)
    for b, body in reversed(rendered):
        text = text[: b.start] + body + text[b.end :]
    if changed:
        readme.write_text(text)
    return changed


def check(readme: Path) -> list[str]:
    """What differs between ``readme``'s blocks and what the report renders now, a line per
    block (empty: every block is as the report says)."""
    text = readme.read_text()
    stale = []
    for b, body in _rendered(text, str(readme), readme.parent):
        if text[b.start : b.end] != body:
            have = text[b.start : b.end].splitlines()
            want = body.splitlines()
            first = next(
                (i for i, (x, y) in enumerate(zip(have, want)) if x != y), min(len(have), len(want))
            )
            stale.append(
                f"{readme}:{b.line}: the block reading {b.reads} differs from the report at its "
                f"line {first + 1}: {have[first] if first < len(have) else '(missing)'!r} where "
                f"the report gives {want[first] if first < len(want) else '(nothing)'!r}"
            )
    return stale
