"""The docs stay true to the code and to each other (docs/design.md §6):

* every code reference ``path.py:LINE (text)`` in the docs names an existing file whose line LINE
  contains ``text`` literally, so the walkthroughs stay correct as the code moves;
* every "docs/design.md §N" in a ``*.py`` or ``*.md`` file names a section that page has;
* every citation of a row of docs/deviations.md, ``docs/deviations.md: <place>`` (the docs) or
  ``README, "Deviations and readings": <place>`` (the code; README's section of that name points to
  the page), names a row of that table, and the docs cite the table in no other form;
* no file points at material outside the repository.
"""
import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
REF = re.compile(r"`?([\w./-]+\.py):(\d+)`? \(`?([^`)]+)`?\)")
PAGES = sorted((ROOT / "docs").glob("*.md")) + [ROOT / "README.md"]


def _refs():
    for page in PAGES:
        for m in REF.finditer(page.read_text()):
            yield page.name, m.group(1), int(m.group(2)), m.group(3)


def test_docs_have_references():
    walkthroughs = [p for p in PAGES if p.parent.name == "docs"]
    if not walkthroughs:
        pytest.skip("no docs/*.md yet")
    assert any(True for _ in _refs()), "the walkthroughs should point at code lines"


@pytest.mark.parametrize("page,path,line,text", list(_refs()) or [pytest.param("", "", 0, "", marks=pytest.mark.skip)])
def test_reference_resolves(page, path, line, text):
    file = ROOT / path
    assert file.is_file(), f"{page}: {path} does not exist"
    lines = file.read_text().splitlines()
    assert 1 <= line <= len(lines), f"{page}: {path} has {len(lines)} lines, not {line}"
    assert text in lines[line - 1], f"{page}: {path}:{line} is {lines[line - 1]!r}, which does not contain {text!r}"


# --------------------------------------------------------------------------------------------
# Citations between the project's own pages (docs/design.md §6)
# --------------------------------------------------------------------------------------------

SKIP_DIRS = {".git", ".venv", "venv", "__pycache__", ".pytest_cache", "runs", "node_modules"}


def _project_files(suffixes=None) -> list[Path]:
    """The repository's files (tracked and untracked, not ignored), or a walk of the tree without git."""
    try:
        out = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT,
                             capture_output=True, check=True, timeout=60).stdout.decode()
        files = [ROOT / name for name in out.split("\0") if name]
    except (OSError, subprocess.SubprocessError):
        files = [p for p in ROOT.rglob("*") if not SKIP_DIRS & set(p.relative_to(ROOT).parts)]
    files = [p for p in files if p.is_file()]
    return sorted(p for p in files if suffixes is None or p.suffix in suffixes)


def _flat(text: str) -> str:
    """Whitespace, line breaks and comment markers at line starts collapsed to one space, so that a
    citation wrapped over two lines of a docstring, a comment or a paragraph reads as one."""
    return re.sub(r"\s*\n[ \t]*(?:#[ \t]*)?", " ", text)


DESIGN = ROOT / "docs" / "design.md"
DESIGN_REF = re.compile(r"docs/design\.md\s+§\s*(\d+(?:\.\d+)*)")
DESIGN_HEADING = re.compile(r"^#{2,6}\s+§(\d+(?:\.\d+)*)\b", re.M)


def _design_sections() -> set[str]:
    return set(DESIGN_HEADING.findall(DESIGN.read_text())) if DESIGN.is_file() else set()


def _design_refs():
    for f in _project_files({".py", ".md"}):
        for m in DESIGN_REF.finditer(_flat(f.read_text(errors="replace"))):
            yield str(f.relative_to(ROOT)), m.group(1)


def test_design_note_has_the_numbered_sections():
    assert DESIGN.is_file(), "docs/design.md is missing"
    top = re.findall(r"^##\s+§(\d+)\b", DESIGN.read_text(), re.M)
    assert top[:5] == ["1", "2", "3", "4", "5"], f"docs/design.md's top-level sections are §{top}, expected §1..§5 first"


def test_design_references_name_existing_sections():
    refs = sorted(set(_design_refs()))
    assert refs, "nothing cites docs/design.md (expected the code and the walkthroughs to)"
    sections = _design_sections()
    missing = [f"{where}: docs/design.md §{n}" for where, n in refs if n not in sections]
    assert not missing, f"these name a section docs/design.md does not have (it has §{sorted(sections)}): {missing}"


DEVIATIONS = ROOT / "docs" / "deviations.md"
DEVIATIONS_HEADING = "# Deviations and readings"
# the two citation forms of a row: docs/deviations.md: <the row's first cell>, or (in the code)
# README, "Deviations and readings": <the row's first cell>
ROW_CITE = re.compile(r'(?:README,\s+"Deviations and readings"|docs/deviations\.md):\s+')
# any mention of the table that does not go on to name a row
BARE_CITE = re.compile(r'README,\s+(?:deviations\b|"Deviations and readings"(?!:))', re.I)


def _plain(cell: str) -> str:
    return re.sub(r"\s+", " ", cell.replace("`", "").replace("\\|", "|")).strip()


def deviation_places(page: Path = DEVIATIONS) -> list[str]:
    """The first cell of every row of the "Deviations and readings" table (docs/deviations.md)."""
    text = page.read_text()
    assert DEVIATIONS_HEADING in text, f"{page.name} has no {DEVIATIONS_HEADING!r} heading"
    section = text.split(DEVIATIONS_HEADING, 1)[1].split("\n## ", 1)[0]
    rows = [line for line in section.splitlines() if line.startswith("|")]
    places = [_plain(re.split(r"(?<!\\)\|", row)[1]) for row in rows[2:]]     # skip header and rule
    assert places, "the deviations table has no rows"
    return places


def _row_citations():
    for f in _project_files({".py", ".md"}):
        text = _flat(f.read_text(errors="replace"))
        for m in ROW_CITE.finditer(text):
            rest = text[m.end():m.end() + 300]        # the row's name, and whatever follows it
            if not rest.startswith("<"):              # "<place>": a page describing the form itself
                yield str(f.relative_to(ROOT)), _plain(rest)


def test_deviation_rows_are_unique():
    places = deviation_places()
    dupes = sorted({p for p in places if places.count(p) > 1})
    assert not dupes, f"two deviations rows share a first cell, so a citation is ambiguous: {dupes}"


def test_cited_deviation_rows_exist():
    places = sorted(deviation_places(), key=len, reverse=True)
    cites = list(_row_citations())
    assert cites, 'no file cites a row as docs/deviations.md: <place>'
    # a citation names a row when the text after the colon starts with that row's first cell, followed
    # by something that cannot continue it (punctuation, a space, the end)
    def names_a_row(rest: str) -> bool:
        return any(rest.startswith(p) and not rest[len(p):len(p) + 1].isalnum() for p in places)

    missing = [f"{where}: {rest[:70]!r}" for where, rest in cites if not names_a_row(rest)]
    assert not missing, ("these cite a deviations row that docs/deviations.md does not have (the text after the colon "
                         f"must start with a row's first cell): {missing}")


def test_docs_name_the_deviation_row_they_cite():
    pages = sorted((ROOT / "docs").glob("*.md")) + [ROOT / "README.md"]
    bare = [f"{p.relative_to(ROOT)}: {m.group(0)!r}" for p in pages for m in BARE_CITE.finditer(_flat(p.read_text()))]
    assert not bare, ('cite a deviations row as docs/deviations.md: <the row\'s first cell>, '
                      f"not the bare table: {bare}")


# spelled in pieces so that this file does not name them itself
OUTSIDE = ("DESIGN" + ".md", ".." + "/shared", "/work" + "/shared")


def test_no_file_points_outside_the_repository():
    hits = []
    for f in _project_files():
        try:
            text = f.read_text()
        except (UnicodeDecodeError, OSError):
            continue                                   # binary files
        hits += [f"{f.relative_to(ROOT)}: {needle}" for needle in OUTSIDE if needle in text]
    assert not hits, f"the repository must stand alone; these files name material outside it: {hits}"
