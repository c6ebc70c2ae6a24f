"""``run.py --config FILE`` (run.py: ``config_argv``): a run's config.json reruns its flags, flags given
beside it override them, and a bad file is one line and exit status 2 with nothing written."""
import csv
import json

import pytest

import run

PPO_TINY = ["--num-envs", "2", "--steps-per-update", "64", "--minibatch-size", "32", "--update-epochs", "2"]


def _evals(folder):
    return [r[:5] for r in csv.reader(open(folder / "evals.csv"))]      # without the time columns


@pytest.fixture(scope="module")
def first(tmp_path_factory):
    out = tmp_path_factory.mktemp("config")
    assert run.main(["--algo", "h-ppo", "--env", "CartPole-v1", *PPO_TINY, "--total-steps", "512", "--eval-every",
                     "256", "--eval-episodes", "2", "--beta0", "0.4", "--out", str(out / "a"), "--quiet"]) == 0
    return out, out / "a" / "CartPole-v1" / "h-ppo" / "seed0"


def test_config_reruns_the_same_run(first):
    out, folder = first
    assert run.main(["--config", str(folder / "config.json"), "--out", str(out / "b")]) == 0
    again = out / "b" / "CartPole-v1" / "h-ppo" / "seed0"
    assert _evals(again) == _evals(folder)
    args = json.loads((again / "config.json").read_text())["args"]
    saved = json.loads((folder / "config.json").read_text())["args"]
    assert {k: v for k, v in args.items() if k != "out"} == {k: v for k, v in saved.items() if k != "out"}
    assert args["beta0"] == 0.4


def test_flags_beside_config_override_it(first):
    out, folder = first
    assert run.main([f"--config={folder / 'config.json'}", "--seed", "5", "--out", str(out / "c")]) == 0
    other = out / "c" / "CartPole-v1" / "h-ppo" / "seed5"
    args = json.loads((other / "config.json").read_text())["args"]
    assert args["seed"] == 5 and args["beta0"] == 0.4 and args["total_steps"] == 512
    assert _evals(other) != _evals(folder)


def test_a_bad_config_file_is_one_line_and_exit_2(tmp_path, first, capsys):
    _, folder = first
    not_json = tmp_path / "x.json"
    not_json.write_text("{nope")
    no_args = tmp_path / "y.json"
    no_args.write_text(json.dumps({"task": {}}))
    foreign = tmp_path / "z.json"
    saved = json.loads((folder / "config.json").read_text())
    foreign.write_text(json.dumps({**saved, "args": {**saved["args"], "no_such_flag": 1}}))
    for argv in (["--config", str(tmp_path / "missing.json")], ["--config", str(not_json)],
                 ["--config", str(no_args)], ["--config", str(foreign)], ["--config"]):
        with pytest.raises(SystemExit) as exc:
            run.main(argv + ["--out", str(tmp_path / "out")] if len(argv) > 1 else argv)
        assert exc.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("run.py: error: --config"), err
    assert not (tmp_path / "out").exists()
