"""Reliability and the audit trail for the policy-gradient family (ppo.py, a2c.py, rnd_ppo.py):

* a run killed with SIGKILL after a checkpoint and started again with the same command ends with
  the same evals.csv and train.csv as an uninterrupted run (ppo, a2c; CartPole-v1 pickles exactly);
* SIGTERM writes a checkpoint, exits 143 without summary.json, and the continuation is exact,
  the HP memory, the prior's normaliser and the audit trail included (h-a2c);
* an injected NaN stops the run, marks summary.json failed with the quantity and the step, and
  keeps the last good checkpoint (ppo, a2c, rnd-ppo);
* bad input found inside ``train`` (an unusable --out, a continuation with other arguments) is one
  line and exit status 2;
* the audit trail of a real h-ppo run is exact (components - log Z = log-odds), bounded, readable
  by --explain, and changes nothing in the run.
"""
import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import TIME_COLUMNS
import run as entry
from runkeeper.audit import AUDIT_FILE, TRACE_FILE, check_record, read_audit
from runkeeper.checkpoint import load_checkpoint
from runkeeper.runlog import run_dir

ROOT = Path(__file__).resolve().parents[1]
PPO_TINY = ["--num-envs", "2", "--steps-per-update", "32", "--minibatch-size", "16", "--update-epochs", "2"]
# per algorithm: flags of a short CartPole run that checkpoints every 512 steps and evaluates every 256
CONFIGS = {
    "ppo": [*PPO_TINY, "--total-steps", "1536"],
    "a2c": ["--total-steps", "2000"],
    "h-a2c": ["--total-steps", "2000"],
    "rnd-ppo": [*PPO_TINY, "--total-steps", "1024"],
}
COMMON = ["--env", "CartPole-v1", "--seed", "0", "--quiet", "--no-early-stop", "--eval-every", "256",
          "--eval-episodes", "1", "--checkpoint-every", "512", "--audit-records", "50"]


def argv(algo, out, *extra):
    return ["--algo", algo, *COMMON, *CONFIGS.get(algo, []), "--out", str(out), *extra]


def read_csv(path, drop):
    with open(path) as fh:
        return [{k: v for k, v in r.items() if k not in drop} for r in csv.DictReader(fh)]


def same_run(a: Path, b: Path) -> None:
    """Equal evals.csv (but wall_s) and train.csv (but sps), and no step repeated in evals.csv."""
    ev_a, ev_b = read_csv(a / "evals.csv", TIME_COLUMNS), read_csv(b / "evals.csv", TIME_COLUMNS)
    steps = [int(r["step"]) for r in ev_b]
    assert steps == sorted(set(steps)), steps
    assert ev_a == ev_b
    assert read_csv(a / "train.csv", ("sps",)) == read_csv(b / "train.csv", ("sps",))
    summary = json.loads((b / "summary.json").read_text())
    assert summary["status"] == "finished"
    # CPU seconds of the process, over every segment of a resumed run (the checkpoint carries them)
    assert isinstance(summary["cpu_s"], float) and 0 < summary["cpu_s"] < 10 * summary["wall_s"] + 10


def start_and_wait_for_checkpoint(cmd, folder: Path, timeout=60.0):
    """Start ``run.py`` in a subprocess and return it once ``checkpoint.pt`` exists and an evaluation
    after the first checkpoint (step 512) was logged, so that rows past the checkpoint exist."""
    proc = subprocess.Popen([sys.executable, str(ROOT / "run.py"), *cmd], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        evals = folder / "evals.csv"
        if (folder / "checkpoint.pt").exists() and evals.exists() and "\n768," in evals.read_text():
            return proc
        if proc.poll() is not None:
            break
        time.sleep(0.01)                                 # polling only
    proc.kill()
    out, err = proc.communicate()
    pytest.fail(f"no checkpoint appeared (rc {proc.returncode}): {err[-2000:]}")


@pytest.mark.parametrize("algo", ["ppo", "a2c"])
def test_sigkill_then_resume_gives_the_uninterrupted_run(algo, tmp_path, capsys):
    ref = tmp_path / "ref"
    assert entry.main(argv(algo, ref)) == 0
    killed = tmp_path / "killed"
    folder = run_dir(killed, "CartPole-v1", algo, 0)
    proc = start_and_wait_for_checkpoint(argv(algo, killed), folder)
    proc.send_signal(signal.SIGKILL)
    proc.communicate()
    assert proc.returncode == -signal.SIGKILL
    assert not (folder / "summary.json").exists()
    # a continuation with other arguments is refused in one line naming the flag
    with pytest.raises(SystemExit) as exc:
        entry.main(argv(algo, killed, "--learning-rate", "0.01"))
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--learning-rate" in err[0] and "--fresh" in err[0]
    # the same command again continues from the checkpoint
    assert entry.main(argv(algo, killed)) == 0
    same_run(run_dir(ref, "CartPole-v1", algo, 0), folder)


@pytest.mark.parametrize("first", [(), ("--fast-prior",)], ids=["reference", "compiled-then-reference"])
def test_sigterm_checkpoints_and_exits_then_resume_is_exact_with_prior_and_audit(first, tmp_path):
    """The continuation may change the prior's path (--fast-prior is in RESUME_FREE): a run stopped
    on the compiled path continues on the reference and ends as the uninterrupted reference run."""
    from hp_hr.speed import available
    if first and not available():
        pytest.skip("numba is not installed")
    algo = "h-a2c"
    ref = tmp_path / "ref"
    assert entry.main(argv(algo, ref)) == 0
    out = tmp_path / "term"
    folder = run_dir(out, "CartPole-v1", algo, 0)
    proc = start_and_wait_for_checkpoint(argv(algo, out, *first), folder)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert "SIGTERM" in err and "same command" in err
    assert not (folder / "summary.json").exists()
    ckpt = load_checkpoint(folder)
    assert json.loads((folder / "config.json").read_text())["args"]["fast_prior"] is bool(first)
    assert {"agent", "optimizer", "hook"} <= set(ckpt["parts"])
    assert ckpt["parts"]["hook"]["memory"]["table"][0].sum() > 0        # the hashed memory was fed
    assert ckpt["envs"] is not None and ckpt["rng"] and {"obs", "info", "phi_s", "window"} <= set(ckpt["loop"])
    assert ckpt["step"] % 40 == 0 and ckpt["step"] >= 520                # an update boundary after a save
    assert entry.main(argv(algo, out)) == 0
    ref_folder = run_dir(ref, "CartPole-v1", algo, 0)
    same_run(ref_folder, folder)
    # the audit trail continues with no repeated and no lost record: it equals the uninterrupted one,
    # and so does the trace of whole episodes with its frames (rendered from copies of the envs, which
    # therefore still pickle into the checkpoint)
    assert (folder / AUDIT_FILE).read_text() == (ref_folder / AUDIT_FILE).read_text()
    assert (folder / TRACE_FILE).read_text() == (ref_folder / TRACE_FILE).read_text()


def nan_after(k):
    """Test-only fault for ``torch.optim.Adam.step``: after ``k`` steps the first parameter is NaN."""
    real, calls = torch.optim.Adam.step, [0]

    def step(opt, *a, **kw):
        out = real(opt, *a, **kw)
        calls[0] += 1
        if calls[0] == k:
            with torch.no_grad():
                opt.param_groups[0]["params"][0].fill_(float("nan"))
        return out
    return step


@pytest.mark.parametrize("algo,k", [("ppo", 70), ("a2c", 20), ("rnd-ppo", 70)])
def test_injected_nan_stops_marks_failed_and_keeps_the_good_checkpoint(algo, k, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(torch.optim.Adam, "step", nan_after(k))
    assert entry.main(argv(algo, tmp_path)) == 1
    folder = run_dir(tmp_path, "CartPole-v1", algo, 0)
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["status"] == "failed"
    assert summary["reason"].startswith("non-finite ") and " at step " in summary["reason"]
    failed_at = int(summary["reason"].rsplit(" ", 1)[1])
    err = capsys.readouterr().err
    assert summary["reason"] in err and "last good checkpoint" in err
    ckpt = load_checkpoint(folder)
    assert ckpt["step"] < failed_at
    assert all(torch.isfinite(v).all() for v in ckpt["parts"]["agent"].values())


def test_an_unusable_out_is_a_one_line_error_before_training(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    with pytest.raises(SystemExit) as exc:
        entry.main(argv("ppo", blocker / "runs"))
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--out" in err[0]


# ---- the audit trail (Sec. III-D) -------------------------------------------------------------

AUDIT_RUN = ["--env", "CartPole-v1", "--seed", "0", "--quiet", "--no-early-stop", *PPO_TINY,
             "--total-steps", "512", "--eval-every", "256", "--eval-episodes", "1"]


def test_h_ppo_audit_is_exact_bounded_and_explained(tmp_path, capsys):
    assert entry.main(["--algo", "h-ppo", *AUDIT_RUN, "--out", str(tmp_path), "--audit-records", "20"]) == 0
    folder = run_dir(tmp_path, "CartPole-v1", "h-ppo", 0)
    header, records = read_audit(folder)
    decisions = [r for r in records if r["kind"] == "decision"]
    rewards = [r for r in records if r["kind"] == "reward"]
    assert header["predicates"] == ["upright", "centred"] and header["lam"] == 0.5
    assert 10 <= len(decisions) <= 20 and 10 <= len(rewards) <= 20          # bounded by --audit-records
    assert all(check_record(r) for r in decisions)                           # components - log Z = log-odds
    for r in decisions:
        assert abs(np.log(r["p_prior"] / r["p_base"]) - r["log_odds"]) < 1e-6
        assert r["beta"] > 0 and r["branch"] == "sample"
    # an empty memory scores every action alike (CartPole has no lookahead); once it holds TD errors it does not
    assert sum(any(v != 0 for v in r["components"].values()) for r in decisions) >= len(decisions) // 2
    for r in rewards:
        assert abs(sum(r["increments"].values()) - (r["shaped"] - r["reward"])) < 1e-6
    capsys.readouterr()
    assert entry.main(["--explain", str(folder), "--last", "6"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 6
    assert any("chose action" in ln and "for:" in ln and "against:" in ln for ln in lines)
    assert any("paid by:" in ln and ("upright" in ln or "centred" in ln) for ln in lines)


def test_continuous_h_ppo_audits_the_candidate_pick(tmp_path):
    args = ["--algo", "h-ppo", "--env", "Pendulum-v1", "--seed", "0", "--quiet", "--no-early-stop", *PPO_TINY,
            "--total-steps", "128", "--eval-every", "128", "--eval-episodes", "1", "--hp-candidates", "4",
            "--out", str(tmp_path)]
    assert entry.main(args) == 0
    header, records = read_audit(run_dir(tmp_path, "Pendulum-v1", "h-ppo", 0))
    assert header["action_names"] == [f"candidate {k} of 4" for k in range(4)]
    assert all(r["branch"] == "sir" for r in records if r["kind"] == "decision")
    decisions = [r for r in records if r["kind"] == "decision"]
    assert decisions and all(check_record(r) for r in decisions)
    assert all(abs(r["p_base"] - 0.25) < 1e-9 for r in decisions)            # pi_theta drew the 4 candidates


def test_the_audit_changes_nothing_in_the_run(tmp_path):
    for flag in ("--audit", "--no-audit"):
        assert entry.main(["--algo", "h-ppo", *AUDIT_RUN, "--out", str(tmp_path / flag), flag]) == 0
    on, off = (run_dir(tmp_path / f, "CartPole-v1", "h-ppo", 0) for f in ("--audit", "--no-audit"))
    assert (on / AUDIT_FILE).exists() and not (off / AUDIT_FILE).exists()
    assert read_csv(on / "evals.csv", TIME_COLUMNS) == read_csv(off / "evals.csv", TIME_COLUMNS)
    assert read_csv(on / "train.csv", ("sps",)) == read_csv(off / "train.csv", ("sps",))


def test_an_env_that_cannot_be_saved_resumes_with_fresh_episodes_and_finishes(tmp_path, capsys):
    """LunarLander (Box2D) does not pickle: the checkpoint holds no env state, the continuation
    resets the envs (not bit-exact, as the README says) and still finishes with a clean log."""
    from predicates.registry import all_tasks
    if "LunarLander-v2" not in all_tasks():
        pytest.skip("LunarLander-v2 is not registered")
    args = ["--algo", "ppo", "--env", "LunarLander-v2", "--seed", "0", "--quiet", "--no-early-stop", *PPO_TINY,
            "--total-steps", "128", "--eval-every", "64", "--eval-episodes", "1", "--checkpoint-every", "96",
            "--out", str(tmp_path)]
    assert entry.main(args) == 0
    folder = run_dir(tmp_path, "LunarLander-v2", "ppo", 0)
    ckpt = load_checkpoint(folder)
    assert ckpt["envs"] is None and ckpt["step"] == 96
    (folder / "summary.json").unlink()                  # as if the run had been killed after its checkpoint
    capsys.readouterr()
    assert entry.main(args) == 0
    assert "freshly reset episodes (the continuation is not bit-identical)" in capsys.readouterr().err
    assert [int(r["step"]) for r in read_csv(folder / "evals.csv", ())] == [0, 64, 128]
    assert json.loads((folder / "summary.json").read_text())["status"] == "finished"
