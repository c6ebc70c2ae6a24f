"""The golden runs (tests/golden/record.py): the same short fixed-seed runs must write the same logs
as recorded, so a reorganisation of the code cannot change what it computes unnoticed."""
import importlib.util
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
spec = importlib.util.spec_from_file_location("golden_record", HERE / "golden" / "record.py")
golden = importlib.util.module_from_spec(spec)
spec.loader.exec_module(golden)


@pytest.mark.parametrize("case", list(golden.CASES))
def test_golden_run_is_unchanged(case, tmp_path):
    recorded = HERE / "golden" / case
    assert recorded.is_dir(), f"no recording for {case}: python tests/golden/record.py {case}"
    files = golden.run_case(case, tmp_path)
    expected = {p.name: p.read_text() for p in recorded.iterdir()}
    assert set(files) == set(expected), f"{case}: files {sorted(files)} instead of {sorted(expected)}"
    for name, text in files.items():
        if text != expected[name]:
            new, old = text.splitlines(), expected[name].splitlines()
            first = next((i for i, (a, b) in enumerate(zip(new, old)) if a != b), min(len(new), len(old)))
            pytest.fail(f"{case}/{name} differs from the recording at line {first + 1}:\n"
                        f"  recorded: {old[first] if first < len(old) else '(end)'}\n"
                        f"  now:      {new[first] if first < len(new) else '(end)'}\n"
                        "A refactor must not change numbers; a change that must re-records them "
                        "(python tests/golden/record.py) in its own commit.")


def test_time_columns_are_dropped():
    text = "step,return_mean,wall_s\n0,1.5,0.25\n"
    assert golden.strip_time("evals.csv", text) == "step,return_mean\n0,1.5\n"
    assert golden.strip_time("audit.jsonl", text) == text
