"""run.py's contract for bad input: exit status 2 and one line that names the argument."""
import importlib.util
import json
import sys

import numpy as np
import pytest

import run
from runkeeper.cli import CommonArgs, UsageError, resolve
from predicates.registry import TaskError, get_task


def _exit(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        run.main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    return exc.value.code, err


def _needs(module):
    if importlib.util.find_spec(module) is None:
        pytest.skip(f"{module} not written yet")


def test_help_lists_every_algorithm_and_task(capsys):
    assert run.main(["--help"]) == 0
    out = capsys.readouterr().out
    for algo in run.ALGOS:
        assert algo in out
    for name in ("CartPole-v1", "Pong-RAM"):
        assert name in out


def test_unknown_algorithm(capsys):
    code, err = _exit(["--algo", "h-dqm", "--env", "CartPole-v1"], capsys)
    assert code == 2 and len(err) == 1 and "--algo" in err[0] and "'h-dqn'" in err[0]


def test_unknown_task_names_closest_match(capsys):
    _needs("algorithms.dqn")
    code, err = _exit(["--algo", "dqn", "--env", "Pong-RAMM"], capsys)
    assert code == 2 and "--env" in err[-1] and "'Pong-RAM'" in err[-1]
    with pytest.raises(TaskError, match="Valid tasks"):
        get_task("NoSuchTask-v9")


@pytest.mark.parametrize("argv,flag", [
    (["--algo", "sac", "--env", "CartPole-v1"], "continuous"),
    (["--algo", "dqn", "--env", "Pendulum-v1"], "discrete"),
    (["--algo", "dqn", "--env", "CartPole-v1", "--total-steps", "0"], "--total-steps"),
    (["--algo", "h-dqn", "--env", "CartPole-v1", "--weights", "0.5,0.5,0.5,0.5"], "--weights"),
    (["--algo", "h-dqn", "--env", "CartPole-v1", "--weights", "0.5,0.5"], "--weights"),
    (["--algo", "h-dqn", "--env", "CartPole-v1", "--beta0", "-1"], "--beta0"),
    (["--algo", "dqn", "--env", "CartPole-v1", "--beta0", "0.5"], "--beta0"),
    (["--algo", "h-dqn", "--env", "CartPole-v1", "--alpha", "1,1"], "--alpha"),
    (["--algo", "h-dqn", "--env", "CartPole-v1", "--drop", "nope"], "--drop"),
])
def test_bad_arguments_exit_2_with_one_clear_line(argv, flag, capsys, tmp_path):
    _needs("algorithms." + {"sac": "sac"}.get(argv[1], "dqn"))
    code, err = _exit(argv + ["--out", str(tmp_path)], capsys)
    assert code == 2, err
    assert len(err) == 1 and flag in err[0], err
    assert not any(tmp_path.iterdir()), "no run folder may be written for bad input"


def test_resolve_fills_defaults_from_task_and_algorithm():
    task = get_task("CartPole-v1")
    a = resolve(CommonArgs(algo="h-dqn", env="CartPole-v1"), task)
    assert (a.beta0, a.lam, a.total_steps) == (0.6, 0.5, task.budget)
    assert a.weights_v == (0.25,) * 4
    b = resolve(CommonArgs(algo="pbrs-ppo", env="CartPole-v1", total_steps=1000), task)
    assert (b.beta0, b.lam, b.eval_every) == (0.0, 0.5, 100)
    with pytest.raises(UsageError, match="--device"):
        resolve(CommonArgs(algo="dqn", env="CartPole-v1", device="tpu"), task)


def test_missing_optional_dependency_is_named(capsys, tmp_path, monkeypatch):
    (tmp_path / "fake_algo_missing_dep.py").write_text("import not_a_real_package_xyz\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(run.ALGOS, "fake", "fake_algo_missing_dep")
    code, err = _exit(["--algo", "fake", "--env", "CartPole-v1"], capsys)
    assert code == 2 and "not_a_real_package_xyz" in err[0] and "pip install" in err[0]
    sys.modules.pop("fake_algo_missing_dep", None)


def test_generic_gymnasium_id_runs_with_zero_potential():
    task = get_task("Acrobot-v1")
    assert task.predicate_names == () and task.action == "discrete"
    env = task.make_env()
    _, info = env.reset(seed=0)
    assert info["phi"] == 0.0
    json.dumps(task.note)


def test_own_predicates_from_a_file_swap_in():
    from run import resolve_task
    task = resolve_task(CommonArgs(algo="h-ppo", env="CartPole-v1", predicates="examples/my_predicates.py:CalmPole"),
                        get_task("CartPole-v1"))
    assert task.predicate_names == ("calm", "upright")
    env = task.make_env(alpha=(0.25, 0.75))
    _, info = env.reset(seed=0)
    assert 0.0 <= info["phi"] <= 1.0 and info["psi"].shape == (2,)
    for bad, msg in (("examples/my_predicates.py", "FILE.py:CLASS"), ("nofile.py:X", "no such file"),
                     ("examples/my_predicates.py:np", "not a PredicateSet")):
        with pytest.raises(UsageError, match=msg):
            resolve_task(CommonArgs(predicates=bad), get_task("CartPole-v1"))


def test_corrupt_inverts_a_seeded_subset_and_is_recorded():
    from run import resolve_task
    clean = get_task("CartPole-v1")
    task = resolve_task(CommonArgs(env="CartPole-v1", corrupt=0.25, seed=7), clean)
    assert "corrupted (inverted) predicates:" in task.note
    e_clean, e_bad = clean.make_env(), task.make_env()
    _, i_clean = e_clean.reset(seed=0)
    _, i_bad = e_bad.reset(seed=0)
    changed = np.isclose(i_bad["psi"], 1.0 - i_clean["psi"]) & ~np.isclose(i_bad["psi"], i_clean["psi"])
    assert changed.sum() == 1
    for bad in (1.5, -0.1):
        with pytest.raises(UsageError, match="--corrupt"):
            resolve_task(CommonArgs(env="CartPole-v1", corrupt=bad), clean)
    with pytest.raises(UsageError, match="no predicates"):
        resolve_task(CommonArgs(env="Acrobot-v1", corrupt=0.25), get_task("Acrobot-v1"))


def test_predicates_outside_unit_interval_exit_2_with_one_line(tmp_path, capsys):
    _needs("algorithms.ppo")
    bad = tmp_path / "bad_predicates.py"
    bad.write_text("import numpy as np\nfrom hp_hr.potential import PredicateSet\n\n"
                   "class Bad(PredicateSet):\n    names = ('calm',)\n\n"
                   "    def psi(self, env, obs, info):\n        return np.array([1.5])\n")
    code, err = _exit(["--algo", "h-ppo", "--env", "CartPole-v1", "--predicates", f"{bad}:Bad",
                       "--total-steps", "4096", "--out", str(tmp_path / "runs"), "--quiet"], capsys)
    assert code == 2 and len(err) == 1 and "calm=1.5" in err[0] and "[0, 1]" in err[0]
