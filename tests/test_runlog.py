"""The run-folder contract of runkeeper/runlog.py that the analysis relies on."""
import csv
import json

import numpy as np
import pytest

from runkeeper.cli import CommonArgs, resolve
from runkeeper.files import write_json_atomic
from runkeeper.runlog import EVAL_FIELDS, EVAL_SEED_OFFSET, EarlyStopper, Run
from predicates.registry import get_task


def _final_info(done, ret, length):
    """A vector step's info as gymnasium's SAME_STEP autoreset writes it, with the statistics of
    ``RecordEpisodeStatistics`` for the sub-envs that ended."""
    done = np.asarray(done, dtype=bool)
    episode = {"r": np.where(done, ret, 0.0), "l": np.where(done, length, 0), "t": np.zeros(len(done)),
               "_r": done, "_l": done, "_t": done}
    return {"final_info": {"episode": episode, "_episode": done}, "_final_info": done}


def _run(tmp_path, **kw):
    task = get_task("CartPole-v1")
    args = resolve(CommonArgs(algo="dqn", env="CartPole-v1", total_steps=100, eval_episodes=2,
                              out=str(tmp_path), quiet=True, **kw), task)
    return Run(args, task, metrics=("loss",)), task


def test_folder_files_and_columns(tmp_path):
    run, task = _run(tmp_path)
    assert run.dir == tmp_path / "CartPole-v1" / "dqn" / "seed0"
    assert not (run.dir / "summary.json").exists()
    run.start()
    policy = lambda obs: np.zeros(len(obs), dtype=np.int64)   # noqa: E731  (always push left)
    for step in range(0, 101, 10):
        done = np.array([step % 30 == 0, step == 50])
        run.track(np.ones(2), done & [True, False], done & [False, True], step, _final_info(done, 7.5, 9))
        run.maybe_evaluate(step, policy, beta=0.1)
        run.log(step, loss=0.5)
    summary = run.finish(100)
    cfg = json.loads((run.dir / "config.json").read_text())
    assert cfg["args"]["algo"] == "dqn" and "torch" in cfg["versions"] and "git_commit" in cfg
    import torch                                   # the kind of CPU: a seed repeats bit for bit only on the same
    assert cfg["machine"]["cpu_capability"] == str(torch.backends.cpu.get_cpu_capability()) != ""
    rows = list(csv.DictReader(open(run.dir / "evals.csv")))
    assert tuple(rows[0]) == EVAL_FIELDS and len(rows) == 11
    returns = [float(r["return_mean"]) for r in rows]
    assert len(set(returns)) == 1 and 5 <= returns[0] <= 15   # the same deterministic episodes each time
    assert tuple(rows[0])[-2:] == ("eval_steps", "eval_s")
    # both sub-envs step until the longer of the two episodes (CartPole pushed left) ends
    lengths = []
    for k in range(2):
        env = task.make_env(train=False, with_predicates=False)
        env.reset(seed=EVAL_SEED_OFFSET + k)
        n, done = 0, False
        while not done:
            _, _, term, trunc, _ = env.step(0)
            n, done = n + 1, term or trunc
        lengths.append(n)
    assert {int(r["eval_steps"]) for r in rows} == {2 * max(lengths)}
    assert all(float(r["eval_s"]) >= 0 for r in rows)
    train = list(csv.DictReader(open(run.dir / "train.csv")))
    assert {"step", "episode_return", "episode_length", "sps", "loss"} <= set(train[0])
    episodes = [(r["step"], r["episode_return"], r["episode_length"]) for r in train if r["episode_return"]]
    # the statistics RecordEpisodeStatistics reported, one row per sub-env that ended
    assert episodes == [("0", "7.5", "9"), ("30", "7.5", "9"), ("50", "7.5", "9"), ("60", "7.5", "9"),
                        ("90", "7.5", "9")]
    on_disk = json.loads((run.dir / "summary.json").read_text())
    assert on_disk["final_score"] == pytest.approx(np.mean(returns[-5:])) == summary["final_score"]
    assert on_disk["status"] == "finished" and on_disk["budget_used"] == 100


def test_early_stopper_fires_after_patience_without_improvement():
    stop = EarlyStopper(patience=30, smooth=1)
    assert not stop.update(0, 1.0)
    assert not stop.update(10, 2.0)
    assert not stop.update(30, 1.5)
    assert stop.update(40, 1.0)


def test_atomic_json_leaves_no_partial_file(tmp_path):
    path = tmp_path / "summary.json"
    with pytest.raises(TypeError):
        write_json_atomic(path, {"x": object.__new__(type("Unserialisable", (), {"__str__": None}))})
    assert not path.exists() and list(tmp_path.iterdir()) == []
    write_json_atomic(path, {"a": 1})
    assert json.loads(path.read_text()) == {"a": 1}


def test_a_failed_run_is_not_silently_overwritten(tmp_path):
    from runkeeper.cli import UsageError
    run, _ = _run(tmp_path)
    run.start()
    run.finish(10, status="failed", reason="non-finite TD loss at step 10")
    (run.dir / "checkpoint.pt").write_bytes(b"last good checkpoint")
    with pytest.raises(UsageError, match="status 'failed'.*--fresh"):
        _run(tmp_path)
    assert (run.dir / "checkpoint.pt").exists()
    fresh, _ = _run(tmp_path, fresh=True)
    assert not (fresh.dir / "checkpoint.pt").exists() and not (fresh.dir / "summary.json").exists()


def test_a_finished_run_is_never_started_over_without_fresh(tmp_path):
    """The same arguments again on a finished run: refused, nothing deleted (a grid skips it instead)."""
    from runkeeper.cli import UsageError
    run, _ = _run(tmp_path)
    run.start()
    run.finish(10)
    before = {p.name: p.read_bytes() for p in run.dir.iterdir()}
    with pytest.raises(UsageError, match="holds a finished run.*--fresh"):
        _run(tmp_path)
    assert {p.name: p.read_bytes() for p in run.dir.iterdir()} == before


def test_the_refusal_of_a_failed_run_mentions_a_checkpoint_only_when_there_is_one(tmp_path):
    from runkeeper.cli import UsageError
    run, _ = _run(tmp_path)
    run.start()
    run.finish(10, status="failed", reason="non-finite TD loss at step 10")
    with pytest.raises(UsageError) as exc:
        _run(tmp_path)
    assert "status 'failed'" in str(exc.value) and "checkpoint" not in str(exc.value)


def test_starting_over_removes_what_the_last_run_left(tmp_path):
    """A run that starts over leaves nothing of the last one: its trace, page, event files, videos."""
    folder = tmp_path / "CartPole-v1" / "dqn" / "seed0"
    left = ["trace.jsonl", "explain.html", "explain-ep2.html", "events.out.tfevents.1.host.0",
            "videos/eval-step0.mp4", "summary.json", "evals.csv"]
    for name in left:
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / name).write_text("{}")
    (folder / "notes.txt").write_text("mine")                 # a file the run never writes stays
    run, _ = _run(tmp_path, fresh=True)
    assert not any((folder / name).exists() for name in left if name != "evals.csv")
    assert (folder / "evals.csv").read_text().startswith("step,")   # written anew
    assert (folder / "notes.txt").read_text() == "mine"
    run.finish(0)
