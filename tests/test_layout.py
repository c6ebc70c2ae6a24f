"""The layout rules of docs/design.md §1 (tests/layout.py prints the measured table)."""
import importlib.util
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
spec = importlib.util.spec_from_file_location("layout", HERE / "layout.py")
layout = importlib.util.module_from_spec(spec)
spec.loader.exec_module(layout)
GRAPH = layout.import_graph()


def packages_imported_by(package: str) -> set[str]:
    return {d.split(".")[0] for m, deps in GRAPH.items() if m.split(".")[0] == package for d in deps} - {package}


def test_hp_hr_is_the_method_and_imports_nothing_else_of_the_project():
    assert packages_imported_by("hp_hr") == set()


def test_the_speed_path_lives_apart_and_only_the_hook_reaches_it():
    """hp_hr/speed/ (the prior's compiled path, --fast-prior) is no part of the method: of hp_hr's
    other modules only hooks.py imports it, so the rest of the method reads without it."""
    assert {"hp_hr.speed", "hp_hr.speed.fast", "hp_hr.speed.kernels"} <= set(GRAPH)
    users = {m for m, deps in GRAPH.items() if m.startswith("hp_hr.") and not m.startswith("hp_hr.speed")
             and any(d.startswith("hp_hr.speed") for d in deps)}
    assert users == {"hp_hr.hooks"}


def test_algorithms_import_only_the_method_and_runkeeper_and_never_each_other():
    assert packages_imported_by("algorithms") <= {"hp_hr", "runkeeper"}
    for m, deps in GRAPH.items():
        if m.startswith("algorithms."):
            assert not any(d.startswith("algorithms") for d in deps), f"{m} imports {deps}"


def test_runkeeper_protocol_and_predicates_keep_their_direction():
    assert packages_imported_by("runkeeper") <= {"hp_hr"}
    assert "algorithms" not in packages_imported_by("protocol")        # each run is its own process
    assert packages_imported_by("predicates") <= {"hp_hr", "envs"}
    assert packages_imported_by("envs") == set()


def test_no_import_cycles():
    assert layout.cycles(GRAPH) == []


@pytest.mark.parametrize("name", layout.ALGORITHM_FILES)
def test_each_algorithm_file_is_mostly_the_algorithm(name):
    c = layout.classify(HERE.parent / "algorithms" / f"{name}.py")
    assert c["total"] <= 350, c
    assert c["algorithm"] >= 2 / 3 * c["total"], c


def test_the_cycle_finder_finds_a_cycle():
    assert layout.cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}}) != []
    assert layout.cycles({"a": {"b"}, "b": set()}) == []


@pytest.mark.parametrize("path", sorted(p.relative_to(HERE.parent).as_posix() for pkg in ("algorithms", "hp_hr")
                                        for p in (HERE.parent / pkg).rglob("*.py")))
def test_no_function_in_the_method_or_the_algorithms_is_over_80_lines_but_the_training_loop(path):
    exempt = (layout.TRAINING_LOOP,) if path.startswith("algorithms/") else ()
    assert layout.long_functions((HERE.parent / path).read_text(), exempt=exempt) == []


@pytest.mark.parametrize("path", sorted(p.name for p in (HERE.parent / "protocol").glob("*.py")))
def test_no_protocol_file_is_over_600_lines(path):
    assert len((HERE.parent / "protocol" / path).read_text().splitlines()) <= layout.MAX_PROTOCOL_FILE_LINES


def test_the_length_check_finds_a_long_function():
    body = "def f():\n" + "    x = 1\n" * 80 + "\n\ndef train():\n" + "    x = 1\n" * 90
    assert layout.long_functions(body) == [("f", 81), ("train", 91)]
    assert layout.long_functions(body, exempt=("train",)) == [("f", 81)]


def test_from_package_import_module_is_an_import_of_the_module(tmp_path):
    path = tmp_path / "m.py"
    path.write_text("def f():\n    from protocol import cost, grid\n    from protocol.grid import main\n")
    assert layout.project_imports(path) == {"protocol", "protocol.cost", "protocol.grid"}
