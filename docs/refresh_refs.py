"""Move the walkthroughs' code references to where their text now is.

The docs point at code as ``path.py:LINE (text)``; ``tests/test_docs.py`` fails when line LINE no
longer contains ``text``.  After an edit that shifts lines, run

    python docs/refresh_refs.py            # rewrite docs/*.md and README.md in place
    python docs/refresh_refs.py --check    # only list the references that are off

Each reference that is off moves to the line holding ``text`` that is nearest to the old line.
A reference whose text occurs nowhere in the file is listed and left alone: that one needs a person.
"""
from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
REF = re.compile(r"(`?)([\w./-]+\.py):(\d+)(`? \(`?)([^`)]+)(`?\))")


def refresh(text: str, lost: list[str], page: str) -> tuple[str, int]:
    moved = 0

    def fix(m: re.Match) -> str:
        nonlocal moved
        path, line, needle = m.group(2), int(m.group(3)), m.group(5)
        file = ROOT / path
        if not file.is_file():
            lost.append(f"{page}: {path} does not exist")
            return m.group(0)
        lines = file.read_text().splitlines()
        if 1 <= line <= len(lines) and needle in lines[line - 1]:
            return m.group(0)
        hits = [i + 1 for i, s in enumerate(lines) if needle in s]
        if not hits:
            lost.append(f"{page}: {path}:{line} ({needle}) -- the text is nowhere in the file")
            return m.group(0)
        new = min(hits, key=lambda i: abs(i - line))
        moved += 1
        return f"{m.group(1)}{path}:{new}{m.group(4)}{needle}{m.group(6)}"

    return REF.sub(fix, text), moved


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true", help="list the references that are off; change nothing")
    ns = p.parse_args(argv)
    pages = sorted((ROOT / "docs").glob("*.md")) + [ROOT / "README.md"]
    lost: list[str] = []
    total = 0
    for page in pages:
        old = page.read_text()
        new, moved = refresh(old, lost, page.name)
        total += moved
        if moved and not ns.check:
            page.write_text(new)
    verb = "off" if ns.check else "moved"
    print(f"{total} reference(s) {verb}; {len(lost)} need a person")
    for line in lost:
        print("  " + line)
    return 1 if lost or (ns.check and total) else 0


if __name__ == "__main__":
    sys.exit(main())
