"""docs/method.md is the method of record: every section the code cites exists there.

Docstrings and comments in ``service/`` and ``ingest/`` cite the method as
``docs/method.md §N`` (also ``§N.M``, ranges ``§1-2`` / ``§5–6`` and lists
``§3, §6``). Each cited section must be a heading of docs/method.md, and no
file may point at the method under any other name or path.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
METHOD_DOC = ROOT / "docs" / "method.md"
PACKAGES = ("service", "ingest")
DOC_PATH = "docs/method.md"

_NUM = r"\d+(?:\.\d+)?"
_ITEM = rf"§{_NUM}(?:\s*[-–]\s*{_NUM})?"
CITATION = re.compile(rf"docs/method\.md\s+({_ITEM}(?:\s*,\s*{_ITEM})*)(?::\s*\"([^\"]+)\")?")
"""``docs/method.md`` then one or more section items (the path may end a line, the § start the next)."""

ANY_METHOD_FILE = re.compile(r"[\w./-]*method\.md", re.IGNORECASE)
HEADING = re.compile(r"^#{2,6}\s+(\d+(?:\.\d+)*)\.?\s", re.MULTILINE)


def _sections(item: str) -> list[str]:
    """Section numbers of one citation item: ``§5`` -> 5; ``§4-6`` -> 4, 5, 6; ``§8.2`` -> 8.2."""
    body = item.lstrip("§")
    parts = [p.strip() for p in re.split(r"[-–]", body)]
    if len(parts) == 1:
        return parts
    lo, hi = parts
    if "." in lo or "." in hi:  # a range of subsections: both ends must exist
        return [lo, hi]
    return [str(n) for n in range(int(lo), int(hi) + 1)]


def cited_sections(text: str) -> list[tuple[str, str | None]]:
    """Every ``(section, quoted text or None)`` that ``text`` cites in docs/method.md."""
    out: list[tuple[str, str | None]] = []
    for match in CITATION.finditer(text):
        for item in re.findall(_ITEM, match.group(1)):
            out += [(s, match.group(2)) for s in _sections(item)]
    return out


def headings(doc: str) -> dict[str, str]:
    """Section number -> the text of that section (up to the next heading of any level)."""
    marks = list(HEADING.finditer(doc))
    out = {}
    for here, nxt in zip(marks, marks[1:] + [None], strict=True):
        end = nxt.start() if nxt is not None else len(doc)
        out[here.group(1)] = doc[here.start() : end]
    return out


def _sources() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))


def _rel(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


# --------------------------------------------------------------------------- the parser itself


@pytest.mark.parametrize(
    ("text", "want"),
    [
        ("(docs/method.md §5)", ["5"]),
        ("the index (docs/method.md §1-2).", ["1", "2"]),
        ("snapshots (docs/method.md §4-6)", ["4", "5", "6"]),
        ("records (docs/method.md §5–6)", ["5", "6"]),
        ("coordinates (docs/method.md §3, §6).", ["3", "6"]),
        ("as docs/method.md §4.", ["4"]),
        ("the subsection docs/method.md §8.2 says", ["8.2"]),
        ("aggregates of docs/method.md\n§8 over the minutes", ["8"]),
        ("see method.md §5 (no docs/ path) and §7 of RFC 9110", []),
    ],
)
def test_citations_are_read_in_every_form_the_code_uses(text: str, want: list[str]) -> None:
    assert [s for s, _ in cited_sections(text)] == want


def test_headings_are_read_with_their_subsections() -> None:
    doc = "# Title\n\n## 1. One\nbody\n### 1.2 Sub\nmore\n## 12. Twelve\n"
    got = headings(doc)
    assert sorted(got) == ["1", "1.2", "12"]
    assert "more" in got["1.2"] and "more" not in got["1"]


# --------------------------------------------------------------------------- the doc and the code


def test_the_method_doc_keeps_sections_1_to_12_in_order() -> None:
    doc = METHOD_DOC.read_text(encoding="utf-8")
    top = re.findall(r"^## (\d+)\. \S", doc, re.MULTILINE)
    assert top == [str(n) for n in range(1, 13)]


def test_every_cited_section_exists_in_the_method_doc() -> None:
    sections = headings(METHOD_DOC.read_text(encoding="utf-8"))
    cited: dict[str, list[str]] = {}
    missing = []
    for path in _sources():
        for section, quote in cited_sections(path.read_text(encoding="utf-8")):
            cited.setdefault(section, []).append(_rel(path))
            if section not in sections:
                missing.append(f"{_rel(path)}: §{section} is not a heading of {DOC_PATH}")
            elif quote is not None and " ".join(quote.split()) not in " ".join(sections[section].split()):
                missing.append(f"{_rel(path)}: §{section} does not say {quote!r}")
    assert not missing, "\n".join(missing)
    # The code cites the method widely: a scan that finds (almost) nothing is a broken scan.
    assert len(cited) >= 8, f"only sections {sorted(cited)} are cited: are the citations written as {DOC_PATH} §N?"


def test_no_file_cites_the_method_under_another_name() -> None:
    wrong = []
    for path in _sources():
        for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
            for match in ANY_METHOD_FILE.finditer(line):
                if match.group(0) != DOC_PATH:
                    wrong.append(f"{_rel(path)}:{lineno}: {match.group(0)!r} (cite {DOC_PATH} §N)")
    assert not wrong, "\n".join(wrong)
