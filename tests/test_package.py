"""pyproject.toml: every top-level package of the project is in the distribution, the console
command is run.py's main, and the data files the code reads are shipped."""
from __future__ import annotations

import fnmatch
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _pyproject() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text())


def _packages_on_disk() -> set[str]:
    return {p.parent.name for p in REPO.glob("*/__init__.py") if p.parent.name not in ("tests",)}


def test_every_package_is_included():
    include = _pyproject()["tool"]["setuptools"]["packages"]["find"]["include"]
    on_disk = _packages_on_disk()
    assert on_disk, "no package found"
    missing = {p for p in on_disk if not any(fnmatch.fnmatch(p, pat) for pat in include)}
    assert not missing, f"pyproject.toml leaves out {sorted(missing)}"
    extra = [pat for pat in include if not any(fnmatch.fnmatch(p, pat) for p in on_disk)]
    assert not extra, f"pyproject.toml names packages that do not exist: {extra}"


def test_console_command_is_run_main():
    import run
    cfg = _pyproject()
    assert cfg["project"]["scripts"]["hphr"] == "run:main"
    assert cfg["tool"]["setuptools"]["py-modules"] == ["run"]
    assert callable(run.main)


def test_data_files_are_shipped():
    """Every non-Python file inside a package is listed as package data."""
    data = _pyproject()["tool"]["setuptools"].get("package-data", {})
    for pkg in _packages_on_disk():
        for f in (REPO / pkg).rglob("*"):
            if f.is_file() and f.suffix not in (".py", ".pyc") and "__pycache__" not in f.parts:
                rel = str(f.relative_to(REPO / pkg))
                assert any(fnmatch.fnmatch(rel, pat) for pat in data.get(pkg, [])), f"{pkg}/{rel} is not package data"


def test_dependencies_are_the_requirements_pins():
    assert _pyproject()["tool"]["setuptools"]["dynamic"]["dependencies"] == {"file": ["requirements.txt"]}
    for line in (REPO / "requirements.txt").read_text().splitlines():
        line = line.split("#")[0].strip()
        assert not line or "==" in line, f"requirements.txt: {line!r} is not an exact pin"
