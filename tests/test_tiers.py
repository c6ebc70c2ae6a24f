"""The fast tier's table (tests/conftest.py SLOW) names only tests that exist, and its hook marks
what the table names, every parametrisation included, and nothing else."""
import ast
import functools
from pathlib import Path
from types import SimpleNamespace

import conftest

TESTS = Path(__file__).resolve().parent


@functools.lru_cache(maxsize=None)
def _test_functions(path: Path) -> set[str]:
    """The names of the test functions pytest collects from one file: module-level ``test_*``
    functions and ``test_*`` methods of ``Test*`` classes."""
    names = set()
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.name.startswith("test_"):
            names.add(node.name)
        elif isinstance(node, ast.ClassDef) and node.name.startswith("Test"):
            names.update(f.name for f in node.body
                         if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef)) and f.name.startswith("test_"))
    return names


def test_every_entry_of_the_slow_table_names_a_test():
    assert len(set(conftest.SLOW)) == len(conftest.SLOW), "an entry of SLOW is listed twice"
    whole_files = {e for e in conftest.SLOW if "::" not in e}
    missing = []
    for entry in conftest.SLOW:
        file, _, function = entry.partition("::")
        path = TESTS / file
        if not (path.name.startswith("test_") and path.suffix == ".py" and path.is_file()):
            missing.append(entry)
        elif function and function not in _test_functions(path):
            missing.append(entry)
        elif function:
            assert file not in whole_files, f"{entry}: its whole file is already in SLOW"
    assert not missing, f"SLOW entries that name no test in tests/: {missing}"


def _item(file: str, name: str, originalname: str | None):
    marks = []
    item = SimpleNamespace(path=TESTS / file, name=name, add_marker=marks.append)
    if originalname is not None:
        item.originalname = originalname
    return item, marks


def test_the_hook_marks_files_functions_and_every_parametrisation_and_nothing_else():
    whole_file = next(e for e in conftest.SLOW if "::" not in e)
    file, _, function = next(e for e in conftest.SLOW if "::" in e).partition("::")
    cases = {  # (file, item name, originalname): marked slow?
        (whole_file, "test_anything", "test_anything"): True,
        (file, function, function): True,
        (file, f"{function}[case-1]", function): True,
        (file, f"{function}[case-2]", None): True,                 # an item without originalname
        (file, f"{function}_and_more", f"{function}_and_more"): False,
        ("test_tiers.py", function, function): False,               # the same name in another file
        ("/elsewhere/" + whole_file, "test_anything", "test_anything"): False,   # not under tests/
    }
    items = {key: _item(*key) for key in cases}
    conftest.pytest_collection_modifyitems(None, [item for item, _ in items.values()])
    for key, slow in cases.items():
        marks = items[key][1]
        assert [m.name for m in marks] == (["slow"] if slow else []), key


def test_this_file_is_in_the_fast_tier(request):
    assert request.node.get_closest_marker("slow") is None
    assert conftest.slow_keys(request.node) == (
        "test_tiers.py", "test_tiers.py::test_this_file_is_in_the_fast_tier")
