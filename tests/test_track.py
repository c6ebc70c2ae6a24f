"""--track tensorboard / wandb and --capture-video (runkeeper/track.py): the event file TensorBoard's own
reader loads carries train.csv's and evals.csv's numbers under the documented tags, with the audit
trail's means; wandb is an optional extra with a one-line error; videos are mp4 files that change no
number of the run."""
import csv
import json
import sys
import types

import numpy as np
import pytest

import run
from runkeeper.cli import CommonArgs, UsageError
from runkeeper.track import Tracker, check_capture, png_bytes, tracker_for
from conftest import stop_at_first_checkpoint

PPO_TINY = ["--num-envs", "2", "--steps-per-update", "64", "--minibatch-size", "32", "--update-epochs", "2"]


def _train(tmp_path, *extra, algo="h-ppo", env="CartPole-v1", steps="512"):
    argv = ["--algo", algo, "--env", env, *(PPO_TINY if "ppo" in algo else ()), "--total-steps", steps, "--eval-every", "256",
            "--eval-episodes", "2", "--out", str(tmp_path), "--quiet", "--checkpoint-every", "0", *extra]
    assert run.main(argv) == 0
    return tmp_path / env / algo / "seed0"


def _scalars(folder):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    acc = EventAccumulator(str(folder))
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def test_tensorboard_event_file_has_the_documented_tags_and_the_csv_numbers(tmp_path):
    folder = _train(tmp_path, "--track", "tensorboard")
    assert list(folder.glob("events.out.tfevents.*"))
    tb = _scalars(folder)
    expected = {"charts/episodic_return", "charts/episodic_length", "charts/SPS", "charts/learning_rate",
                "losses/value_loss", "losses/policy_loss", "losses/entropy", "losses/approx_kl", "losses/clipfrac",
                "losses/explained_variance", "eval/episodic_return", "eval/steps", "eval/seconds", "hp/beta_t",
                "hp/sama", "hp/dana", "hp/bheda", "hp/danda", "hp/log_z", "hr/upright", "hr/centred",
                "hr/share_upright", "hr/share_centred", "hr/shaping"}
    assert expected <= set(tb), sorted(expected - set(tb))
    train = list(csv.DictReader(open(folder / "train.csv")))
    episodes = [r for r in train if r["episode_return"]]
    assert [v for _, v in tb["charts/episodic_return"]] == pytest.approx([float(r["episode_return"]) for r in episodes])
    assert tb["charts/episodic_length"] == [(int(r["step"]), float(r["episode_length"])) for r in episodes]
    metrics = [r for r in train if r["value_loss"]]
    assert [v for _, v in tb["losses/value_loss"]] == pytest.approx([float(r["value_loss"]) for r in metrics])
    assert [v for _, v in tb["hp/beta_t"]] == pytest.approx([float(r["beta"]) for r in metrics])
    evals = list(csv.DictReader(open(folder / "evals.csv")))
    assert [s for s, _ in tb["eval/episodic_return"]] == [int(r["step"]) for r in evals]
    assert [v for _, v in tb["eval/episodic_return"]] == pytest.approx([float(r["return_mean"]) for r in evals])
    assert [v for _, v in tb["eval/steps"]] == [float(r["eval_steps"]) for r in evals]

    # hp/<sub-score> and hr/<predicate>: the means of the audit records since the previous metrics row
    records = [json.loads(line) for line in open(folder / "audit.jsonl")][1:]
    bounds = [0] + [int(r["step"]) for r in metrics]
    for tag, kind, field, key in (("hp/sama", "decision", "components", "sama"),
                                  ("hp/danda", "decision", "components", "danda"),
                                  ("hr/upright", "reward", "increments", "upright")):
        means = {}
        for lo, hi in zip(bounds, bounds[1:]):
            vals = [r[field][key] for r in records if r["kind"] == kind and lo < r["step"] <= hi]
            if vals:
                means[hi] = float(np.mean(vals))
        assert dict(tb[tag]) == pytest.approx(means), tag


def test_track_without_a_prior_has_no_hp_tags(tmp_path):
    tb = _scalars(_train(tmp_path, "--track", "tensorboard", algo="ppo"))
    assert "losses/value_loss" in tb and "charts/episodic_return" in tb
    assert not [t for t in tb if t.startswith(("hp/sama", "hr/"))]


@pytest.mark.parametrize("value, message", [
    ("nope", "--track: unknown backend 'nope'; choose tensorboard or wandb"),
    ("wandb", "--track wandb: the optional 'wandb' package is missing (not in requirements.txt); pip install wandb"),
])
def test_track_refuses_an_unknown_backend_and_a_missing_wandb(tmp_path, monkeypatch, capsys, value, message):
    monkeypatch.setitem(sys.modules, "wandb", None)           # as if wandb were not installed
    with pytest.raises(SystemExit) as exc:
        _train(tmp_path, "--track", value)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]
    assert not (tmp_path / "CartPole-v1").exists()            # refused before the run folder exists


def test_wandb_run_is_synced_from_the_tensorboard_files(tmp_path, monkeypatch):
    calls = []
    fake = types.SimpleNamespace(init=lambda **kw: calls.append(("init", kw)) or fake,
                                 finish=lambda: calls.append(("finish", {})))
    monkeypatch.setitem(sys.modules, "wandb", fake)
    folder = _train(tmp_path, "--track", "wandb")
    assert [c for c, _ in calls] == ["init", "finish"]
    kw = calls[0][1]
    assert kw["sync_tensorboard"] is True and kw["name"] == "CartPole-v1/h-ppo/seed0" and kw["dir"] == str(folder)
    assert kw["config"]["algo"] == "h-ppo" and list(folder.glob("events.out.tfevents.*"))


def test_tracker_for_parses_the_list():
    assert tracker_for(CommonArgs(track="")) == ()
    assert tracker_for(CommonArgs(track="tensorboard, tensorboard")) == ("tensorboard",)
    with pytest.raises(UsageError, match="unknown backend 'tb'"):
        tracker_for(CommonArgs(track="tensorboard,tb"))


def test_a_fresh_run_removes_an_earlier_runs_event_files(tmp_path):
    old = tmp_path / "events.out.tfevents.1.old.0"
    old.write_bytes(b"x")
    args = CommonArgs(algo="ppo", env="CartPole-v1", track="tensorboard")
    Tracker(tmp_path, args, types.SimpleNamespace(name="CartPole-v1"), ("tensorboard",), resume=True).close()
    assert old.exists()
    Tracker(tmp_path, args, types.SimpleNamespace(name="CartPole-v1"), ("tensorboard",)).close()
    assert not old.exists()


# ---------------------------------------------------------------- videos

def test_capture_video_writes_one_mp4_per_evaluation_and_changes_no_number(tmp_path):
    plain = _train(tmp_path / "plain", algo="ppo")
    video = _train(tmp_path / "video", "--capture-video", algo="ppo")
    files = sorted(p.name for p in (video / "videos").iterdir())
    assert files == ["eval-step0.mp4", "eval-step256.mp4", "eval-step512.mp4"]
    for name in files:
        data = (video / "videos" / name).read_bytes()
        assert len(data) > 500 and data[4:8] == b"ftyp"        # an MP4 container
    drop = lambda text: [r[:5] for r in csv.reader(text.splitlines())]  # noqa: E731  (no time columns)
    assert drop((plain / "evals.csv").read_text()) == drop((video / "evals.csv").read_text())


def test_capture_video_is_refused_where_the_task_does_not_render_or_moviepy_is_missing(monkeypatch):
    from conftest import corridor_task
    args = CommonArgs(capture_video=True)
    with pytest.raises(UsageError, match="does not render rgb_array frames"):
        check_capture(args, corridor_task())
    from predicates.registry import get_task
    check_capture(args, get_task("CartPole-v1"))
    monkeypatch.setitem(sys.modules, "moviepy", None)
    with pytest.raises(UsageError, match="'moviepy' package is missing"):
        check_capture(args, get_task("CartPole-v1"))


def test_png_bytes_decode_to_the_same_pixels():
    import struct
    import zlib
    img = np.arange(5 * 7 * 3, dtype=np.uint8).reshape(5, 7, 3)
    data = png_bytes(img)
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    w, h = struct.unpack(">II", data[16:24])
    n = struct.unpack(">I", data[33:37])[0]
    assert data[37:41] == b"IDAT"
    raw = zlib.decompress(data[41:41 + n])
    rows = [raw[y * (1 + 21) + 1:(y + 1) * (1 + 21)] for y in range(5)]
    assert (w, h) == (7, 5) and np.array_equal(np.frombuffer(b"".join(rows), np.uint8).reshape(5, 7, 3), img)


# ---------------------------------------------------------------- resumption

def test_a_resumed_run_has_tensorboard_rows_at_the_steps_of_train_csv(tmp_path, monkeypatch):
    argv = ["--algo", "ppo", "--env", "CartPole-v1", *PPO_TINY, "--total-steps", "512", "--eval-every", "256",
            "--eval-episodes", "2", "--out", str(tmp_path), "--quiet", "--no-early-stop", "--checkpoint-every", "384",
            "--track", "tensorboard"]
    stop_at_first_checkpoint(monkeypatch, argv)
    assert run.main(argv) == 0                                     # the same command continues it
    folder = tmp_path / "CartPole-v1" / "ppo" / "seed0"
    train = list(csv.DictReader(open(folder / "train.csv")))
    metric_steps = [int(r["step"]) for r in train if r["value_loss"]]
    assert metric_steps == list(range(64, 513, 64))                # the row at the checkpoint's step (384) included
    tb = _scalars(folder)
    assert [s for s, _ in tb["losses/value_loss"]] == metric_steps
    assert [v for _, v in tb["losses/value_loss"]] == pytest.approx([float(r["value_loss"]) for r in train
                                                                     if r["value_loss"]])
    assert [s for s, _ in tb["charts/episodic_return"]] == [int(r["step"]) for r in train if r["episode_return"]]
    evals = list(csv.DictReader(open(folder / "evals.csv")))
    assert [s for s, _ in tb["eval/episodic_return"]] == [int(r["step"]) for r in evals] == [0, 256, 512]


DQN_TINY = ["--learning-starts", "100", "--buffer-size", "2000", "--batch-size", "16", "--target-update", "100",
            "--epsilon-steps", "400", "--log-every", "100", "--num-envs", "1"]


@pytest.mark.parametrize("algo, extra, tags", [
    ("h-ppo", (), ("hp/sama", "hp/danda", "hp/log_z", "hp/log_odds", "hr/upright", "hr/shaping", "hr/share_upright")),
    ("h-dqn", DQN_TINY, ("hp/margin_sama", "hp/margin_dana", "hr/upright", "hr/shaping")),
])
def test_the_priors_curves_are_means_over_every_decision_not_the_audit_sample(tmp_path, algo, extra, tags):
    """With the audit's sample at every step (512 steps, 2000 records) the curves are the means of
    audit.jsonl's records between metrics rows; with a sample of 8 records they are the same numbers."""
    full = _train(tmp_path / "full", "--track", "tensorboard", *extra, algo=algo)
    sparse = _train(tmp_path / "sparse", "--track", "tensorboard", "--audit-records", "8", *extra, algo=algo)
    records = [json.loads(line) for line in open(full / "audit.jsonl")][1:]
    assert len(records) > 400 and len(open(sparse / "audit.jsonl").readlines()) <= 1 + 2 * 8
    a, b = _scalars(full), _scalars(sparse)
    for tag in tags:
        assert len(a[tag]) >= 4 and a[tag] == b[tag], tag
    # the numbers: the means of every decision's record between rows (h-dqn: the greedy margins; its
    # decision at step t comes before the step and the metrics row at t after it)
    metrics = [int(r["step"]) for r in csv.DictReader(open(full / "train.csv")) if r["beta"]]
    greedy = algo == "h-dqn"
    before = (lambda s, lo, hi: lo <= s < hi) if greedy else (lambda s, lo, hi: lo < s <= hi)  # noqa: E731
    means = {}
    for lo, hi in zip([0] + metrics, metrics):
        vals = [r["components"]["sama"] for r in records if r["kind"] == "decision"
                and (r["branch"] == "greedy") == greedy and before(r["step"], lo, hi)]
        if vals:
            means[hi] = float(np.mean(vals))
    assert dict(a["hp/margin_sama" if greedy else "hp/sama"]) == pytest.approx(means)


# ---------------------------------------------------------------- progress in a batch job's log

def test_plain_progress_prints_a_line_every_5_percent_with_rate_and_eta():
    import io

    from runkeeper.track import PlainProgress
    out = io.StringIO()
    bar = PlainProgress(1000, "ppo CartPole-v1 s0", out)
    bar.set_postfix(sps="0")
    for step in range(10, 1001, 10):
        bar.update(10)
        bar.set_postfix(sps="100", **({"eval": "21.50"} if step >= 300 else {}))
    bar.close()
    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue() and len(lines) == 20
    import re
    parsed = [re.search(r"step ([\d,]+)/([\d,]+) \((\d+)%\), (\d+) steps/s, last eval (\S+), ETA (\S+)", x).groups()
              for x in lines]
    assert [int(p[0].replace(",", "")) for p in parsed] == list(range(50, 1001, 50))
    assert [int(p[2]) for p in parsed] == list(range(5, 101, 5))
    s500 = parsed[9]
    assert s500[3] == "100" and s500[4] == "21.50" and s500[5] == "0:00:05"     # 500 steps left at 100/s
    assert parsed[0][4] == "-" and parsed[-1][5] == "0:00:00"


def test_a_run_whose_stderr_is_not_a_terminal_logs_plain_lines(tmp_path, monkeypatch, capsys):
    import itertools
    import re
    import time as real_time

    from runkeeper import runlog
    clock = itertools.count(0.0, 2.0)                              # every progress call is a second apart
    monkeypatch.setattr(runlog, "time", types.SimpleNamespace(perf_counter=lambda: next(clock),
                                                             process_time=real_time.process_time))
    argv = ["--algo", "ppo", "--env", "CartPole-v1", *PPO_TINY, "--total-steps", "512", "--eval-every", "256",
            "--eval-episodes", "2", "--out", str(tmp_path), "--checkpoint-every", "0", "--no-early-stop"]
    assert run.main(argv) == 0
    err = capsys.readouterr().err
    steps = [int(m.group(1)) for m in re.finditer(r"step ([\d,]+)/512 \(", err)]
    assert "\r" not in err
    # 2 envs: every vector step is 2 steps; the first step at or past each 26-step mark, and the budget
    assert steps == [26 * k for k in range(1, 20)] + [512]
