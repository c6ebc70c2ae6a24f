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
    """The default run: the prior (where there is one) on its numpy reference."""
    same_as_recorded(case, golden.run_case(case, tmp_path))


@pytest.mark.parametrize("case", list(golden.COMPILED_CASES))
def test_golden_run_on_the_compiled_prior_is_the_recorded_run(case, tmp_path):
    """``--fast-prior``: the compiled path writes the reference's recording, bit for bit."""
    from hp_hr.speed import available
    if not available():
        pytest.skip("numba is not installed")
    same_as_recorded(case, golden.run_case(case, tmp_path, fast_prior=True))


def same_as_recorded(case, files):
    recorded = HERE / "golden" / case
    assert recorded.is_dir(), f"no recording for {case}: python tests/golden/record.py {case}"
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
