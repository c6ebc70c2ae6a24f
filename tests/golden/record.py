"""Golden runs: short fixed-seed runs whose logs must not change when the code is only reorganised.

    python tests/golden/record.py            # (re-)record every case into tests/golden/<case>/
    python tests/golden/record.py --check    # rerun and compare, as tests/test_golden.py does

A change that must alter numbers (a corrected reading, a fixed bug) re-records the files in a commit
of its own that says why; a refactor must leave them byte-identical.

Each case runs ``run.py`` in a subprocess with the numerics pinned, so that the same code gives the
same bits on other x86 CPUs too: one thread, torch's generic CPU kernels (``ATEN_CPU_CAPABILITY=default``),
MKL's conditional numerical reproducibility (``MKL_CBWR=COMPATIBLE``), one OpenBLAS kernel set, and
oneDNN's convolutions held to AVX2 (``ONEDNN_MAX_CPU_ISA=AVX2``: ATEN_CPU_CAPABILITY does not reach
oneDNN, and on an AVX-512 CPU its kernels round the CNN cases' losses differently in the 8th digit).
The time columns (``wall_s``, ``sps``, ``eval_s``) are dropped; everything else is kept as written.

The prior has two paths (``hp_hr/speed/__init__.py``): the numpy reference, which a run takes by
default and which the recordings are made with, and the compiled path of ``--fast-prior``.  ``--check``
runs every case on the reference and every case with a prior (``COMPILED_CASES``) once more with
``--fast-prior``, against the same recording: both paths must print ``same``.  ``HPHR_KERNELS`` is
removed from the cases' environment, so that the flag decides.
"""
from __future__ import annotations

import argparse
import csv
import io
import os
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
TIME_COLUMNS = {"wall_s", "sps", "eval_s"}
PINNED_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
              "ATEN_CPU_CAPABILITY": "default", "MKL_CBWR": "COMPATIBLE", "OPENBLAS_CORETYPE": "Haswell",
              "ONEDNN_MAX_CPU_ISA": "AVX2", "PYTHONHASHSEED": "0"}

PPO_TINY = ["--num-envs", "2", "--steps-per-update", "64", "--minibatch-size", "32", "--update-epochs", "2"]
CASES: dict[str, list[str]] = {
    "dqn-CartPole": ["--algo", "dqn", "--env", "CartPole-v1", "--total-steps", "600", "--learning-starts", "100",
                     "--buffer-size", "2000", "--batch-size", "16", "--target-update", "100", "--epsilon-steps", "400",
                     "--log-every", "100", "--eval-every", "200", "--eval-episodes", "2"],
    "h-dqn-CartPole": ["--algo", "h-dqn", "--env", "CartPole-v1", "--total-steps", "600", "--learning-starts", "100",
                       "--buffer-size", "2000", "--batch-size", "16", "--target-update", "100", "--epsilon-steps",
                       "400", "--log-every", "100", "--eval-every", "200", "--eval-episodes", "2"],
    "a2c-CartPole": ["--algo", "a2c", "--env", "CartPole-v1", "--total-steps", "800", "--eval-every", "400",
                     "--eval-episodes", "2"],
    "h-a2c-CartPole": ["--algo", "h-a2c", "--env", "CartPole-v1", "--total-steps", "800", "--eval-every", "400",
                       "--eval-episodes", "2"],
    "ppo-CartPole": ["--algo", "ppo", "--env", "CartPole-v1", *PPO_TINY, "--total-steps", "512", "--eval-every", "256",
                     "--eval-episodes", "2"],
    "h-ppo-CartPole": ["--algo", "h-ppo", "--env", "CartPole-v1", *PPO_TINY, "--total-steps", "512", "--eval-every",
                       "256", "--eval-episodes", "2"],
    "pbrs-ppo-CartPole": ["--algo", "pbrs-ppo", "--env", "CartPole-v1", *PPO_TINY, "--total-steps", "512",
                          "--eval-every", "256", "--eval-episodes", "2"],
    "rnd-ppo-CartPole": ["--algo", "rnd-ppo", "--env", "CartPole-v1", *PPO_TINY, "--total-steps", "512",
                         "--eval-every", "256", "--eval-episodes", "2"],
    "sac-Pendulum": ["--algo", "sac", "--env", "Pendulum-v1", "--total-steps", "400", "--learning-starts", "100",
                     "--batch-size", "32", "--log-every", "100", "--eval-every", "200", "--eval-episodes", "1"],
    "h-sac-Pendulum": ["--algo", "h-sac", "--env", "Pendulum-v1", "--total-steps", "400", "--learning-starts", "100",
                       "--batch-size", "32", "--log-every", "100", "--eval-every", "200", "--eval-episodes", "1",
                       "--num-candidates", "4"],
    "h-ppo-Sokoban": ["--algo", "h-ppo", "--env", "Sokoban-7x7", *PPO_TINY, "--total-steps", "256",
                      "--eval-every", "128", "--eval-episodes", "1"],
    "h-ppo-DoorKey": ["--algo", "h-ppo", "--env", "MiniGrid-DoorKey-5x5", *PPO_TINY, "--total-steps", "256",
                      "--eval-every", "128", "--eval-episodes", "1"],
    # A2C on an image task: the CNN backbone, the egocentric frames and the prior's image projection
    # (two envs, so that episodes end by truncation at 250 steps inside the run)
    "a2c-DoorKey": ["--algo", "a2c", "--env", "MiniGrid-DoorKey-5x5", "--num-envs", "2", "--total-steps", "600",
                    "--eval-every", "300", "--eval-episodes", "1"],
    "h-a2c-DoorKey": ["--algo", "h-a2c", "--env", "MiniGrid-DoorKey-5x5", "--num-envs", "2", "--total-steps", "600",
                      "--eval-every", "300", "--eval-episodes", "1"],
}
FILES = ("evals.csv", "train.csv", "audit.jsonl")
#: the cases whose prior runs (beta0 > 0): they are checked on the compiled path too
COMPILED_CASES = tuple(name for name in CASES if name.startswith("h-"))


def strip_time(name: str, text: str) -> str:
    """The file with its time columns removed (CSV), or as it is."""
    if not name.endswith(".csv"):
        return text
    rows = list(csv.reader(io.StringIO(text)))
    if not rows:
        return text
    keep = [i for i, col in enumerate(rows[0]) if col not in TIME_COLUMNS]
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    for row in rows:
        writer.writerow([row[i] for i in keep if i < len(row)])
    return out.getvalue()


def run_case(name: str, workdir: Path, fast_prior: bool = False) -> dict[str, str]:
    """Run one case in ``workdir`` (the prior on its compiled path with ``fast_prior``); returns
    {file name: contents without time columns}."""
    argv = [sys.executable, str(ROOT / "run.py"), *CASES[name], "--seed", "0", "--out", str(workdir),
            "--quiet", "--checkpoint-every", "0", "--audit-records", "40"] + (["--fast-prior"] if fast_prior else [])
    env = {k: v for k, v in {**os.environ, **PINNED_ENV}.items() if k != "HPHR_KERNELS"}
    done = subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"golden case {name} failed (exit {done.returncode}):\n{done.stderr[-2000:]}")
    algo, task = CASES[name][1], CASES[name][3]
    folder = workdir / task / algo / "seed0"
    return {f: strip_time(f, (folder / f).read_text()) for f in FILES if (folder / f).exists()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true", help="compare with the recorded files instead of writing them")
    p.add_argument("cases", nargs="*", help="case names (default: all)")
    ns = p.parse_args(argv)
    names = ns.cases or list(CASES)
    bad = 0
    with tempfile.TemporaryDirectory(prefix="golden-") as tmp:
        for name in names:
            files = run_case(name, Path(tmp) / name)
            target = HERE / name
            if ns.check:
                paths = [("numpy reference", files)]
                if name in COMPILED_CASES:
                    paths.append(("compiled prior", run_case(name, Path(tmp) / (name + "-fast"), fast_prior=True)))
                for path, got in paths:
                    diff = [f for f in FILES if (target / f).exists() != (f in got)
                            or (f in got and (target / f).read_text() != got[f])]
                    bad += bool(diff)
                    print(f"{'differs' if diff else 'same   '}  {name} ({path}) {' '.join(diff)}")
            else:
                target.mkdir(exist_ok=True)
                for old in target.iterdir():
                    old.unlink()
                for f, text in files.items():
                    (target / f).write_text(text)
                print(f"recorded {name}: {', '.join(files)}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
