"""Which path computes the prior (hp_hr/speed/__init__.py): the numpy reference by default, the
compiled path with --fast-prior, HPHR_KERNELS forcing one or refused.

The first test is the reason for the default: a run executes the code of hp_hr/subscores.py, so an
edit there changes what ``run.py`` computes; under ``--fast-prior`` the same edit changes nothing
(the compiled path has its own copy of the arithmetic, held equal to the reference by
tests/test_kernels.py and the golden runs on both paths)."""
import json
from pathlib import Path
from types import SimpleNamespace

import pytest

import run as entry
from conftest import TIME_COLUMNS
from hp_hr import speed, subscores
from runkeeper.cli import UsageError, prior_label, resolve_prior_path
from runkeeper.runlog import run_dir

H_PPO = ["--algo", "h-ppo", "--env", "CartPole-v1", "--seed", "0", "--total-steps", "512", "--num-envs", "2",
         "--steps-per-update", "64", "--minibatch-size", "32", "--update-epochs", "2", "--eval-every", "256",
         "--eval-episodes", "2", "--quiet", "--checkpoint-every", "0", "--audit-records", "40"]
#: a student's edit of hp_hr/subscores.py: bheda (novelty) set to 0
EDIT = ("raw[..., 2] = 1.0 / np.sqrt(stats.count + 1.0) + stats.next_qvar", "raw[..., 2] = 0.0")


def edited_raw_subscores(monkeypatch) -> None:
    """Give ``subscores.raw_subscores`` the code of the edited file, as if subscores.py had been
    changed on disk: every caller that holds the function (``hooks.py`` imports it by name) runs it."""
    source = Path(subscores.__file__).read_text()
    assert source.count(EDIT[0]) == 1, "the edit's line moved: update EDIT"
    namespace: dict = {"__name__": "edited_subscores"}
    exec(compile(source.replace(*EDIT), subscores.__file__, "exec"), namespace)
    monkeypatch.setattr(subscores.raw_subscores, "__code__", namespace["raw_subscores"].__code__)


def h_ppo_run(out: Path, capsys, *extra: str) -> tuple[dict, dict, str]:
    """One short h-ppo run through run.py: (its logs without the time columns, config.json, the first
    line it printed)."""
    capsys.readouterr()
    assert entry.main([*H_PPO, "--out", str(out), *extra]) == 0
    first = capsys.readouterr().out.splitlines()[0]
    folder = run_dir(out, "CartPole-v1", "h-ppo", 0)
    logs = {}
    for name in ("evals.csv", "train.csv"):
        rows = [ln.split(",") for ln in (folder / name).read_text().splitlines()]
        keep = [i for i, col in enumerate(rows[0]) if col not in TIME_COLUMNS]
        logs[name] = [[r[i] for i in keep] for r in rows]
    logs["audit.jsonl"] = (folder / "audit.jsonl").read_text()
    return logs, json.loads((folder / "config.json").read_text()), first


def test_a_default_run_executes_subscores_py_and_fast_prior_the_compiled_path(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv(speed.ENV, raising=False)
    plain, config, first = h_ppo_run(tmp_path / "plain", capsys)
    assert first == "prior: " + speed.label(False)
    assert config["prior"] == speed.label(False) and config["args"]["fast_prior"] is False
    edited_raw_subscores(monkeypatch)
    edited, _, _ = h_ppo_run(tmp_path / "edited", capsys)
    assert edited["audit.jsonl"] != plain["audit.jsonl"]           # the decisions saw bheda = 0 ...
    assert edited["train.csv"] != plain["train.csv"]               # ... and the learning followed
    if not speed.available():
        pytest.skip("numba is not installed: no compiled path to compare")
    fast, config, first = h_ppo_run(tmp_path / "fast", capsys, "--fast-prior")
    assert first == "prior: " + speed.label(True)
    assert config["prior"] == speed.label(True) and config["args"]["fast_prior"] is True
    assert fast == plain                                            # the compiled path: the unedited numbers


def test_hphr_kernels_forces_a_path_and_an_unknown_value_is_refused(monkeypatch, capsys):
    def path(flag: bool, beta0: float = 0.6) -> bool:
        args = SimpleNamespace(fast_prior=flag, beta0=beta0)
        resolve_prior_path(args)
        return args.fast_prior

    monkeypatch.delenv(speed.ENV, raising=False)
    assert (path(False), path(True)) == (False, speed.available())
    for value, forced in (("numpy", False), ("NumPy", False), ("numba", True), ("", None)):
        monkeypatch.setenv(speed.ENV, value)
        assert speed.forced() is forced
        if forced is False:
            assert path(True) is False                               # a force-off beats --fast-prior
    monkeypatch.setenv(speed.ENV, "fast")
    with pytest.raises(UsageError, match="HPHR_KERNELS='fast'"):
        path(False)
    # without numba: --fast-prior warns and runs the reference; a forced numba is refused
    monkeypatch.setattr(speed, "available", lambda: False)
    monkeypatch.delenv(speed.ENV)
    capsys.readouterr()
    assert path(True) is False
    assert "--fast-prior: numba is not installed" in capsys.readouterr().err
    assert path(True, beta0=0.0) is True                             # no prior: nothing to warn about
    monkeypatch.setenv(speed.ENV, "numba")
    with pytest.raises(UsageError, match="HPHR_KERNELS=numba: numba is not installed"):
        path(False)


def test_the_label_names_the_path_or_says_the_prior_is_off():
    assert prior_label(SimpleNamespace(beta0=0.6, fast_prior=False)) == speed.label(False)
    assert prior_label(SimpleNamespace(beta0=0.6, fast_prior=True)) == speed.label(True)
    assert speed.label(True) != speed.label(False)
    for beta0 in (0.0, None):
        assert prior_label(SimpleNamespace(beta0=beta0, fast_prior=True)) == prior_label(SimpleNamespace())
