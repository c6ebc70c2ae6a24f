"""run.py's contract for bad input: one line on stderr, exit status 2 for bad input and 1 for a failure
during training (then summary.json says failed), and no run folder is ever damaged.

``CASES`` is the one list of bad inputs.  Every row runs through ``run.main`` against an ``--out``
that already holds a finished run in the row's target folder (or an interrupted / failed one where
the row needs it); afterwards that folder must be byte for byte what it was, and for status 2
nothing at all may have been written.  The table of docs/errors.md ("Bad input, and what the program
says") is rendered from this list (``python tests/test_cli.py`` prints it; a test fails when they differ).
"""
from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))

import run  # noqa: E402
from predicates.registry import TaskError, get_task  # noqa: E402
from runkeeper.cli import CommonArgs, UsageError, resolve  # noqa: E402
from runkeeper.runlog import run_dir  # noqa: E402
from test_dqn_reliability import NanObsEnv  # noqa: E402  (its observation turns NaN at step 30)

ERRORS_PAGE = ROOT / "docs" / "errors.md"
ERRORS_HEADING = "# Bad input, and what the program says"

# one tiny h-dqn run on CartPole: the finished (or interrupted) run that every row must leave intact
BASE = ["--algo", "h-dqn", "--env", "CartPole-v1", "--total-steps", "200", "--eval-episodes", "1", "--quiet",
        "--out", "{out}"]
PPO = ["--algo", "ppo", "--env", "CartPole-v1", "--quiet", "--out", "{out}"]
SAC = ["--algo", "sac", "--env", "Pendulum-v1", "--quiet", "--out", "{out}"]


def base(*extra: str, algo: str | None = None) -> tuple[str, ...]:
    argv = list(BASE) + list(extra)
    if algo:
        argv[1] = algo
    return tuple(argv)


@dataclass(frozen=True)
class Case:
    case: str                        # what the user did (the table's first column)
    argv: tuple[str, ...]            # run.py's arguments; {out}, {tmp} and {run} are filled in
    code: int                        # 2: bad input; 1: a failure during training
    message: str                     # a fragment of the one line on stderr (the table's second column)
    folder: str = "finished"         # what the target folder holds first: finished | interrupted | failed | none
    setup: str = ""                  # a name in SETUPS: files to write or functions to patch


# --- predicates files the rows load ------------------------------------------------------------
PREDICATES = {
    "raises_on_import": "raise RuntimeError('no config here')\n",
    "syntax_error": "class Bad(:\n    pass\n",
    "not_a_set": "class Bad:\n    names = ('calm',)\n",
    "out_of_range": "class Bad(PredicateSet):\n    names = ('calm',)\n\n    def psi(self, env, obs, info):\n"
                    "        return np.array([1.5])\n",
    "wrong_count": "class Bad(PredicateSet):\n    names = ('calm', 'slow')\n\n    def psi(self, env, obs, info):\n"
                   "        return np.array([0.5])\n",
    "nan": "class Bad(PredicateSet):\n    names = ('calm',)\n\n    def psi(self, env, obs, info):\n"
           "        return np.array([float('nan')])\n",
    "strings": "class Bad(PredicateSet):\n    names = ('calm',)\n\n    def psi(self, env, obs, info):\n"
               "        return ['high']\n",
    "raises": "class Bad(PredicateSet):\n    names = ('calm',)\n\n    def psi(self, env, obs, info):\n"
              "        return np.array([1 / 0])\n",
    "constructor": "class Bad(PredicateSet):\n    names = ('calm',)\n\n    def __init__(self):\n"
                   "        raise KeyError('HOME_CONFIG')\n",
    "fails_later": "class Bad(PredicateSet):\n    names = ('calm',)\n    steps = 0\n\n"
                   "    def observe_step(self, env, obs, info, action):\n        type(self).steps += 1\n\n"
                   "    def psi(self, env, obs, info):\n        if type(self).steps >= 30:\n"
                   "            raise RuntimeError('sensor lost')\n        return np.array([0.5])\n",
}
HEAD = "import numpy as np\nfrom hp_hr.potential import PredicateSet\n\n"


def predicates_flag(kind: str) -> tuple[str, str]:
    return "--predicates", f"{{tmp}}/p_{kind}.py:Bad"


CASES: list[Case] = [
    # ---- names ----------------------------------------------------------------------------------
    Case("unknown algorithm", ("--algo", "h-dqm", "--env", "CartPole-v1", "--out", "{out}"), 2,
         "--algo: unknown algorithm 'h-dqm' (did you mean 'h-dqn'?)"),
    Case("unknown task", ("--algo", "dqn", "--env", "Pong-RAMM", "--out", "{out}"), 2,
         "--env: unknown task 'Pong-RAMM'. Did you mean 'Pong-RAM'?"),
    Case("a misspelt algorithm in a grid", ("--algo", "ppo,h-pppo", "--env", "CartPole-v1", "--out", "{out}"), 2,
         "--algo: unknown algorithm 'h-pppo' (did you mean 'h-ppo'?)"),
    Case("SAC on a discrete task", ("--algo", "sac", "--env", "CartPole-v1", "--out", "{out}"), 2,
         "--algo sac: needs continuous actions, but CartPole-v1 has discrete actions"),
    Case("DQN on a continuous task", ("--algo", "dqn", "--env", "Pendulum-v1", "--out", "{out}"), 2,
         "--algo dqn: needs discrete actions, but Pendulum-v1 has continuous actions"),
    Case("a gymnasium env whose observations are not an array (Blackjack-v1)",
         ("--algo", "dqn", "--env", "Blackjack-v1", "--quiet", "--out", "{out}"), 2,
         "--env Blackjack-v1: its observations are Tuple"),
    # ---- numbers ---------------------------------------------------------------------------------
    Case("non-positive budget", base("--total-steps", "0"), 2, "--total-steps: must be a positive number"),
    Case("negative checkpoint interval", base("--checkpoint-every", "-1"), 2, "--checkpoint-every: must be >= 0"),
    Case("weights not on the simplex", base("--weights", "0.5,0.5,0.5,0.5"), 2, "--weights: weights must sum to 1"),
    Case("weights of the wrong length", base("--weights", "0.5,0.5"), 2, "--weights: expected 4 comma-separated"),
    Case("--alpha for the wrong number of predicates", base("--alpha", "0.2,0.3,0.5"), 2,
         "--alpha: expected 2 comma-separated numbers, got 3"),
    Case("beta0 < 0", base("--beta0", "-1"), 2, "--beta0: must be >= 0"),
    Case("beta0 nan", base("--beta0", "nan"), 2, "--beta0: must be a finite number, got nan"),
    Case("beta0 inf", base("--beta0", "inf"), 2, "--beta0: must be a finite number, got inf"),
    Case("beta0 > 0 on a base algorithm", base("--beta0", "0.5", algo="dqn"), 2,
         "--beta0: dqn has no heuristic prior; use the H-variant (h-dqn)"),
    Case("lambda nan", base("--lam", "nan"), 2, "--lam: must be a finite number, got nan"),
    Case("lambda inf", base("--lam", "inf"), 2, "--lam: must be a finite number, got inf"),
    Case("lambda < 0", base("--lam", "-0.5"), 2, "--lam: must be >= 0, got -0.5"),
    Case("lambda on a base algorithm", base("--lam", "0.5", algo="dqn"), 2, "--lam: dqn has no reward shaping"),
    Case("gamma nan (PPO)", PPO + ["--gamma", "nan"], 2, "--gamma: must be a finite number, got nan"),
    Case("gamma outside [0, 1] (PPO)", PPO + ["--gamma", "1.5"], 2, "--gamma: must be in [0, 1], got 1.5"),
    Case("clip coefficient <= 0 (PPO)", PPO + ["--clip-coef", "-1"], 2, "--clip-coef: must be > 0, got -1"),
    Case("learning rate <= 0", PPO + ["--learning-rate", "-1"], 2, "--learning-rate: must be > 0, got -1"),
    Case("learning rate nan", base("--learning-rate", "nan"), 2, "--learning-rate: must be a finite number"),
    Case("SAC's --lr nan (the old name of --learning-rate)", SAC + ["--lr", "nan"], 2,
         "--learning-rate: must be a finite number, got nan"),
    Case("eta nan", base("--eta", "nan"), 2, "--eta: must be a finite number, got nan"),
    Case("kappa < 0", base("--kappa", "-1"), 2, "--kappa: must be >= 0, got -1"),
    Case("a corruption fraction outside (0, 1]", base("--corrupt", "1.5"), 2,
         "--corrupt: expected a fraction in (0, 1]"),
    Case("negative seed", base("--seed", "-1"), 2, "--seed: must be between 0 and 2147483647, got -1"),
    Case("negative seeds in a grid", ("--algo", "ppo,h-ppo", "--env", "CartPole-v1", "--seeds", "-1",
                                      "--out", "{out}"), 2, "--seeds: every seed must be between 0 and"),
    Case("a grid's time limit below 0", ("--algo", "ppo,h-ppo", "--env", "CartPole-v1", "--hours", "-2",
                                         "--out", "{out}"), 2, "--hours: expected a number of hours > 0"),
    Case("absurd number of evaluation episodes", base("--eval-episodes", "100000"), 2,
         "--eval-episodes: must be between 1 and 1000"),
    Case("a tag that leaves the run layout", base("--tag", "../../../x"), 2, "--tag: '../../../x' is not a plain name"),
    Case("an unknown value of HPHR_KERNELS (the prior's path)", base(), 2,
         "HPHR_KERNELS='fast': expected 'numpy' (force the numpy reference) or 'numba'", setup="kernels_fast"),
    Case("HPHR_KERNELS=numba without numba installed", base(), 2, "HPHR_KERNELS=numba: numba is not installed",
         setup="kernels_forced_no_numba"),
    Case("unknown component to drop", base("--drop", "nope"), 2, "--drop: unknown component 'nope'"),
    Case("--resume with --fresh", base("--resume", "--fresh"), 2, "--resume and --fresh: choose one"),
    # ---- the machine -----------------------------------------------------------------------------
    Case("--device cuda without a GPU", base("--device", "cuda"), 2,
         "--device cuda: no CUDA device is visible to torch; use --device cpu", setup="no_cuda"),
    Case("unknown device", base("--device", "tpu"), 2, "--device: expected cpu, cpu:0, cuda or cuda:N"),
    Case("a missing package", ("--algo", "fake", "--env", "CartPole-v1", "--out", "{out}"), 2,
         "the optional dependency 'not_a_real_package_xyz' is missing; pip install -r requirements.txt",
         setup="missing_package"),
    Case("the Ray backend without ray", ("--algo", "ppo,h-ppo", "--env", "CartPole-v1", "--backend", "ray",
                                         "--out", "{out}"), 2,
         "--backend ray: the 'ray' package is missing; pip install ray==", setup="no_ray"),
    Case("--out not writable", tuple(BASE[:-1]) + ("{tmp}/a_file/runs",), 2, "--out: cannot write to",
         setup="file_in_the_way"),
    Case("--out without room", base(), 2, "MiB free, this run needs about", setup="small_disk"),
    # ---- watching a run: --track, --capture-video ------------------------------------------------
    Case("--track with an unknown backend", base("--track", "nope"), 2,
         "--track: unknown backend 'nope'; choose tensorboard or wandb"),
    Case("--track wandb without wandb", base("--track", "wandb"), 2,
         "--track wandb: the optional 'wandb' package is missing (not in requirements.txt); pip install wandb, "
         "or use --track tensorboard", setup="no_wandb"),
    Case("--track tensorboard without tensorboard", base("--track", "tensorboard"), 2,
         "--track: the 'tensorboard' package is missing; pip install -r requirements.txt", setup="no_tensorboard"),
    Case("--capture-video on a task that does not render", ("--algo", "dqn", "--env", "NanObsCli-v0",
                                                            "--capture-video", "--quiet", "--out", "{out}"), 2,
         "--capture-video: NanObsCli-v0 does not render rgb_array frames, so it has no video"),
    Case("--capture-video without moviepy", base("--capture-video"), 2,
         "--capture-video: the 'moviepy' package is missing; pip install -r requirements.txt", setup="no_moviepy"),
    # ---- your predicates -------------------------------------------------------------------------
    Case("--predicates without :CLASS", base("--predicates", "examples/my_predicates.py"), 2,
         "--predicates: expected FILE.py:CLASS or MODULE:CLASS"),
    Case("--predicates naming a class that is no PredicateSet", base(*predicates_flag("not_a_set")), 2,
         "is not a PredicateSet subclass", setup="predicates"),
    Case("a predicates file that raises on import", base(*predicates_flag("raises_on_import")), 2,
         "p_raises_on_import.py cannot be loaded: RuntimeError: no config here", setup="predicates"),
    Case("a predicates file with a syntax error", base(*predicates_flag("syntax_error")), 2,
         "p_syntax_error.py has a syntax error at line 4", setup="predicates"),
    Case("a predicate set whose constructor raises", base(*predicates_flag("constructor")), 2,
         "--predicates: Bad() in", setup="predicates"),
    Case("psi outside [0, 1] on the first observation", base(*predicates_flag("out_of_range")), 2,
         "every psi_j must lie in [0, 1] (Sec. III-B); got calm=1.5", setup="predicates"),
    Case("psi NaN", base(*predicates_flag("nan")), 2, "got calm=nan", setup="predicates"),
    Case("psi with the wrong number of values", base(*predicates_flag("wrong_count")), 2,
         "psi returned shape (1,), expected (2,)", setup="predicates"),
    Case("psi returning strings", base(*predicates_flag("strings")), 2,
         "evaluating them raised ValueError", setup="predicates"),
    Case("psi raising", base(*predicates_flag("raises")), 2, "evaluating them raised ZeroDivisionError",
         setup="predicates"),
    # ---- the run folder ----------------------------------------------------------------------------
    Case("the same command again on a finished run", base(), 2,
         "holds a finished run (summary.json); pass --fresh to start it over"),
    Case("a folder whose run failed", base(), 2, "holds a run that ended with status 'failed'", folder="failed"),
    Case("--resume without a checkpoint", base("--resume", "--seed", "3"), 2, "has no checkpoint to resume from"),
    Case("resuming with other settings", base("--learning-rate", "0.001"), 2,
         "was made with --learning-rate 0.00025 (now 0.001); use the same arguments, or --fresh",
         folder="interrupted"),
    Case("an unreadable checkpoint", base(), 2, "checkpoint.pt cannot be read (", folder="interrupted",
         setup="garbage_checkpoint"),
    Case("a checkpoint from another version of the code", base(), 2, "was written by another version of this code",
         folder="interrupted", setup="old_checkpoint"),
    Case("a second process on the same run folder", base(), 2, "is in use by another process (pid",
         folder="interrupted", setup="lock_held"),
    # ---- --explain and --report ------------------------------------------------------------------
    Case("--explain without an audit trail", ("--explain", "{tmp}/empty"), 2, "audit.jsonl does not exist",
         setup="explain_empty"),
    Case("--explain on a directory named audit.jsonl", ("--explain", "{tmp}/ex"), 2, "audit.jsonl is not a file",
         setup="explain_dir"),
    Case("--explain on binary data", ("--explain", "{tmp}/ex"), 2, "line 1 is not text (binary data?)",
         setup="explain_binary"),
    Case("--explain on JSON lines that are not objects", ("--explain", "{tmp}/ex"), 2,
         "line 1 holds a JSON list, not a record", setup="explain_list"),
    Case("--explain on records with missing keys", ("--explain", "{tmp}/ex"), 2,
         "line 2: a decision record that cannot be read (KeyError", setup="explain_keys"),
    Case("--explain --last 0", ("--explain", "{run}", "--last", "0"), 2, "--last: must be a positive number"),
    Case("--explain --html without a trace", ("--explain", "{tmp}/empty", "--html"), 2,
         "--explain --html: {tmp}/empty/trace.jsonl does not exist", setup="explain_empty"),
    Case("--explain --html for an episode the trace lacks", ("--explain", "{run}", "--html", "--episode", "9"), 2,
         "--episode: no traced episode 9; this run traced 0"),
    Case("--explain --episode without --html", ("--explain", "{run}", "--episode", "0"), 2,
         "--episode/--html-out: only with --html"),
    Case("--report on a folder without runs", ("--report", "{tmp}/nothing"), 2, "--report: no such folder"),
    Case("--report where summary.json is []", ("--report", "{tmp}/odd"), 2,
         "summary.json holds a JSON list, expected an object", setup="report_list"),
    Case("--report-out pointing at a file", ("--report", "{out}", "--report-out", "{tmp}/a_file"), 2,
         "--report-out: '{tmp}/a_file' is a file", setup="file_in_the_way"),
    # ---- values the formulas cannot carry, refused before --fresh deletes anything -----------------
    Case("beta0 beyond what the logits carry, with --fresh", base("--beta0", "1e308", "--fresh"), 2,
         "--beta0: must be <= 50"),
    Case("lambda beyond what the returns carry, with --fresh", base("--lam", "1e308", "--fresh"), 2,
         "--lam: must be <= 100"),
    Case("a learning rate beyond 1, with --fresh", base("--learning-rate", "1e300", "--fresh"), 2,
         "--learning-rate: must be <= 1"),
    Case("an RND embedding of width 0", ("--algo", "rnd-ppo", "--env", "CartPole-v1", "--rnd-embed", "0", "--fresh",
                                         "--quiet", "--out", "{out}"), 2, "--rnd-embed: must be in [1, 4096]"),
    # ---- counts bounded by the machine -----------------------------------------------------------
    Case("--threads far above the cores", base("--threads", "100000"), 2, "--threads: must be between 1 and the"),
    Case("a budget beyond the ceiling", base("--total-steps", "99999999999999999999"), 2,
         "--total-steps: must be a positive number of agent steps up to 1e+10"),
    Case("more envs than the cap", PPO + ["--num-envs", "100000"], 2, "--num-envs: must be between 1 and 256"),
    Case("a replay memory that cannot fit", base("--buffer-size", "10000000", "--total-steps", "10000000"), 2,
         "the replay memory needs about 401 MiB and 100 MiB are available", setup="small_memory"),
    # ---- silent accepts --------------------------------------------------------------------------
    Case("a PPO minibatch larger than the batch", PPO + ["--minibatch-size", "4096"], 2,
         "--minibatch-size: 4096 is larger than the batch of --steps-per-update 2048"),
    Case("the same component dropped twice", base("--drop", "sama,sama"), 2, "--drop: sama named twice"),
    Case("--explain --step negative", ("--explain", "{run}", "--step", "-5"), 2, "--step: must be a training step >= 0"),
    Case("a gymnasium id whose package is missing (HalfCheetah-v5 without MuJoCo)",
         ("--algo", "sac", "--env", "HalfCheetah-v5", "--quiet", "--out", "{out}"), 2,
         "--env HalfCheetah-v5: the package 'mujoco' is missing", setup="no_mujoco"),
    # ---- a checkpoint or logs that do not hold up ----------------------------------------------------
    Case("a folder named checkpoint.pt", base(), 2, "checkpoint.pt is not a file", folder="interrupted",
         setup="checkpoint_dir"),
    Case("a folder named checkpoint.pt, with --fresh", base("--fresh"), 2, "checkpoint.pt is not a file",
         folder="interrupted", setup="checkpoint_dir"),
    Case("a checkpoint of zeros", base(), 2, "checkpoint.pt cannot be read (its first bytes are zeros)",
         folder="interrupted", setup="zero_checkpoint"),
    Case("64 zeroed bytes inside a checkpoint", base(), 2, "cannot be read (the checksum does not match",
         folder="interrupted", setup="zero_64"),
    Case("a checkpoint without a checksum (plain torch.save)", base(), 2, "cannot be read (no checksum header",
         folder="interrupted", setup="plain_checkpoint"),
    Case("resuming after evals.csv was deleted", base(), 2, "evals.csv is missing, but the checkpoint continues at "
         "step 100", folder="interrupted", setup="no_evals"),
    Case("resuming with rows cut from evals.csv", base(), 2, "holds 5 evaluations up to step 100 where the "
         "checkpoint counts 6", folder="interrupted", setup="short_evals"),
    Case("resuming with a garbage row in evals.csv", base(), 2, "line 4: the step 'abc' is not a whole number",
         folder="interrupted", setup="garbage_evals_row"),
    # ---- failures during training: exit 1, summary.json says failed -----------------------------
    Case("NaN/inf observation from a custom env", ("--algo", "dqn", "--env", "NanObsCli-v0", "--total-steps", "100",
                                                   "--eval-every", "100", "--eval-episodes", "1", "--seed", "1",
                                                   "--quiet", "--out", "{out}"), 1,
         "non-finite observation from the env at step 30"),
    Case("psi failing later in the run", base(*predicates_flag("fails_later"), "--seed", "1"), 1,
         "sensor lost (at step 29); the run stopped and summary.json marks it failed", setup="predicates"),
    Case("the disk fills up (a checkpoint write)", base("--checkpoint-every", "100", "--seed", "1"), 1,
         "no space left on the disk (OSError errno 28) at step 100; the run stopped and summary.json marks it failed",
         setup="disk_full_checkpoint"),
    Case("the disk fills up (summary.json cannot be written either)", base("--checkpoint-every", "100", "--seed", "1"),
         1, "no space left on the disk (OSError errno 28) at step 100; the run stopped and summary.json could not "
         "be written either", setup="disk_full_everything"),
    Case("a checkpoint write that torch reports as RuntimeError", base("--checkpoint-every", "100", "--seed", "1"), 1,
         "writing the checkpoint failed (PytorchStreamWriter failed writing file data/0: file write failed)",
         setup="torch_write_fails"),
]


# --------------------------------------------------------------------------------------------
# Running a row
# --------------------------------------------------------------------------------------------

if "NanObsCli-v0" not in gym.registry:
    gym.register("NanObsCli-v0", entry_point=NanObsEnv)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A finished and an interrupted (checkpoint at step 100, no summary.json) tiny h-dqn run."""
    root = tmp_path_factory.mktemp("cli_runs")
    out = {}
    for kind, extra in (("finished", []), ("interrupted", ["--checkpoint-every", "100"])):
        argv = [a.replace("{out}", str(root / kind)) for a in BASE] + extra
        assert run.main(argv) == 0
        out[kind] = run_dir(root / kind, "CartPole-v1", "h-dqn", 0)
    (out["interrupted"] / "summary.json").unlink()
    return out


def _opt(argv, flag, default):
    return argv[argv.index(flag) + 1] if flag in argv else default


def target_folder(case: Case, out: Path) -> Path:
    """The run folder the row's command would use (the h-dqn one where the command names none)."""
    argv = list(case.argv)
    algo, env = _opt(argv, "--algo", "h-dqn"), _opt(argv, "--env", "CartPole-v1")
    if "," in algo or algo not in run.ALGOS:
        algo = "h-dqn"
    return run_dir(out, env, algo, 0)


def snapshot(root: Path) -> dict[str, bytes | None]:
    """Every file (its bytes) and folder (None) below ``root``."""
    return {str(p.relative_to(root)): (p.read_bytes() if p.is_file() else None) for p in sorted(root.rglob("*"))}


def _setup(name: str, tmp: Path, out: Path, target: Path, monkeypatch) -> None:
    if name == "predicates":
        for kind, body in PREDICATES.items():
            (tmp / f"p_{kind}.py").write_text(HEAD + body)
    elif name == "no_cuda":
        import torch
        monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    elif name == "missing_package":
        (tmp / "fake_algo_missing_dep.py").write_text("import not_a_real_package_xyz\n")
        monkeypatch.syspath_prepend(str(tmp))
        monkeypatch.setitem(run.ALGOS, "fake", "fake_algo_missing_dep")
        monkeypatch.delitem(sys.modules, "fake_algo_missing_dep", raising=False)
    elif name == "kernels_fast":
        monkeypatch.setenv("HPHR_KERNELS", "fast")
    elif name == "kernels_forced_no_numba":
        from hp_hr import speed
        monkeypatch.setenv("HPHR_KERNELS", "numba")
        monkeypatch.setattr(speed, "available", lambda: False)
    elif name == "no_ray":
        monkeypatch.setitem(sys.modules, "ray", None)
    elif name in ("no_wandb", "no_tensorboard", "no_moviepy"):
        monkeypatch.setitem(sys.modules, name[3:], None)          # as if the package were not installed
    elif name == "file_in_the_way":
        (tmp / "a_file").write_text("not a folder")
    elif name == "small_disk":
        from runkeeper import checkpoint

        class Tiny:
            free = 10 * 2 ** 20
        monkeypatch.setattr(checkpoint.shutil, "disk_usage", lambda p: Tiny)
    elif name == "garbage_checkpoint":
        (target / "checkpoint.pt").write_bytes(b"not a torch file")
    elif name == "old_checkpoint":
        from runkeeper.checkpoint import save_checkpoint
        save_checkpoint(target, {"format": 1, "args": {}})
    elif name == "lock_held":
        import fcntl
        fd = os.open(target / ".lock", os.O_RDWR | os.O_CREAT)
        os.write(fd, f"{os.getpid()}\n".encode())
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)   # a live holder: this very test process
        HELD.append(fd)
    elif name.startswith("explain_"):
        ex = tmp / ("empty" if name == "explain_empty" else "ex")
        ex.mkdir()
        content = {"explain_binary": bytes(range(128, 256)), "explain_list": b"[1, 2]\n",
                   "explain_keys": b'{"kind": "header"}\n{"kind": "decision", "step": 3}\n'}.get(name)
        if name == "explain_dir":
            (ex / "audit.jsonl").mkdir()
        elif content is not None:
            (ex / "audit.jsonl").write_bytes(content)
    elif name == "report_list":
        odd = run_dir(tmp / "odd", "CartPole-v1", "h-dqn", 0)
        shutil.copytree(target, odd)
        (odd / "summary.json").write_text("[]")
    elif name == "small_memory":
        from runkeeper import cli
        monkeypatch.setattr(cli, "available_memory", lambda: 100 * 2 ** 20)
    elif name == "no_mujoco":                     # as if MuJoCo were not installed (it is not, here)
        monkeypatch.setitem(sys.modules, "mujoco", None)
        for mod in [m for m in sys.modules if m.startswith("gymnasium.envs.mujoco")]:
            monkeypatch.delitem(sys.modules, mod)
    elif name == "checkpoint_dir":
        (target / "checkpoint.pt").unlink()
        (target / "checkpoint.pt").mkdir()
    elif name == "zero_checkpoint":
        ckpt = target / "checkpoint.pt"
        ckpt.write_bytes(bytes(ckpt.stat().st_size))
    elif name == "zero_64":
        ckpt = target / "checkpoint.pt"
        data = bytearray(ckpt.read_bytes())
        at = next(i for i in range(len(data) // 2, len(data), 64) if all(data[i:i + 64]))   # no zero byte there
        data[at:at + 64] = bytes(64)
        ckpt.write_bytes(bytes(data))
    elif name == "plain_checkpoint":
        import torch

        from runkeeper.checkpoint import load_checkpoint
        torch.save(load_checkpoint(target), target / "checkpoint.pt")
    elif name == "no_evals":
        (target / "evals.csv").unlink()
    elif name in ("short_evals", "garbage_evals_row"):
        lines = (target / "evals.csv").read_text().splitlines(keepends=True)
        assert lines[3].startswith("40,")                    # the header, then steps 0, 20, 40, ...
        lines[3] = "abc" + lines[3][2:] if name == "garbage_evals_row" else ""
        (target / "evals.csv").write_text("".join(lines))
    elif name == "torch_write_fails":
        from runkeeper import checkpoint

        def fails(obj, fh, *a, **k):                  # what torch raises when the disk fills mid-write
            fh.write(b"part of a checkpoint")
            raise RuntimeError("PytorchStreamWriter failed writing file data/0: file write failed")
        monkeypatch.setattr(checkpoint.torch, "save", fails)
    elif name.startswith("disk_full"):
        from runkeeper import files
        real, everything = files.os.fsync, name == "disk_full_everything"
        calls = {"n": 0}

        def full(fd):                 # config.json is written; the checkpoint (and maybe more) is not
            calls["n"] += 1
            if calls["n"] > 1 and (everything or calls["n"] == 2):
                raise OSError(errno.ENOSPC, "No space left on device")
            return real(fd)
        monkeypatch.setattr(files.os, "fsync", full)
    elif name:
        raise KeyError(name)


HELD: list[int] = []


@pytest.mark.parametrize("case", CASES, ids=[c.case for c in CASES])
def test_bad_input_one_line_and_the_run_folder_intact(case, runs, tmp_path, capsys, monkeypatch):
    out = tmp_path / "runs"
    target = target_folder(case, out)
    if case.folder != "none":
        shutil.copytree(runs["interrupted" if case.folder == "interrupted" else "finished"], target)
    if case.folder == "failed":
        summary = json.loads((target / "summary.json").read_text())
        (target / "summary.json").write_text(json.dumps({**summary, "status": "failed", "reason": "non-finite"}))
    _setup(case.setup, tmp_path, out, target, monkeypatch)
    fill = {"{out}": str(out), "{tmp}": str(tmp_path), "{run}": str(target)}
    argv = []
    for a in case.argv:
        for k, v in fill.items():
            a = a.replace(k, v)
        argv.append(a)
    message = case.message.replace("{tmp}", str(tmp_path))
    before = snapshot(tmp_path)
    capsys.readouterr()
    try:
        try:
            code = run.main(argv)
        except SystemExit as exc:
            code = exc.code
    finally:
        while HELD:
            os.close(HELD.pop())
    captured = capsys.readouterr()
    err = [ln for ln in captured.err.splitlines() if ln.strip()]
    assert code == case.code, captured.err
    assert len(err) == 1 and message in err[0], err
    assert "final score" not in captured.out
    after = snapshot(tmp_path)
    if case.code == 2:                    # bad input: nothing written, nothing removed, nothing changed
        assert after == before
    else:                                 # a failure during training: only the failing run's own folder is new
        assert {k: v for k, v in after.items() if k in before} == before
        failing = run_dir(out, _opt(argv, "--env", ""), _opt(argv, "--algo", ""), int(_opt(argv, "--seed", "0")))
        new = {Path(tmp_path / k) for k in after if k not in before}
        assert all(p == failing or failing in p.parents or p in failing.parents for p in new), new
        summary = failing / "summary.json"
        if "could not be written" in case.message:
            assert not summary.exists()
        else:
            assert json.loads(summary.read_text())["status"] == "failed"
        assert not list(failing.glob(".*.tmp")) and not (failing / ".lock").exists()


# --------------------------------------------------------------------------------------------
# docs/errors.md's table is this list
# --------------------------------------------------------------------------------------------

def cases_table() -> str:
    lines = ["| case | message (one line on stderr) | exit |", "|---|---|---|"]
    for c in CASES:
        lines.append(f"| {c.case.strip()} | `{c.message.replace('{tmp}/', '')}` | {c.code} |")
    return "\n".join(lines)


def page_table(text: str) -> str:
    after = text.split(ERRORS_HEADING, 1)[1]
    table = [ln for ln in after.splitlines() if ln.startswith("|")]
    start = after.splitlines().index(table[0])
    rows = []
    for ln in after.splitlines()[start:]:
        if not ln.startswith("|"):
            break
        rows.append(ln)
    return "\n".join(rows)


def test_the_errors_page_table_is_the_list_of_cases():
    assert page_table(ERRORS_PAGE.read_text()) == cases_table(), \
        "docs/errors.md's bad-input table differs from tests/test_cli.py's CASES; python tests/test_cli.py --write"


def test_every_row_has_a_distinct_case():
    assert len({c.case for c in CASES}) == len(CASES)
    assert {c.code for c in CASES} == {1, 2}


# --------------------------------------------------------------------------------------------
# The rest of the contract
# --------------------------------------------------------------------------------------------

def test_help_lists_algorithms_tasks_and_the_grid_report_explain_flags(capsys):
    assert run.main(["--help"]) == 0
    out = capsys.readouterr().out
    for word in (*run.ALGOS, "CartPole-v1", "Pong-RAM", "--algo ALGO --help", "--seeds", "--protocol", "--report",
                 "--report-out", "--workers", "--backend", "--ablation", "--explain RUN_DIR", "--seed", "--lam"):
        assert word in out, word


def test_unknown_task_is_a_task_error():
    with pytest.raises(TaskError, match="Valid tasks"):
        get_task("NoSuchTask-v9")


def test_resolve_fills_defaults_from_task_and_algorithm():
    task = get_task("CartPole-v1")
    a = resolve(CommonArgs(algo="h-dqn", env="CartPole-v1"), task)
    assert (a.beta0, a.lam, a.total_steps) == (0.6, 0.5, task.budget)
    assert a.weights_v == (0.25,) * 4
    b = resolve(CommonArgs(algo="pbrs-ppo", env="CartPole-v1", total_steps=1000), task)
    assert (b.beta0, b.lam, b.eval_every) == (0.0, 0.5, 100)
    assert resolve(CommonArgs(algo="dqn", env="CartPole-v1", device="cpu:0"), task).device == "cpu:0"
    for bad in ("tpu", "cpu:1", "cuda0"):
        with pytest.raises(UsageError, match="--device"):
            resolve(CommonArgs(algo="dqn", env="CartPole-v1", device=bad), task)
    for tag in ("beta0.25", "tune-learning-rate1e-4", "drop-sama", "a+b=c"):
        assert resolve(CommonArgs(algo="h-dqn", env="CartPole-v1", tag=tag), task).tag == tag
    for tag in ("..", "a/b", "a\\b", ".hidden", "x..y"):
        with pytest.raises(UsageError, match="--tag"):
            resolve(CommonArgs(algo="h-dqn", env="CartPole-v1", tag=tag), task)


def test_every_float_flag_of_every_algorithm_is_checked_for_finiteness():
    """No float argument of any algorithm escapes the finite check (a NaN defeats range comparisons)."""
    import dataclasses
    import importlib
    task, ctask = get_task("CartPole-v1"), get_task("Pendulum-v1")
    for name, module in run.ALGOS.items():
        cls = importlib.import_module(module).Args
        t = ctask if name.endswith("sac") else task
        for f in dataclasses.fields(cls):
            if f.type in ("float", "typing.Optional[float]") and f.metadata.get("cli", True):
                args = cls(algo=name, env=t.name, **{f.name: float("nan")})
                with pytest.raises(UsageError, match=f"--{f.name.replace('_', '-')}"):
                    resolve(args, t)


def test_sac_lr_is_an_alias_of_learning_rate():
    import argparse

    from algorithms import sac
    from runkeeper.cli import add_dataclass_args, from_namespace
    parser = argparse.ArgumentParser()
    add_dataclass_args(parser, sac.Args)
    for flag in ("--lr", "--learning-rate"):
        args = from_namespace(sac.Args, parser.parse_args(["--algo", "sac", "--env", "Pendulum-v1", flag, "1e-3"]))
        assert args.learning_rate == 1e-3


def test_a_stale_lock_of_a_killed_process_is_taken_over(tmp_path, capsys):
    """SIGKILL leaves .lock behind; the kernel dropped its flock, so the next run takes it over."""
    folder = tmp_path / "f"
    holder = subprocess.Popen([sys.executable, "-c", "import sys; sys.path.insert(0, sys.argv[1]);"
                               "from runkeeper.files import FolderLock; FolderLock(sys.argv[2]);"
                               "print('locked', flush=True); sys.stdin.read()", str(ROOT), str(folder)],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        from runkeeper.files import FolderBusy, FolderLock
        with pytest.raises(FolderBusy, match=f"pid {holder.pid}"):
            FolderLock(folder)
    finally:
        holder.kill()
        holder.wait()
    assert (folder / ".lock").read_text().strip() == str(holder.pid)      # left behind by the SIGKILL
    lock = FolderLock(folder)
    assert (folder / ".lock").read_text().strip() == str(os.getpid())
    lock.release()
    assert not (folder / ".lock").exists()


def test_stale_temporaries_are_removed_and_files_get_the_umask_mode(runs, tmp_path):
    """A SIGKILL during a checkpoint write leaves .checkpoint.pt*.tmp; the next start removes it.
    Atomically written files get the mode a plain open() would give (0644 under umask 022)."""
    from runkeeper.files import FILE_MODE
    out = tmp_path / "runs"
    folder = run_dir(out, "CartPole-v1", "h-dqn", 0)
    shutil.copytree(runs["interrupted"], folder)
    (folder / ".checkpoint.ptab12cd.tmp").write_bytes(b"half a checkpoint")
    assert run.main([a.replace("{out}", str(out)) for a in BASE] + ["--checkpoint-every", "100"]) == 0
    assert not list(folder.glob(".*.tmp")) and not (folder / ".lock").exists()
    for name in ("config.json", "summary.json", "evals.csv"):
        assert (folder / name).stat().st_mode & 0o777 == FILE_MODE, name


def test_resume_with_out_and_predicates_spelled_differently(runs, tmp_path, monkeypatch, capsys):
    """``--out ./sp/`` is ``--out sp`` and ``./examples/x.py`` is ``examples/../examples/x.py``."""
    monkeypatch.chdir(tmp_path)
    shutil.copytree(ROOT / "examples", tmp_path / "examples")
    argv = [a for a in BASE if a not in ("--out", "{out}")] + ["--checkpoint-every", "100"]
    assert run.main(argv + ["--predicates", "examples/my_predicates.py:CalmPole", "--out", "sp"]) == 0
    folder = run_dir(tmp_path / "sp", "CartPole-v1", "h-dqn", 0)
    (folder / "summary.json").unlink()                              # as if killed after the checkpoint
    again = ["--predicates", "./examples/../examples/my_predicates.py:CalmPole", "--out", "./sp/", "--resume"]
    assert run.main(argv + again) == 0, capsys.readouterr().err
    assert json.loads((folder / "summary.json").read_text())["status"] == "finished"


def test_fresh_starts_a_finished_run_over(runs, tmp_path):
    out = tmp_path / "runs"
    folder = run_dir(out, "CartPole-v1", "h-dqn", 0)
    shutil.copytree(runs["finished"], folder)
    (folder / "marker").write_text("not a run file")
    assert run.main([a.replace("{out}", str(out)) for a in BASE] + ["--fresh"]) == 0
    assert json.loads((folder / "summary.json").read_text())["status"] == "finished"
    assert (folder / "marker").exists()              # only the run's own files are replaced


def test_minigrid_ids_run_as_generic_tasks(tmp_path):
    """docs/paper-to-code.md, "The tasks": any registered gymnasium id with array observations runs; MiniGrid's own Dict
    observation is replaced by the full-grid RGB view of the DoorKey tasks."""
    task = get_task("MiniGrid-Empty-5x5-v0")
    assert task.network == "cnn" and task.action == "discrete"
    assert run.main(["--algo", "ppo", "--env", "MiniGrid-Empty-5x5-v0", "--total-steps", "32", "--num-envs", "2",
                     "--steps-per-update", "32", "--minibatch-size", "16", "--update-epochs", "1",
                     "--eval-every", "32", "--eval-episodes", "1", "--device", "cpu:0", "--quiet",
                     "--out", str(tmp_path)]) == 0


def test_generic_gymnasium_id_runs_with_zero_potential():
    task = get_task("Acrobot-v1")
    assert task.predicate_names == () and task.action == "discrete"
    env = task.make_env()
    _, info = env.reset(seed=0)
    assert info["phi"] == 0.0
    json.dumps(task.note)


def test_own_predicates_from_a_file_swap_in():
    from run import resolve_task
    task = resolve_task(CommonArgs(algo="h-ppo", env="CartPole-v1", predicates="examples/my_predicates.py:CalmPole"),
                        get_task("CartPole-v1"))
    assert task.predicate_names == ("calm", "upright")
    env = task.make_env(alpha=(0.25, 0.75))
    _, info = env.reset(seed=0)
    assert 0.0 <= info["phi"] <= 1.0 and info["psi"].shape == (2,)
    for bad, msg in (("examples/my_predicates.py", "FILE.py:CLASS"), ("nofile.py:X", "no such file"),
                     ("examples/my_predicates.py:np", "not a PredicateSet"), ("no_such_module_q:X", "cannot import")):
        with pytest.raises(UsageError, match=msg):
            resolve_task(CommonArgs(predicates=bad), get_task("CartPole-v1"))


def test_corrupt_inverts_a_seeded_subset_and_is_recorded():
    from run import resolve_task
    clean = get_task("CartPole-v1")
    task = resolve_task(CommonArgs(env="CartPole-v1", corrupt=0.25, seed=7), clean)
    assert "corrupted (inverted) predicates:" in task.note
    e_clean, e_bad = clean.make_env(), task.make_env()
    _, i_clean = e_clean.reset(seed=0)
    _, i_bad = e_bad.reset(seed=0)
    changed = np.isclose(i_bad["psi"], 1.0 - i_clean["psi"]) & ~np.isclose(i_bad["psi"], i_clean["psi"])
    assert changed.sum() == 1
    for bad in (1.5, -0.1):
        with pytest.raises(UsageError, match="--corrupt"):
            resolve_task(CommonArgs(env="CartPole-v1", corrupt=bad), clean)
    with pytest.raises(UsageError, match="no predicates"):
        resolve_task(CommonArgs(env="Acrobot-v1", corrupt=0.25), get_task("Acrobot-v1"))


if __name__ == "__main__":
    # print the table, or write it into docs/errors.md with --write
    table = cases_table()
    if "--write" in sys.argv:
        text = ERRORS_PAGE.read_text()
        ERRORS_PAGE.write_text(text.replace(page_table(text), table))
        print(f"docs/errors.md: {len(CASES)} rows written")
    else:
        print(table)
