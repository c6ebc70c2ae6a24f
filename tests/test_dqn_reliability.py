"""Reliability (issue 9) and the audit trail (issue 10) of algorithms/dqn.py: SIGKILL and resume,
SIGTERM, non-finite guards, the output-folder check, refused resumptions, ``--explain``."""
from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import run as run_py
from algorithms import dqn
from conftest import TIME_COLUMNS
from runkeeper import checkpoint as ckpt_mod
from runkeeper import keeper as keeper_mod
from runkeeper.audit import AUDIT_FILE, check_record, read_audit
from runkeeper.checkpoint import CHECKPOINT_FILE, load_checkpoint
from runkeeper.cli import UsageError, resolve
from predicates import registry

ROOT = Path(__file__).resolve().parents[1]

# a small CartPole configuration: updates from step 100, an evaluation every 250 steps
SMALL = ["--env", "CartPole-v1", "--total-steps", "1000", "--eval-every", "250", "--eval-episodes", "2",
         "--learning-starts", "100", "--buffer-size", "2000", "--batch-size", "16", "--target-update", "100",
         "--epsilon-steps", "500", "--log-every", "100", "--checkpoint-every", "250", "--audit-records", "50",
         "--quiet", "--no-early-stop"]


def rows(path: Path, drop: tuple[str, ...] = ()) -> list[dict]:
    with open(path) as fh:
        return [{k: v for k, v in r.items() if k not in drop} for r in csv.DictReader(fh)]


def folder(out: Path, algo: str) -> Path:
    return out / "CartPole-v1" / algo / "seed0"


def make_args(argv: list[str]) -> tuple[dqn.Args, object]:
    """Args as run.py builds them, from a list of flags."""
    import argparse
    from runkeeper.cli import add_dataclass_args, from_namespace
    parser = argparse.ArgumentParser()
    add_dataclass_args(parser, dqn.Args)
    args = from_namespace(dqn.Args, parser.parse_args(argv))
    task = registry.get_task(args.env)
    args = resolve(args, task)
    dqn.validate(args, task)
    return args, task


# ---- SIGKILL in a subprocess, then the same command: the uninterrupted run, row for row ------------

def test_sigkill_then_resume_equals_the_uninterrupted_run(tmp_path):
    argv = ["--algo", "h-dqn"] + SMALL + ["--total-steps", "600", "--eval-every", "200", "--checkpoint-every", "200"]
    ref, killed = tmp_path / "ref", tmp_path / "killed"
    assert run_py.main(argv + ["--out", str(ref)]) == 0            # uninterrupted, same seed

    cmd = [sys.executable, str(ROOT / "run.py")] + argv + ["--out", str(killed)]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    ck = folder(killed, "h-dqn") / CHECKPOINT_FILE
    deadline = time.monotonic() + 120
    while not ck.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)                                           # polling only, no timing assumption
    assert proc.poll() is None, "the run ended before its first checkpoint: " + proc.stderr.read().decode()
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    proc.stderr.close()
    assert not (folder(killed, "h-dqn") / "summary.json").exists()
    step = load_checkpoint(folder(killed, "h-dqn"))["step"]
    assert 200 <= step < 600

    res = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    a, b = folder(ref, "h-dqn"), folder(killed, "h-dqn")
    assert json.loads((b / "summary.json").read_text())["status"] == "finished"
    ev = rows(b / "evals.csv", drop=TIME_COLUMNS)
    assert [int(r["step"]) for r in ev] == [0, 200, 400, 600]      # no duplicated, no missing row
    assert ev == rows(a / "evals.csv", drop=TIME_COLUMNS)
    assert rows(b / "train.csv", drop=("sps",)) == rows(a / "train.csv", drop=("sps",))
    assert (b / AUDIT_FILE).read_text() == (a / AUDIT_FILE).read_text()


# ---- SIGTERM: checkpoint, one line, non-zero exit, no summary.json; then resume ---------------------

def term_after_first_checkpoint(monkeypatch) -> None:
    """Send this process SIGTERM right after the run's first checkpoint is written."""
    real_save, sent = ckpt_mod.save_checkpoint, []

    def save_then_term(run_dir, state):
        path = real_save(run_dir, state)
        if not sent:
            sent.append(state["step"])
            os.kill(os.getpid(), signal.SIGTERM)
        return path
    monkeypatch.setattr(keeper_mod, "save_checkpoint", save_then_term)


def test_sigterm_saves_and_exits_then_the_run_resumes_exactly(tmp_path, monkeypatch, capsys):
    argv = ["--algo", "dqn"] + SMALL
    assert run_py.main(argv + ["--out", str(tmp_path / "ref")]) == 0
    out = tmp_path / "term"
    term_after_first_checkpoint(monkeypatch)
    with pytest.raises(SystemExit) as exc:
        run_py.main(argv + ["--out", str(out)])
    assert exc.value.code == 128 + signal.SIGTERM
    err = capsys.readouterr().err
    assert "SIGTERM at step 250: checkpoint saved in" in err and "run the same command again to resume" in err
    run_dir = folder(out, "dqn")
    assert not (run_dir / "summary.json").exists() and (run_dir / CHECKPOINT_FILE).exists()
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL      # the handler was given back

    assert run_py.main(argv + ["--out", str(out), "--resume"]) == 0
    ev = rows(run_dir / "evals.csv", drop=TIME_COLUMNS)
    assert [int(r["step"]) for r in ev] == [0, 250, 500, 750, 1000]
    assert ev == rows(folder(tmp_path / "ref", "dqn") / "evals.csv", drop=TIME_COLUMNS)
    ref_train = rows(folder(tmp_path / "ref", "dqn") / "train.csv", drop=("sps",))
    assert rows(run_dir / "train.csv", drop=("sps",)) == ref_train
    assert json.loads((run_dir / "summary.json").read_text())["budget_used"] == 1000
    assert not (run_dir / AUDIT_FILE).exists()                      # no prior, no shaping: nothing to audit


def test_atari_resumes_with_new_episodes_and_finishes(tmp_path, monkeypatch, capsys):
    # ALE's emulator is not restored exactly (runkeeper/checkpoint.py): the envs are reset on resume
    if "Pong-RAM" not in registry.task_names():
        pytest.skip("Pong-RAM is not registered")
    real_get = registry.get_task
    monkeypatch.setattr(registry, "get_task", lambda n: _short_episodes(real_get(n)))
    argv = ["--algo", "h-dqn", "--env", "Pong-RAM", "--total-steps", "400", "--eval-every", "200",
            "--eval-episodes", "1", "--learning-starts", "64", "--batch-size", "8", "--buffer-size", "1000",
            "--checkpoint-every", "128", "--quiet", "--no-early-stop", "--out", str(tmp_path)]
    term_after_first_checkpoint(monkeypatch)
    with pytest.raises(SystemExit):
        run_py.main(argv)
    monkeypatch.setattr(keeper_mod, "save_checkpoint", ckpt_mod.save_checkpoint)
    assert run_py.main(argv) == 0
    assert "cannot be saved; resuming at step 128 with freshly reset episodes" in capsys.readouterr().err
    run_dir = tmp_path / "Pong-RAM" / "h-dqn" / "seed0"
    assert [int(r["step"]) for r in rows(run_dir / "evals.csv")] == [0, 200, 400]
    episodes = [r for r in rows(run_dir / "train.csv") if r["episode_length"]]
    assert episodes and all(int(r["episode_length"]) <= 100 for r in episodes)  # the cut episode was dropped
    steps = [int(r["step"]) for r in episodes]
    assert steps == sorted(steps) and len(set(steps)) == len(steps)


def _short_episodes(task, limit=100):
    """The task with episodes cut at ``limit`` steps (an untrained Pong policy may never score)."""
    import dataclasses
    build = task.build
    return dataclasses.replace(task, build=lambda train: gym.wrappers.TimeLimit(build(train), limit))


# ---- the non-finite guard --------------------------------------------------------------------------

@pytest.mark.parametrize("where", ["TD loss", "gradient norm"])
def test_non_finite_update_stops_and_marks_the_run_failed(tmp_path, monkeypatch, capsys, where):
    calls = {"n": 0}
    if where == "TD loss":
        real = dqn.td_target

        def poisoned(rewards, terminated, next_q, gamma):           # NaN targets from the 200th update on
            calls["n"] += 1
            y = real(rewards, terminated, next_q, gamma)
            return y * float("nan") if calls["n"] >= 200 else y
        monkeypatch.setattr(dqn, "td_target", poisoned)
    else:
        real = torch.nn.utils.clip_grad_norm_

        def poisoned(params, max_norm, *a, **k):                     # an infinite gradient norm, same update
            calls["n"] += 1
            norm = real(params, max_norm, *a, **k)
            return norm * float("inf") if calls["n"] >= 200 else norm
        monkeypatch.setattr(torch.nn.utils, "clip_grad_norm_", poisoned)
    # update k happens at agent step 100 + 4 (k - 1): the 200th at step 896, after the checkpoints at 250..750
    assert run_py.main(["--algo", "dqn"] + SMALL + ["--out", str(tmp_path)]) == 1
    run_dir = folder(tmp_path, "dqn")
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "failed" and summary["reason"] == f"non-finite {where} at step 896"
    err = capsys.readouterr().err
    assert f"non-finite {where} at step 896" in err and "summary.json marks it failed" in err
    ck = load_checkpoint(run_dir)                                   # the last good checkpoint is kept
    assert ck["step"] == 750
    assert all(torch.isfinite(v).all() for v in ck["parts"]["q_net"].values())
    assert int(rows(run_dir / "evals.csv")[-1]["step"]) == 750       # no evaluation of a broken network


class NanObsEnv(gym.Env):
    """A custom env whose observation turns NaN at its 30th step (a user's bug)."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(3, np.float32), {}

    def step(self, action):
        self.t += 1
        obs = np.full(3, np.nan if self.t >= 30 else 0.1, np.float32)
        return obs, 1.0, False, self.t >= 50, {}


def test_nan_observation_from_a_custom_env_fails_the_run_clearly(tmp_path, capsys):
    if "NanObsTest-v0" not in gym.registry:
        gym.register("NanObsTest-v0", entry_point=NanObsEnv)
    args, task = make_args(["--algo", "dqn", "--env", "NanObsTest-v0", "--total-steps", "100", "--eval-every", "100",
                            "--eval-episodes", "1", "--quiet", "--out", str(tmp_path)])
    summary = dqn.train(args, task)
    assert summary["status"] == "failed" and summary["reason"] == "non-finite observation from the env at step 30"
    assert "non-finite observation from the env at step 30" in capsys.readouterr().err


# ---- the output folder is checked at start -----------------------------------------------------------

def test_unwritable_or_full_out_fails_at_start(tmp_path, monkeypatch, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    with pytest.raises(SystemExit) as exc:
        run_py.main(["--algo", "dqn"] + SMALL + ["--out", str(blocker / "runs")])
    assert exc.value.code == 2 and "--out: cannot write" in capsys.readouterr().err

    class Tiny:
        free = 10 * 2 ** 20
    monkeypatch.setattr(ckpt_mod.shutil, "disk_usage", lambda p: Tiny)
    with pytest.raises(SystemExit) as exc:
        run_py.main(["--algo", "h-dqn"] + SMALL + ["--out", str(tmp_path / "runs")])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "10 MiB free" in err and "replay and checkpoints" in err
    assert not (tmp_path / "runs" / "CartPole-v1").exists()         # failed before the run folder exists


def test_disk_estimate_covers_two_checkpoints_of_a_full_replay():
    """runkeeper.keeper.part_bytes: the paper's 5e5 Pong-RAM transitions of 128 RAM bytes + 26 bytes
    of fields in a checkpoint; a short run is charged only for the rows it can fill."""
    from gymnasium import spaces
    from runkeeper.replay import ReplayBuffer
    env = registry.get_task("Pong-RAM").make_env()
    rb = ReplayBuffer(500_000, 1, env.observation_space, env.action_space,
                      extras=("reward", "phi_s", "phi_next", "violation"))
    env.close()
    replay = 500_000 * (128 + 4 + 4 + 1 + 1 + 16)
    assert replay <= keeper_mod.part_bytes(rb, 2_500_000) < replay + 2 ** 20
    assert keeper_mod.part_bytes(rb, 1000) < 200 * 1000
    net = dqn.QNetwork(spaces.Box(0, 255, (128,), np.uint8), 6, "mlp")
    n_params = sum(p.numel() for p in net.parameters())
    assert keeper_mod.part_bytes(net, 10) == 3 * 4 * n_params       # the weights and Adam's two moments


# ---- resumption is refused, with one clear line, where it cannot be right --------------------------

def test_resume_refuses_other_settings_and_unreadable_checkpoints(tmp_path):
    argv = ["--algo", "dqn"] + SMALL + ["--out", str(tmp_path)]
    args, task = make_args(argv)
    dqn.train(args, task)
    run_dir = folder(tmp_path, "dqn")
    (run_dir / "summary.json").unlink()                             # now it looks interrupted at step 750
    other, task = make_args(argv + ["--learning-rate", "0.001"])
    with pytest.raises(UsageError, match=r"was made with --learning-rate 0.00025 \(now 0.001\)"):
        dqn.train(other, task)
    (run_dir / CHECKPOINT_FILE).write_bytes(b"not a checkpoint")
    same, task = make_args(argv)
    with pytest.raises(UsageError, match="cannot be read.*--fresh"):
        dqn.train(same, task)
    fresh, task = make_args(argv + ["--fresh"])
    assert dqn.train(fresh, task)["status"] == "finished"


# ---- the audit trail and --explain ---------------------------------------------------------------

def test_explain_on_a_real_h_dqn_run(tmp_path, capsys):
    argv = ["--algo", "h-dqn"] + SMALL + ["--out", str(tmp_path)]
    assert run_py.main(argv) == 0
    run_dir = folder(tmp_path, "h-dqn")
    header, records = read_audit(run_dir)
    decisions = [r for r in records if r["kind"] == "decision"]
    rewards = [r for r in records if r["kind"] == "reward"]
    assert header["action_names"] == ["0", "1"] and header["predicates"] == ["upright", "centred"]
    assert 40 <= len(decisions) <= 50 and 40 <= len(rewards) <= 50   # bounded by --audit-records 50
    assert all(check_record(r) for r in decisions)                  # each record adds up (module doc of audit.py)
    explore = [r for r in decisions if r["branch"] == "explore"]    # Alg. 1 l.5: log-odds decomposed
    greedy = [r for r in decisions if r["branch"] == "greedy"]      # Alg. 1 l.6: the margin decomposed
    assert explore and greedy and len(explore) + len(greedy) == len(decisions)
    assert any(abs(r["log_odds"]) > 1e-4 for r in explore)          # the prior did move some draws
    for r in greedy:                                                # the chosen action beats the runner-up
        assert r["margin"] >= 0 and r["runner_up"] != r["action"] and "log_odds" not in r
    for r in rewards:                                               # per-predicate increments sum to r' - r
        assert abs(sum(r["increments"].values()) - (r["shaped"] - r["reward"])) < 1e-5
    assert any(r["terminated"] for r in rewards) or len(rewards) < 50
    capsys.readouterr()
    assert run_py.main(["--explain", str(run_dir), "--last", "4"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 4 and any("chose action" in ln for ln in lines) and any("paid by" in ln for ln in lines)
    assert run_py.main(["--explain", str(run_dir), "--step", str(greedy[0]["step"])]) == 0
    line = next(ln for ln in capsys.readouterr().out.splitlines() if "chose action" in ln)
    assert "[greedy: argmax Q + beta HP]" in line and "over runner-up" in line and "Q alone picks" in line
    assert run_py.main(["--explain", str(run_dir), "--step", str(explore[0]["step"])]) == 0
    line = next(ln for ln in capsys.readouterr().out.splitlines() if "chose action" in ln)
    assert "[exploratory: drawn from softmax(Q/tau + beta HP)]" in line and "as likely" in line
    assert run_py.main(["--explain", str(run_dir), "--step", "500"]) == 0
    assert all(" 500 " in ln for ln in capsys.readouterr().out.strip().splitlines())


def test_audit_changes_nothing(tmp_path):
    evals, params = [], []
    for flag in ("--audit", "--no-audit"):
        argv = ["--algo", "h-dqn"] + SMALL + ["--total-steps", "600", "--out", str(tmp_path / flag), flag]
        args, task = make_args(argv)
        box = {}
        summary = dqn.train(args, task, inspect=box)
        evals.append(rows(Path(summary["run_dir"]) / "evals.csv", drop=TIME_COLUMNS))
        params.append(box["q_net"].state_dict())
        assert (Path(summary["run_dir"]) / AUDIT_FILE).exists() == (flag == "--audit")
    assert evals[0] == evals[1] and all(torch.equal(params[0][k], params[1][k]) for k in params[0])
