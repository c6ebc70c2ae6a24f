"""A run interrupted under checkpoint format 2 (before RecordEpisodeStatistics, the trace and the two
evaluation-cost columns) resumes under the present code and ends as the uninterrupted run does.

The format-2 folder is made from a present one, stopped at its first checkpoint, by undoing what
format 3 changed: the envs lose their ``RecordEpisodeStatistics`` layer and the running episode
counts go back into the run state (``ep_ret``, ``ep_len``, where the Keeper kept them), the audit
state loses its trace, trace.jsonl goes, and evals.csv is cut back to its six columns.
"""
import csv
import json
import pickle
import signal

import gymnasium as gym
import numpy as np
import pytest

import run as entry
from conftest import TIME_COLUMNS, read_csv
from hp_hr.potential import PredicateWrapper
from runkeeper import keeper as keeper_mod
from runkeeper.audit import AUDIT_FILE, TRACE_FILE
from runkeeper.checkpoint import load_checkpoint, save_checkpoint
from runkeeper.runlog import EVAL_FIELDS, run_dir

OLD_EVAL_FIELDS = ["step", "return_mean", "return_std", "episodes", "beta", "wall_s"]
ARGV = ["--algo", "h-ppo", "--env", "CartPole-v1", "--seed", "0", "--quiet", "--no-early-stop",
        "--num-envs", "2", "--steps-per-update", "32", "--minibatch-size", "16", "--update-epochs", "2",
        "--total-steps", "1024", "--eval-every", "256", "--eval-episodes", "1", "--checkpoint-every", "512",
        "--audit-records", "50"]


def stop_at_first_checkpoint(monkeypatch, out):
    """Run until the first checkpoint is due, then stop there as SIGTERM would."""
    original = keeper_mod.Keeper.maybe_save

    def save_then_stop(self, step, **loop):
        if step >= self.next_save:
            self.flag.requested, self.flag.signum = True, signal.SIGTERM
        return original(self, step, **loop)

    monkeypatch.setattr(keeper_mod.Keeper, "maybe_save", save_then_stop)
    with pytest.raises(SystemExit) as exc:
        entry.main(ARGV + ["--out", str(out)])
    assert exc.value.code == 128 + signal.SIGTERM
    monkeypatch.setattr(keeper_mod.Keeper, "maybe_save", original)


def downgrade_to_format_2(folder):
    ckpt = load_checkpoint(folder)
    data = pickle.loads(ckpt["envs"])
    ret, length = [], []
    for env in data["envs"]:
        assert isinstance(env, PredicateWrapper) and isinstance(env.env, gym.wrappers.RecordEpisodeStatistics)
        ret.append(env.env.episode_returns)
        length.append(env.env.episode_lengths)
        env.env = env.env.env                                   # the format-2 stack: no statistics layer
    assert max(length) > 0                                      # episodes were running at the checkpoint
    ckpt["envs"] = pickle.dumps(data)
    ckpt["run"] = {**ckpt["run"], "ep_ret": np.array(ret, dtype=np.float64), "ep_len": np.array(length)}
    del ckpt["audit"]["trace"]
    ckpt["format"] = 2
    save_checkpoint(folder, ckpt)
    (folder / TRACE_FILE).unlink()
    rows = list(csv.reader(open(folder / "evals.csv")))
    assert rows[0][:6] == OLD_EVAL_FIELDS
    with open(folder / "evals.csv", "w", newline="") as fh:
        csv.writer(fh, lineterminator="\n").writerows(r[:6] for r in rows)
    return int(ckpt["step"])


def test_a_format_2_run_resumes_and_ends_as_the_uninterrupted_run(tmp_path, monkeypatch):
    ref = run_dir(tmp_path / "ref", "CartPole-v1", "h-ppo", 0)
    assert entry.main(ARGV + ["--out", str(tmp_path / "ref")]) == 0
    out = tmp_path / "old"
    folder = run_dir(out, "CartPole-v1", "h-ppo", 0)
    stop_at_first_checkpoint(monkeypatch, out)
    step = downgrade_to_format_2(folder)

    assert entry.main(ARGV + ["--out", str(out)]) == 0
    rows = list(csv.DictReader(open(folder / "evals.csv")))
    assert tuple(rows[0]) == EVAL_FIELDS                # the header widened to the present one
    old, new = [r for r in rows if int(r["step"]) <= step], [r for r in rows if int(r["step"]) > step]
    assert old and new and all(r["eval_steps"] == r["eval_s"] == "" for r in old)
    ref_rows = read_csv(ref / "evals.csv", TIME_COLUMNS)
    assert [{k: r[k] for k in OLD_EVAL_FIELDS if k != "wall_s"} for r in read_csv(folder / "evals.csv")] \
        == [{k: r[k] for k in OLD_EVAL_FIELDS if k != "wall_s"} for r in ref_rows]
    assert [r["eval_steps"] for r in new] == [r["eval_steps"] for r in ref_rows[len(old):]]
    # the episodes running at the checkpoint finish with the counts the old run state held
    assert read_csv(folder / "train.csv", ("sps",)) == read_csv(ref / "train.csv", ("sps",))
    assert (folder / AUDIT_FILE).read_text() == (ref / AUDIT_FILE).read_text()
    # the trace restarts at the next TRACE_AT point ahead: only episodes after the checkpoint
    traced = [json.loads(line) for line in open(folder / TRACE_FILE)][1:]
    assert traced and all(r["step"] > step for r in traced)
