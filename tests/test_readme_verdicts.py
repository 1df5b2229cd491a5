"""Every verdict comes from the report: each committed study README's generated blocks are what
``fgsf report`` renders now, and no sentence of any committed README says more than its p."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import pytest

from conftest import run_cli
from fgsf.study import readme

REPO = Path(__file__).resolve().parents[1]
STUDIES = sorted(p.parent for p in (REPO / "results").glob("*/README.md"))
READMES = [REPO / "README.md", *(s / readme.README for s in STUDIES)]

# Words that compare two arms; at p > 0.05 a sentence names the verdict instead.
COMPARISON = re.compile(
    r"\b(above|below|beats?|beaten|better|worse|higher|lower|faster|slower|the same|holds|"
    r"differs?|exceeds?|outperforms?)\b",
    re.IGNORECASE,
)
# The verdicts' own names, which say what a p allows, and quotations (of the thesis, or of what
# a README once said), which are not the README's own claims.
VERDICT_NAMES = re.compile(
    r"cannot be told|does not hold|is not refuted|\"[^\"]{0,300}\"|“[^”]{0,300}”"
)
P_VALUE = re.compile(r"\bp\s*(?:=|≤|<|≈)?\s*(\d*\.\d+|\d+)(?![\d/])")
NUMBER = re.compile(r"\d*\.\d+|\d+")
SENTENCE_END = re.compile(r"(?<=[.!?])\s+(?=[A-Z*(`\[])")


def _prose(text: str) -> str:
    """``text`` without its generated blocks, code and comments: what a person wrote."""
    for b in reversed(readme.blocks(text)):
        text = text[: b.start] + text[b.end :]
    text = re.sub(r"```.*?```", "", text, flags=re.DOTALL)
    return re.sub(r"<!--.*?-->", "", text, flags=re.DOTALL)


def units(text: str) -> list[tuple[str, list[float], bool]]:
    """Each sentence of prose and each table row of ``text``: its text, every p it gives (in
    the words ``p = x``, or in a table's column headed p), and whether it is a table row."""
    out: list[tuple[str, list[float], bool]] = []
    p_columns: list[int] = []
    paragraph: list[str] = []

    def close_paragraph() -> None:
        for sentence in SENTENCE_END.split(" ".join(paragraph)):
            if sentence.strip():
                ps = [float(x) for x in P_VALUE.findall(sentence)]
                out.append((sentence, [p for p in ps if p <= 1], False))
        paragraph.clear()

    lines = _prose(text).splitlines()
    for i, line in enumerate(lines):
        if line.startswith("|"):
            close_paragraph()
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if i + 1 < len(lines) and re.match(r"^\|[\s:|-]+\|$", lines[i + 1].strip()):
                p_columns = [j for j, c in enumerate(cells) if re.match(r"^p\b(?!\()", c)]
                continue
            if re.match(r"^[\s:|-]+$", line):
                continue
            ps = [float(x) for x in P_VALUE.findall(line)]
            ps += [float(x) for j in p_columns if j < len(cells) for x in NUMBER.findall(cells[j])]
            out.append((line, [p for p in ps if p <= 1], True))
        elif not line.strip() or line.startswith("#"):
            close_paragraph()
        else:
            if re.match(r"^\s*([-*]|\d+\.)\s", line):  # a list item begins its own sentence
                close_paragraph()
            paragraph.append(line.strip())
    close_paragraph()
    return out


def overclaims(text: str) -> list[str]:
    """The sentences and rows that give a p above 0.05 and compare all the same. A sentence of
    clauses (split at semicolons) passes where every clause that compares gives its own p, each
    at most 0.05."""
    found = []
    for unit, ps, row in units(text):
        if not any(p > 0.05 for p in ps):
            continue
        clauses = [unit] if row else unit.split(";")
        for clause in clauses:
            words = COMPARISON.findall(VERDICT_NAMES.sub("", clause))
            own = [float(x) for x in P_VALUE.findall(clause)]
            if words and (row or not own or any(p > 0.05 for p in own)):
                found.append(f"{words[0]!r} at p {max(ps):g}: {unit.strip()[:160]}")
                break
    return found


def test_the_check_finds_comparisons_at_a_p_that_does_not_allow_them() -> None:
    bad = [
        "FGSF's curve area is below SAC's in both seeds (p = 0.167).",
        "| question | answer | p |\n|---|---|---|\n| FGSF? | above SAC | 0.15 |",
        "SB3's SAC beat it, p 0.10.",
        "The two give the same curve; p = 0.5 there.",
    ]
    good = [
        "FGSF cannot be told from SAC (p = 0.167, the smallest 2 seeds allow).",
        "Below SAC in curve area (p = 0.016); final return cannot be told (p = 0.18).",
        "| question | answer | p |\n|---|---|---|\n| primed? | below unprimed SAC | 0.05 |",
        "The claimed +200 does not hold (p = 0.05), and FGSF cannot be told (p = 0.35).",
    ]
    assert all(overclaims(t) for t in bad), [t for t in bad if not overclaims(t)]
    assert not any(overclaims(t) for t in good), [overclaims(t) for t in good]


@pytest.mark.parametrize("path", READMES, ids=lambda p: str(p.relative_to(REPO)))
def test_no_committed_readme_compares_where_its_p_does_not_allow_it(path: Path) -> None:
    assert overclaims(path.read_text()) == []


@pytest.mark.slow
@pytest.mark.parametrize("study", STUDIES, ids=lambda p: p.name)
def test_every_committed_readme_block_is_what_the_report_renders(study: Path) -> None:
    text = (study / readme.README).read_text()
    assert readme.blocks(text), f"{study}: no generated block of verdicts"
    assert readme.check(study / readme.README) == []


def test_report_writes_the_block_and_check_fails_on_an_edit(tmp_path: Path) -> None:
    """On a copy of a committed study: an edit inside a block fails --check by name, writing
    nothing; fgsf report writes it back; a block left open is refused."""
    study = tmp_path / "priming"
    shutil.copytree(REPO / "results" / "priming", study)
    path = study / readme.README
    text = path.read_text()
    b = readme.blocks(text)[0]
    body = text[b.start : b.end].replace("cannot be told", "differs", 1)
    path.write_text(text[: b.start] + body + text[b.end :])
    report = (study / "report.md").read_bytes()
    checked = run_cli("report", str(study), "--check")
    assert checked.returncode == 1 and f"{path}:{b.line}: the block reading" in checked.stderr
    assert (study / "report.md").read_bytes() == report  # --check writes nothing
    written = run_cli("report", str(study))
    assert written.returncode == 0 and "1 block rewritten" in written.stdout
    assert path.read_text() == text
    assert run_cli("report", str(study), "--check").returncode == 0
    path.write_text(text[: b.end])  # the closing marker cut off
    broken = run_cli("report", str(study), "--check")
    assert broken.returncode == 2 and "is not closed" in broken.stderr
