"""Every code reference in the docs resolves: ``path.py:LINE (text)`` must name an existing file
whose line LINE contains ``text`` literally, so the walkthroughs stay correct as the code moves."""
import re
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
