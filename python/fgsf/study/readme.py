"""The blocks of a study's README that ``fgsf report`` writes: its verdicts, never retyped.

A block is opened by a marker that says what to read, and closed by another::

    <!-- fgsf report: verdicts [--at STEP [--lost]] -->
    ...
    <!-- end of what fgsf report writes: edits here fail fgsf report --check -->

Between them ``fgsf report STUDY`` writes the comparison table of the report the marker names
(the whole study, or every run as it stood at STEP, with ``--lost`` from the records under
``lost/``) and a line for each claim the study names; ``fgsf report STUDY --check`` renders
them again and names every block that differs. Prose outside the blocks interprets; the
numbers of a comparison come from here.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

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

    @property
    def reads(self) -> str:
        return (
            "the whole study"
            if self.at is None
            else f"--at {self.at:,}" + (" --lost" if self.lost else "")
        )


def _arguments(text: str, where: str) -> tuple[int | None, bool]:
    words = text.split()
    at, lost = None, False
    while words:
        word = words.pop(0)
        if word == "--at" and words and words[0].isdigit():
            at = int(words.pop(0))
        elif word == "--lost":
            lost = True
        else:
            raise ReadmeError(f"{where}: a block reads --at STEP and --lost, not {word!r}")
    if lost and at is None:
        raise ReadmeError(f"{where}: --lost reads records at a step: give --at STEP")
    return at, lost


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
        out += ["The claims the study names, each tested as written:", ""]
        out += [
            f"- {c['task']}, {c['arm']} against {c['reference']}, "
            f"{c['metric'].replace('_', ' ')}: {c['text']}"
            for c in claims
        ]
        out.append("")
    return "\n".join(out)


Build = Callable[[int | None, bool], dict[str, Any]]


def _rendered(text: str, where: str, build: Build) -> list[tuple[Block, str]]:
    reports: dict[tuple[int | None, bool], str] = {}
    out = []
    for b in blocks(text, where):
        if (b.at, b.lost) not in reports:
            reports[b.at, b.lost] = render_block(build(b.at, b.lost))
        out.append((b, reports[b.at, b.lost]))
    return out


def update(readme: Path, build: Build) -> int:
    """Writes every block of ``readme`` anew from ``build(at, lost)`` (a report); returns the
    number of blocks that changed. A README without blocks is left as it is."""
    text = readme.read_text()
    rendered = _rendered(text, str(readme), build)
    changed = sum(text[b.start : b.end] != body for b, body in rendered)
    for b, body in reversed(rendered):
        text = text[: b.start] + body + text[b.end :]
    if changed:
        readme.write_text(text)
    return changed


def check(readme: Path, build: Build) -> list[str]:
    """What differs between ``readme``'s blocks and what the report renders now, a line per
    block (empty: every block is as the report says)."""
    text = readme.read_text()
    stale = []
    for b, body in _rendered(text, str(readme), build):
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
