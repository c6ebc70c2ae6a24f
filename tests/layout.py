"""The layout rules of docs/design.md §1, measured.

    python tests/layout.py        # the table of the algorithm files and the import graph

``tests/test_layout.py`` holds the same rules as tests.  Code lines are lines that are not blank, not
comments and not docstrings.  A code line counts as *run-keeping* when it belongs to a ``validate``
function or names the run-keeping objects (the Keeper, usage errors, the non-finite
guard, the ``try``/``except``/``finally`` around the loop, the summary) or imports from ``runkeeper``;
every other code line is *the algorithm* (its imports of the method and of torch, its arguments,
networks, the loop, the update).
"""
from __future__ import annotations

import ast
import re
import sys
from pathlib import Path
from typing import Iterable

ROOT = Path(__file__).resolve().parents[1]
ALGORITHM_FILES = ("dqn", "a2c", "ppo", "sac", "rnd_ppo")
PACKAGES = ("hp_hr", "runkeeper", "protocol", "predicates", "algorithms", "envs")
MAX_FUNCTION_LINES = 80          # algorithms/ and hp_hr/, each algorithm's training loop apart
TRAINING_LOOP = "train"          # the training loop's name in every algorithm file
MAX_PROTOCOL_FILE_LINES = 600
RUNKEEPING = re.compile(r"\bkeeper\b|\bKeeper\b|UsageError|NonFiniteError|\binspect\b|\bsummary\b|^(try|finally):|^except\b")


def _docstring_lines(tree: ast.AST) -> set[int]:
    lines = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) and isinstance(first.value.value, str):
                lines.update(range(first.lineno, first.end_lineno + 1))
    return lines


def classify(path: Path) -> dict[str, int]:
    """Code lines of one file: ``total``, ``algorithm``, ``runkeeping`` (imports included)."""
    src = path.read_text()
    tree = ast.parse(src)
    doc = _docstring_lines(tree)
    keeping: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("runkeeper"):
            keeping.update(range(node.lineno, node.end_lineno + 1))
        if isinstance(node, ast.FunctionDef) and node.name == "validate":
            keeping.update(range(node.lineno, node.end_lineno + 1))
    # a statement that names a run-keeping object counts with all its lines
    for node in ast.walk(tree):
        if isinstance(node, ast.stmt) and not isinstance(node, (ast.FunctionDef, ast.ClassDef, ast.For, ast.While,
                                                                 ast.If, ast.With, ast.Try)):
            text = ast.get_source_segment(src, node) or ""
            if RUNKEEPING.search(text):
                keeping.update(range(node.lineno, node.end_lineno + 1))
        if isinstance(node, (ast.If, ast.Try, ast.With)):
            head = src.splitlines()[node.lineno - 1].strip()
            if RUNKEEPING.search(head):
                keeping.add(node.lineno)
    total = alg = 0
    for i, line in enumerate(src.splitlines(), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#") or i in doc:
            continue
        total += 1
        if i in keeping or RUNKEEPING.search(stripped):
            continue
        alg += 1
    return {"total": total, "algorithm": alg, "runkeeping": total - alg, "file_lines": len(src.splitlines())}


def is_module(name: str) -> bool:
    """Whether the dotted ``name`` is a module or package of this tree (a file or a folder)."""
    path = ROOT.joinpath(*name.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def project_imports(path: Path) -> set[str]:
    """The modules of this project that ``path`` imports (at any depth of the file); ``from package
    import module`` counts as importing the package and the module."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names
                                     if is_module(f"{node.module}.{a.name}")]
        else:
            names = []
        out.update(n for n in names if n.split(".")[0] in PACKAGES or n == "run")
    return out


def long_functions(source: str, limit: int = MAX_FUNCTION_LINES, exempt: Iterable[str] = ()) -> list[tuple[str, int]]:
    """(name, lines) of every function or method in ``source`` longer than ``limit`` lines (from its
    ``def`` to its last line, docstring and comments included), except those named in ``exempt``."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.name not in exempt:
            n = node.end_lineno - node.lineno + 1
            if n > limit:
                out.append((node.name, n))
    return out


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def import_graph() -> dict[str, set[str]]:
    graph = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            graph[module_name(path)] = {m for m in project_imports(path)}
    graph["run"] = project_imports(ROOT / "run.py")
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Import cycles among the project's modules (depth-first search)."""
    found, state = [], {}

    def visit(node: str, stack: list[str]) -> None:
        state[node] = "open"
        for nxt in sorted(graph.get(node, ())):
            nxt = nxt if nxt in graph else next((m for m in graph if nxt.startswith(m + ".")), nxt)
            if nxt not in graph:
                continue
            if state.get(nxt) == "open":
                found.append(stack[stack.index(nxt):] + [nxt] if nxt in stack else [node, nxt])
            elif nxt not in state:
                visit(nxt, stack + [nxt])
        state[node] = "done"

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])
    return found


def main() -> int:
    print(f"{'file':12s} {'file lines':>10s} {'code lines':>10s} {'algorithm':>10s} {'run-keeping':>12s}")
    for name in ALGORITHM_FILES:
        c = classify(ROOT / "algorithms" / f"{name}.py")
        print(f"{name + '.py':12s} {c['file_lines']:10d} {c['total']:10d} {c['algorithm'] / c['total']:10.0%} "
              f"{c['runkeeping'] / c['total']:12.0%}")
    graph = import_graph()
    by_pkg: dict[str, set[str]] = {}
    for mod, deps in graph.items():
        by_pkg.setdefault(mod.split(".")[0], set()).update(d.split(".")[0] for d in deps)
    print("\npackage imports:")
    for pkg, deps in sorted(by_pkg.items()):
        print(f"  {pkg:12s} -> {', '.join(sorted(deps - {pkg})) or '(nothing of the project)'}")
    long = [f"{path.relative_to(ROOT)}:{name} ({n} lines)" for pkg in ("algorithms", "hp_hr")
            for path in sorted((ROOT / pkg).rglob("*.py"))
            for name, n in long_functions(path.read_text(), exempt=(TRAINING_LOOP,) if pkg == "algorithms" else ())]
    print(f"\nfunctions over {MAX_FUNCTION_LINES} lines in algorithms/ and hp_hr/ (training loops apart): "
          + (", ".join(long) or "none"))
    found = cycles(graph)
    print("\nimport cycles: " + ("; ".join(" -> ".join(c) for c in found) if found else "none"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
