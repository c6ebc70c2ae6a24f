"""Reliability (issue 9) and the audit trail (issue 10) of algorithms/sac.py: SIGKILL and SIGTERM
with exact resumption on Pendulum-v1, refused resumptions, the non-finite guard, the output-folder
check, and ``--explain`` on a real H-SAC run.

One small H-SAC configuration serves all resumption tests: updates from step 60, a replay of 100
transitions (so the ring has wrapped when the checkpoint at step 150 is taken), evaluations and
checkpoints every 150 steps, 300 steps in all.
"""
from __future__ import annotations

import csv
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import run as run_py
from algorithms import sac
from conftest import TIME_COLUMNS
from runkeeper.audit import AUDIT_FILE, check_record, read_audit
from runkeeper.checkpoint import CHECKPOINT_FILE, load_checkpoint

ROOT = Path(__file__).resolve().parents[1]
SMALL = ["--algo", "h-sac", "--env", "Pendulum-v1", "--total-steps", "300", "--learning-starts", "60",
         "--batch-size", "32", "--buffer-size", "100", "--eval-every", "150", "--eval-episodes", "1",
         "--log-every", "50", "--checkpoint-every", "150", "--audit-records", "100", "--no-early-stop", "--quiet"]


def folder(out: Path, algo: str = "h-sac", env: str = "Pendulum-v1") -> Path:
    return out / env / algo / "seed0"


def table(path: Path, drop: str) -> list[list[str]]:
    """A CSV's rows without its timing columns (wall_s and eval_s of evals.csv, sps of train.csv;
    ``drop`` names one that must be there)."""
    with open(path) as fh:
        rows = list(csv.reader(fh))
    assert drop in rows[0]
    keep = [i for i, col in enumerate(rows[0]) if col not in TIME_COLUMNS]
    return [[r[i] for i in keep] for r in rows]


def same_run(a: Path, b: Path) -> None:
    """Two run folders hold the same results: evals, training rows and audit trail, row for row."""
    assert table(a / "evals.csv", "wall_s") == table(b / "evals.csv", "wall_s")
    assert table(a / "train.csv", "sps") == table(b / "train.csv", "sps")
    assert (a / AUDIT_FILE).read_text() == (b / AUDIT_FILE).read_text()


def start(out: Path, *extra: str) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "run.py", *SMALL, "--out", str(out), *extra], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_for_checkpoint(proc: subprocess.Popen, path: Path, timeout: float = 120.0) -> None:
    """Poll until the first checkpoint exists (it appears complete: written, then renamed)."""
    deadline = time.monotonic() + timeout
    while not path.exists():
        assert proc.poll() is None, f"the run ended before its first checkpoint: {proc.communicate()}"
        assert time.monotonic() < deadline, "no checkpoint within the timeout"
        time.sleep(0.01)


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """The uninterrupted run (in-process)."""
    out = tmp_path_factory.mktemp("sac_reference")
    assert run_py.main([*SMALL, "--out", str(out)]) == 0
    return folder(out)


# ---- SIGKILL after the first checkpoint, then the same command: the uninterrupted run, row for row ----

def test_sigkill_then_resume_equals_the_uninterrupted_run(tmp_path, reference):
    proc = start(tmp_path)
    ckpt = folder(tmp_path) / CHECKPOINT_FILE
    wait_for_checkpoint(proc, ckpt)
    proc.kill()                                                      # SIGKILL: no handler runs
    proc.wait()
    assert not (folder(tmp_path) / "summary.json").exists()          # it really was cut short
    saved = load_checkpoint(folder(tmp_path))
    replay = saved["parts"]["replay"]                                # 150 steps in a ring of 100 rows
    assert saved["step"] == 150 and replay["full"] and replay["pos"] == 50 and len(replay["fields"]["obs"]) == 100
    assert saved["envs"] is not None                                 # Pendulum's envs restore exactly

    assert run_py.main([*SMALL, "--out", str(tmp_path)]) == 0        # the same command resumes
    same_run(reference, folder(tmp_path))
    steps = [int(r[0]) for r in table(folder(tmp_path) / "evals.csv", "wall_s")[1:]]
    assert steps == [0, 150, 300]                                    # no duplicated, no missing rows
    summary = json.loads((folder(tmp_path) / "summary.json").read_text())
    assert summary["status"] == "finished" and summary["budget_used"] == 300


# ---- SIGTERM: checkpoint at once, exit 143, say how to resume; other arguments are refused ---------

def test_sigterm_checkpoints_exits_143_and_resumes_exactly(tmp_path, reference, capsys):
    proc = start(tmp_path)
    wait_for_checkpoint(proc, folder(tmp_path) / CHECKPOINT_FILE)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert "SIGTERM at step" in err and "run the same command again to resume" in err
    assert not (folder(tmp_path) / "summary.json").exists()
    assert load_checkpoint(folder(tmp_path))["step"] >= 150

    # a different budget or learning rate would silently make another run: refused with exit 2
    with pytest.raises(SystemExit) as exc:
        run_py.main([*SMALL, "--out", str(tmp_path), "--lr", "1e-3"])       # the old name of --learning-rate
    assert exc.value.code == 2 and "--learning-rate 0.0003 (now 0.001)" in capsys.readouterr().err

    assert run_py.main([*SMALL, "--out", str(tmp_path), "--resume"]) == 0
    same_run(reference, folder(tmp_path))


def test_a_checkpoint_of_another_version_is_refused(tmp_path, reference, capsys):
    """A checkpoint.pt from another version of the code (format differs) or that cannot be read: one
    line naming the file and --fresh, exit 2, and the folder is left as it is."""
    proc = start(tmp_path)
    ckpt = folder(tmp_path) / CHECKPOINT_FILE
    wait_for_checkpoint(proc, ckpt)
    proc.kill()
    proc.wait()
    saved = load_checkpoint(folder(tmp_path))
    torch.save({**saved, "format": -1}, ckpt)
    with pytest.raises(SystemExit) as exc:
        run_py.main([*SMALL, "--out", str(tmp_path)])
    assert exc.value.code == 2 and "another version of this code" in capsys.readouterr().err
    ckpt.write_bytes(b"not a checkpoint")
    with pytest.raises(SystemExit) as exc:
        run_py.main([*SMALL, "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "cannot be read" in err and "--fresh" in err
    assert ckpt.read_bytes() == b"not a checkpoint"


# ---- the audit trail draws nothing and changes nothing ----------------------------------------------

def test_no_audit_gives_the_same_run(tmp_path, reference):
    assert run_py.main([*SMALL, "--out", str(tmp_path), "--no-audit"]) == 0
    assert not (folder(tmp_path) / AUDIT_FILE).exists()
    assert table(reference / "evals.csv", "wall_s") == table(folder(tmp_path) / "evals.csv", "wall_s")
    assert table(reference / "train.csv", "sps") == table(folder(tmp_path) / "train.csv", "sps")


# ---- the non-finite guard ---------------------------------------------------------------------------

def test_a_nan_stops_the_run_marks_it_failed_and_keeps_the_checkpoint(tmp_path, monkeypatch, capsys):
    """From the 140th update on, the TD target is NaN (a test-only injection): the critic loss is
    caught before any optimiser step uses it.  Updates run from step 60, so the 140th is at step 199,
    after the checkpoint at step 100."""
    real, calls = sac.soft_td_target, []

    def poisoned(*a, **kw):
        calls.append(1)
        y = real(*a, **kw)
        return y * float("nan") if len(calls) >= 140 else y

    monkeypatch.setattr(sac, "soft_td_target", poisoned)
    argv = [*SMALL, "--algo", "sac", "--out", str(tmp_path), "--checkpoint-every", "100"]
    assert run_py.main(argv) == 1                                    # non-zero exit status
    err = capsys.readouterr().err
    assert "non-finite critic loss at step 199" in err and "failed" in err
    summary = json.loads((folder(tmp_path, "sac") / "summary.json").read_text())
    assert summary["status"] == "failed" and summary["reason"] == "non-finite critic loss at step 199"
    kept = load_checkpoint(folder(tmp_path, "sac"))                  # the last good checkpoint
    assert kept["step"] == 100
    assert all(torch.isfinite(v).all() for v in kept["parts"]["actor"].values())
    assert all(torch.isfinite(v).all() for v in kept["parts"]["critic"].values())


def test_grad_norm_reads_the_gradients_without_changing_them():
    net = torch.nn.Linear(3, 2)
    net(torch.ones(4, 3)).sum().backward()
    grads = [p.grad.clone() for p in net.parameters()]
    expect = torch.sqrt(sum((g ** 2).sum() for g in grads))
    torch.testing.assert_close(sac.grad_norm(net), expect)
    assert all(torch.equal(p.grad, g) for p, g in zip(net.parameters(), grads))


# ---- the output folder is checked before anything runs ----------------------------------------------

def test_an_unusable_out_exits_2_before_training(tmp_path, capsys, monkeypatch):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    with pytest.raises(SystemExit) as exc:
        run_py.main([*SMALL, "--out", str(blocker / "runs")])
    assert exc.value.code == 2 and "--out: cannot write" in capsys.readouterr().err

    from runkeeper import keeper as keeper_mod
    monkeypatch.setattr(keeper_mod, "part_bytes", lambda *a: 2 ** 62)
    with pytest.raises(SystemExit) as exc:
        run_py.main([*SMALL, "--out", str(tmp_path / "runs")])
    assert exc.value.code == 2 and "MiB free" in capsys.readouterr().err
    assert not (tmp_path / "runs" / "Pendulum-v1").exists()          # nothing was started


def test_disk_estimate_covers_two_checkpoints_of_the_full_replay():
    """BipedalWalker-v3's sizes: 1e6 transitions of 24 floats, 4 action floats and 26 bytes of fields
    (with the HP extras), the replay charged in full for a 3M-step run."""
    from gymnasium import spaces
    from runkeeper.keeper import part_bytes
    from runkeeper.replay import ReplayBuffer
    rb = ReplayBuffer(1_000_000, 1, spaces.Box(-1, 1, (24,), np.float32), spaces.Box(-1, 1, (4,), np.float32),
                      extras=("reward", "phi_s", "phi_next", "violation"))
    replay = 1_000_000 * (24 * 4 + 4 * 4 + 4 + 1 + 1 + 16)
    assert replay <= part_bytes(rb, 3_000_000) < replay + 2 ** 20
    assert part_bytes(rb, 1_000) < 2 ** 18                           # a short run: the rows it can fill


# ---- --explain on a real H-SAC run with shaping ------------------------------------------------------

def test_explain_on_a_real_hsac_run_and_a_box2d_resume(tmp_path, capsys):
    """LunarLanderContinuous-v2 has four predicates, so both decision and reward records appear."""
    env = "LunarLanderContinuous-v2"
    argv = ["--algo", "h-sac", "--env", env, "--out", str(tmp_path), "--total-steps", "300",
            "--learning-starts", "100", "--batch-size", "32", "--eval-every", "150", "--eval-episodes", "1",
            "--audit-records", "20", "--checkpoint-every", "150", "--no-early-stop", "--quiet"]
    assert run_py.main(argv) == 0
    run_dir = folder(tmp_path, "h-sac", env)
    header, records = read_audit(run_dir)
    decisions = [r for r in records if r["kind"] == "decision"]
    rewards = [r for r in records if r["kind"] == "reward"]
    assert header["predicates"] == ["pad_proximity", "upright", "slow", "legs_down"]
    assert 0 < len(decisions) <= 20 and 0 < len(rewards) <= 20     # bounded by --audit-records
    assert all(r["step"] >= 100 for r in decisions)                  # SIR acts after the warm-start
    for r in decisions:
        assert check_record(r)                                       # components - log Z = log-odds
        assert r["p_base"] == pytest.approx(1 / 16)                  # uniform over the K candidates
        assert np.log(r["p_prior"] / r["p_base"]) == pytest.approx(r["log_odds"], abs=1e-9)
    for r in rewards:
        assert sum(r["increments"].values()) == pytest.approx(r["shaped"] - r["reward"], abs=1e-9)
    assert any(any(v != 0 for v in r["increments"].values()) for r in rewards)

    capsys.readouterr()
    assert run_py.main(["--explain", str(run_dir), "--last", "6"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 6
    assert run_py.main(["--explain", str(run_dir), "--step", str(decisions[0]["step"])]) == 0
    out = capsys.readouterr().out
    assert re.search(r"chose action \d+ \(candidate \d+ of 16\) \[SIR pick among the candidates\]; prior made it x[\d.]+ as likely", out)
    assert "for:" in out and "against:" in out
    assert run_py.main(["--explain", str(run_dir), "--step", str(rewards[-1]["step"])]) == 0
    assert "paid by:" in capsys.readouterr().out

    # Box2D envs cannot be restored: a resumed run starts fresh episodes, says so, and finishes
    # (simulated interruption: the finished run's summary.json is removed; its last checkpoint is at 150)
    (run_dir / "summary.json").unlink()
    assert run_py.main(argv) == 0
    assert "cannot be saved; resuming at step 150 with freshly reset episodes" in capsys.readouterr().err
    steps = [int(r[0]) for r in table(run_dir / "evals.csv", "wall_s")[1:]]
    assert steps == [0, 150, 300]                                    # no duplicated, no missing rows
    _, again = read_audit(run_dir)
    assert [r for r in again if r["step"] < 150] == [r for r in records if r["step"] < 150]
    assert all(check_record(r) for r in again if r["kind"] == "decision")
    assert json.loads((run_dir / "summary.json").read_text())["status"] == "finished"
