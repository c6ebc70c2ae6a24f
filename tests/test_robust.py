"""What a hostile user found, beyond the rows of tests/test_cli.py's ``NEW_CASES``: checkpoints that
carry a checksum, a failed checkpoint write that keeps the previous one, the room check that counts
the checkpoint it replaces, the bounds of every float argument, the replay memory's estimate, and
the budget's rounding said at the start."""
from __future__ import annotations

import dataclasses
import errno
import importlib
import json
import math
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from gymnasium import spaces

import run
from predicates.registry import get_task
from runkeeper import checkpoint as ckpt_mod
from runkeeper import keeper as keeper_mod
from runkeeper.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from runkeeper.cli import RANGES, UsageError, resolve
from runkeeper.replay import HP_EXTRAS, ReplayBuffer, replay_bytes
from runkeeper.runlog import run_dir

BASE = ["--algo", "h-dqn", "--env", "CartPole-v1", "--total-steps", "200", "--eval-episodes", "1", "--quiet"]


# ---- checkpoints with a checksum ------------------------------------------------------------------

def test_a_checkpoint_round_trips_and_any_changed_byte_is_refused(tmp_path):
    state = {"w": torch.arange(5000, dtype=torch.float32), "step": 7}
    save_checkpoint(tmp_path, state)
    back = load_checkpoint(tmp_path)
    assert back["step"] == 7 and torch.equal(back["w"], state["w"])
    path = tmp_path / "checkpoint.pt"
    good = path.read_bytes()
    for at in (200, len(good) // 2, len(good) - 1):             # payload bytes, start to end
        bad = bytearray(good)
        bad[at] ^= 0xFF
        path.write_bytes(bytes(bad))
        with pytest.raises(CheckpointError):
            load_checkpoint(tmp_path)
    for bad in (good[:-10], b"", bytes(len(good))):               # cut short, empty, all zeros
        path.write_bytes(bad)
        with pytest.raises(CheckpointError):
            load_checkpoint(tmp_path)
    path.write_bytes(good)
    assert load_checkpoint(tmp_path)["step"] == 7


# ---- a failed checkpoint write -----------------------------------------------------------------------

def test_a_failed_write_raises_oserror_and_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    save_checkpoint(tmp_path, {"step": 1})
    before = (tmp_path / "checkpoint.pt").read_bytes()

    def torch_fails(obj, fh, *a, **k):          # torch's own report of a failed write
        fh.write(b"half")
        raise RuntimeError("PytorchStreamWriter failed writing file data/3: file write failed")
    monkeypatch.setattr(ckpt_mod.torch, "save", torch_fails)
    with pytest.raises(OSError) as exc:
        save_checkpoint(tmp_path, {"step": 2})
    assert exc.value.errno == errno.EIO
    monkeypatch.undo()

    real_write = ckpt_mod._Hashing.write
    calls = {"n": 0}

    def disk_full(self, data):                  # the file itself refuses bytes (ENOSPC) mid-write
        calls["n"] += 1
        if calls["n"] > 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(self, data)
    monkeypatch.setattr(ckpt_mod._Hashing, "write", disk_full)
    with pytest.raises(OSError) as exc:
        save_checkpoint(tmp_path, {"step": 3, "w": torch.zeros(10000)})
    assert exc.value.errno == errno.ENOSPC
    assert (tmp_path / "checkpoint.pt").read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.pt"]        # no temporary file left
    assert load_checkpoint(tmp_path)["step"] == 1


def test_the_room_check_counts_the_checkpoint_it_replaces(tmp_path, monkeypatch):
    asked = []
    real = keeper_mod.check_output_dir
    monkeypatch.setattr(keeper_mod, "check_output_dir", lambda out, need: (asked.append(need), real(out, need))[1])
    argv = BASE + ["--checkpoint-every", "100", "--out", str(tmp_path)]
    assert run.main(argv) == 0
    folder = run_dir(tmp_path, "CartPole-v1", "h-dqn", 0)
    held = (folder / "checkpoint.pt").stat().st_size
    (folder / "summary.json").unlink()                                 # interrupted after its checkpoint
    assert run.main(argv) == 0
    assert held > 0 and asked[0] - asked[1] == held


# ---- the bounds of the arguments ---------------------------------------------------------------------

def test_every_bounded_float_is_refused_above_its_bound_and_accepted_at_it():
    task, ctask = get_task("CartPole-v1"), get_task("Pendulum-v1")
    checked = set()
    for name, module in run.ALGOS.items():
        if not name.startswith("h-"):
            continue                                # the H-variants accept beta0 and lam
        cls = importlib.import_module(module).Args
        t = ctask if name.endswith("sac") else task
        for f in dataclasses.fields(cls):
            if f.name not in RANGES or not math.isfinite(RANGES[f.name][1]):
                continue
            high, high_in = RANGES[f.name][1], RANGES[f.name][3]
            with pytest.raises(UsageError, match=f"--{f.name.replace('_', '-')}"):
                resolve(cls(algo=name, env=t.name, **{f.name: high * 2 + 1}), t)
            if high_in:
                resolve(cls(algo=name, env=t.name, **{f.name: high}), t)
            checked.add(f.name)
    assert {"beta0", "lam", "learning_rate", "eta", "kappa"} <= checked


def test_help_states_the_bounds(capsys):
    with pytest.raises(SystemExit) as exc:
        run.main(["--algo", "h-ppo", "--help"])
    assert exc.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "in [0, 50]" in text and "in [0, 100]" in text and "in [1, 1e+10]" in text


def test_threads_far_above_the_cores_are_refused_before_any_starts(tmp_path, capsys):
    threads, torch_threads, t0 = threading.active_count(), torch.get_num_threads(), time.perf_counter()
    with pytest.raises(SystemExit) as exc:
        run.main(BASE + ["--threads", "100000", "--out", str(tmp_path)])
    assert exc.value.code == 2 and time.perf_counter() - t0 < 5
    assert threading.active_count() == threads and torch.get_num_threads() == torch_threads
    assert not any(tmp_path.iterdir())


def test_the_replay_estimate_is_what_the_buffer_fills():
    obs = spaces.Box(0, 255, (7, 7, 3), dtype=np.uint8)
    for act, n, capacity, total in ((spaces.Discrete(5), 2, 1000, 300), (spaces.Box(-1, 1, (3,)), 1, 500, 10_000)):
        rb = ReplayBuffer(capacity, n, obs, act, extras=HP_EXTRAS)
        rows = min(rb.rows, math.ceil(total / n) + 1)
        filled = sum(a[:rows].nbytes for a in rb._arrays())
        assert replay_bytes(capacity, n, obs, act, total) == filled


# ---- the budget's rounding, said at the start -----------------------------------------------------------

def test_a_budget_rounded_to_whole_updates_is_said_at_the_start(tmp_path, capsys):
    argv = ["--algo", "ppo", "--env", "CartPole-v1", "--total-steps", "100", "--num-envs", "2",
            "--steps-per-update", "32", "--minibatch-size", "16", "--update-epochs", "1", "--eval-episodes", "1",
            "--quiet", "--out", str(tmp_path)]
    assert run.main(argv) == 0
    notes = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("note:")]
    summary = json.loads((run_dir(tmp_path, "CartPole-v1", "ppo", 0) / "summary.json").read_text())
    assert summary["budget_used"] == 96 and len(notes) == 1 and " 96 agent steps" in notes[0]
    shutil.rmtree(tmp_path / "CartPole-v1")
    assert run.main(argv[:5] + ["96"] + argv[6:]) == 0                  # a whole number of updates: no note
    assert not [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("note:")]
