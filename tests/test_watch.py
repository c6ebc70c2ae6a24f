"""model.pt and ``run.py --watch`` (runkeeper/watch.py): a finished run keeps its networks, a replay
of them is the run's evaluation policy (the first ``eval_episodes`` returns are the final
evaluation's), deterministic, filmed on request; an unfinished run is watched at its checkpoint; bad
input is one line and exit status 2."""
import csv
import signal

import numpy as np
import pytest
import torch
from gymnasium import spaces

import run
from runkeeper import keeper as keeper_mod
from runkeeper.checkpoint import load_checkpoint
from runkeeper.networks import ActorCritic
from runkeeper.watch import MODEL_FILE, load_model, save_model
from conftest import stop_at_first_checkpoint

PPO_TINY = ["--num-envs", "2", "--steps-per-update", "64", "--minibatch-size", "32", "--update-epochs", "2"]


def _argv(out, algo="ppo", env="CartPole-v1", steps="512", *extra):
    tiny = PPO_TINY if "ppo" in algo else []
    return ["--algo", algo, "--env", env, *tiny, "--total-steps", steps, "--eval-every", "256",
            "--eval-episodes", "3", "--out", str(out), "--quiet", "--no-early-stop", *extra]


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("watch")
    assert run.main(_argv(out, "ppo", "CartPole-v1", "512", "--checkpoint-every", "128")) == 0
    return out / "CartPole-v1" / "ppo" / "seed0"


def _watch(capsys, *argv):
    assert run.main(["--watch", *map(str, argv)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    return [float(line.rsplit(" ", 1)[1]) for line in lines if line.startswith("episode ")]


def test_a_finished_run_keeps_its_final_networks(finished):
    nets, step, name = load_model(finished)
    assert name == MODEL_FILE and step == 512 and set(nets) == {"agent"}
    # the same weights as the checkpoint written at the last update (step 512)
    ckpt = load_checkpoint(finished)
    assert ckpt["step"] == 512
    for k, v in ckpt["parts"]["agent"].items():
        assert torch.equal(nets["agent"].state_dict()[k], v), k
    assert (finished / MODEL_FILE).stat().st_size < 1_000_000          # small: the networks only


def test_watch_plays_the_evaluation_policy_deterministically(finished, capsys):
    first = _watch(capsys, finished, "--episodes", "3")
    assert len(first) == 3
    assert _watch(capsys, finished, "--episodes", "3") == first
    final = list(csv.DictReader(open(finished / "evals.csv")))[-1]       # the final evaluation, same seeds
    assert int(final["step"]) == 512
    assert np.mean(first) == pytest.approx(float(final["return_mean"]))
    assert np.std(first) == pytest.approx(float(final["return_std"]))


def test_watch_films_each_episode(finished, capsys):
    _watch(capsys, finished, "--episodes", "2", "--capture-video")
    files = sorted((finished / "videos-watch").glob("*.mp4"))
    assert len(files) == 2
    for path in files:
        data = path.read_bytes()
        assert len(data) > 500 and data[4:8] == b"ftyp"


def test_save_and_load_give_identical_outputs(tmp_path):
    torch.manual_seed(3)
    net = ActorCritic(spaces.Box(-1, 1, (4,), np.float32), spaces.Discrete(3), "mlp")
    save_model(tmp_path, {"agent": net}, 7, "ppo", "CartPole-v1")
    loaded, step, _ = load_model(tmp_path / MODEL_FILE)
    x = torch.randn(16, 4)
    with torch.no_grad():
        for a, b in zip(net(x), loaded["agent"](x)):
            assert torch.equal(a, b)
    assert step == 7 and not list(tmp_path.glob(".*.tmp"))


@pytest.mark.parametrize("algo, env", [("dqn", "CartPole-v1"), ("sac", "Pendulum-v1")])
def test_watch_replays_dqn_and_sac_final_evaluations(tmp_path, capsys, algo, env):
    extra = ["--learning-starts", "100", "--batch-size", "16", "--log-every", "100", "--checkpoint-every", "0"]
    assert run.main(_argv(tmp_path, algo, env, "300", *extra)) == 0
    capsys.readouterr()
    folder = tmp_path / env / algo / "seed0"
    returns = _watch(capsys, folder, "--episodes", "3")
    final = list(csv.DictReader(open(folder / "evals.csv")))[-1]
    assert np.mean(returns) == pytest.approx(float(final["return_mean"]), rel=1e-5)


def test_an_unfinished_run_is_watched_at_its_checkpoint(tmp_path, monkeypatch, capsys):
    stop_at_first_checkpoint(monkeypatch, _argv(tmp_path, "ppo", "CartPole-v1", "512", "--checkpoint-every", "256"))
    folder = tmp_path / "CartPole-v1" / "ppo" / "seed0"
    assert not (folder / MODEL_FILE).exists() and (folder / "checkpoint.pt").exists()
    capsys.readouterr()
    nets, step, name = load_model(folder)
    assert (name, step) == ("checkpoint.pt", 256)
    assert len(_watch(capsys, folder, "--episodes", "2")) == 2


def test_bad_input_is_one_line_and_exit_2(tmp_path, finished, capsys):
    empty = tmp_path / "CartPole-v1" / "ppo" / "seed0"
    empty.mkdir(parents=True)
    (empty / "config.json").write_text((finished / "config.json").read_text())
    broken = tmp_path / "broken.pt"
    broken.write_bytes(b"not a torch file")
    for target, extra in ((tmp_path / "nowhere", []), (tmp_path, []), (empty, []), (broken, []),
                          (finished, ["--episodes", "0"])):
        with pytest.raises(SystemExit) as exc:
            run.main(["--watch", str(target), *extra])
        assert exc.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("run.py: error: --"), err
    assert sorted(p.name for p in empty.iterdir()) == ["config.json"]      # nothing written


def test_a_fresh_start_replaces_model_pt_and_drops_the_watch_videos(tmp_path, capsys):
    assert run.main(_argv(tmp_path, "ppo", "CartPole-v1", "256", "--checkpoint-every", "0")) == 0
    folder = tmp_path / "CartPole-v1" / "ppo" / "seed0"
    _watch(capsys, folder, "--capture-video")
    (folder / "watch-explain").mkdir()
    (folder / "watch-explain" / "trace.jsonl").write_text("{}\n")     # as --explain leaves it
    assert list((folder / "videos-watch").glob("*.mp4"))
    argv = _argv(tmp_path, "ppo", "CartPole-v1", "128", "--checkpoint-every", "0", "--fresh")
    assert run.main(argv) == 0
    assert load_model(folder)[1] == 128 and not list((folder / "videos-watch").glob("*.mp4"))
    assert not list((folder / "watch-explain").iterdir())


@pytest.mark.parametrize("algo, extra", [
    ("h-ppo", ["--beta-anneal", "0"]),
    ("h-ppo", []),                                                   # annealed: beta_t is 0 at the end
    ("h-dqn", ["--beta-anneal", "0", "--learning-starts", "100", "--batch-size", "16", "--log-every", "100"]),
])
def test_watch_explain_traces_the_episode_with_the_priors_terms_at_the_final_beta(tmp_path, capsys, algo, extra):
    import json

    from runkeeper.audit import check_record
    assert run.main(_argv(tmp_path, algo, "CartPole-v1", "256", "--checkpoint-every", "128", *extra)) == 0
    folder = tmp_path / "CartPole-v1" / algo / "seed0"
    capsys.readouterr()
    returns = _watch(capsys, folder, "--explain")
    page = folder / "watch-explain" / "explain.html"
    assert page.is_file() and page.stat().st_size > 1000
    recs = [json.loads(x) for x in open(folder / "watch-explain" / "trace.jsonl")][1:]
    decisions = [r for r in recs if r["kind"] == "decision"]
    assert len(decisions) == min(int(returns[0]), 256)               # CartPole pays 1 a step
    final = 0.6 if extra else 0.0                                     # no annealing: the final beta is beta0
    assert {r["beta"] for r in decisions} == {final}
    assert any(abs(v) > 1e-6 for r in decisions for v in r["components"].values()) == bool(extra)
    if algo == "h-ppo":
        assert all(check_record(r) for r in decisions)               # sum of the terms - log Z = log-odds
    else:
        assert all(r["branch"] == "greedy" for r in decisions)
        assert all(abs(r["margin"] - r["q_margin"] - sum(r["components"].values())) < 1e-9 for r in decisions)


def test_watch_explain_refuses_a_run_without_the_prior_or_its_memory(tmp_path, capsys):
    assert run.main(_argv(tmp_path, "ppo", "CartPole-v1", "128", "--checkpoint-every", "128")) == 0
    assert run.main(_argv(tmp_path, "h-ppo", "CartPole-v1", "128", "--checkpoint-every", "0")) == 0
    capsys.readouterr()
    for algo in ("ppo", "h-ppo"):
        with pytest.raises(SystemExit) as exc:
            run.main(["--watch", str(tmp_path / "CartPole-v1" / algo / "seed0"), "--explain"])
        assert exc.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("run.py: error: --explain"), err
        assert not (tmp_path / "CartPole-v1" / algo / "seed0" / "watch-explain").exists()
