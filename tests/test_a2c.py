"""A2C / H-A2C (algorithms/a2c.py): the beta = lambda = 0 equivalence, determinism, the KL log, the
HP memory being fed, learning on CartPole, CLI smoke on every task."""
import csv
from pathlib import Path

import numpy as np
import pytest

import run as entry
from algorithms import a2c
from hp_hr.runlog import run_dir
from predicates.registry import all_tasks, get_task

RUN = ["--total-steps", "400", "--eval-every", "100", "--eval-episodes", "2", "--no-early-stop"]


def train_cli(tmp_path, algo, env, *extra, seed=0):
    argv = ["--algo", algo, "--env", env, "--seed", str(seed), "--out", str(tmp_path), "--quiet", *extra]
    assert entry.main(argv) == 0
    return run_dir(tmp_path, env, algo, seed)


def read_csv(path: Path, drop=()):
    with open(path) as fh:
        return [{k: v for k, v in r.items() if k not in drop} for r in csv.DictReader(fh)]


def metric(rows, key):
    return [float(r[key]) for r in rows if r.get(key, "") != ""]


def test_paper_hyperparameters_are_the_defaults():
    a = a2c.Args()
    assert (a.num_envs, a.num_steps, a.learning_rate, a.gamma, a.gae_lambda, a.vf_coef, a.ent_coef,
            a.max_grad_norm) == (8, 5, 1e-3, 0.99, 0.95, 0.5, 0.01, 0.5)


def test_h_a2c_with_hooks_off_reproduces_a2c(tmp_path):
    base = train_cli(tmp_path, "a2c", "CartPole-v1", *RUN)
    h = train_cli(tmp_path, "h-a2c", "CartPole-v1", *RUN, "--beta0", "0", "--lam", "0")
    assert read_csv(base / "evals.csv", ("wall_s",)) == read_csv(h / "evals.csv", ("wall_s",))
    assert read_csv(base / "train.csv", ("sps",)) == read_csv(h / "train.csv", ("sps",))


def test_same_seed_same_run(tmp_path):
    a = read_csv(train_cli(tmp_path / "a", "h-a2c", "CartPole-v1", *RUN) / "train.csv", ("sps",))
    b = read_csv(train_cli(tmp_path / "b", "h-a2c", "CartPole-v1", *RUN) / "train.csv", ("sps",))
    assert a == b


def test_kl_logged_and_memory_fed_with_td_errors(tmp_path, monkeypatch):
    from hp_hr.hooks import PriorHook
    fed = []
    real = PriorHook.observe

    def spy(self, obs, actions, delta, reward, phi_s, phi_next, violation, next_qvar=None):
        fed.append((len(obs), len(actions), np.asarray(delta), np.asarray(violation)))
        return real(self, obs, actions, delta, reward, phi_s, phi_next, violation, next_qvar)

    monkeypatch.setattr(PriorHook, "observe", spy)
    d = train_cli(tmp_path, "h-a2c", "CartPole-v1", *RUN)
    assert len(fed) == 400 // 40 and all(n == 40 and m == 40 and dl.shape == (40,) for n, m, dl, _ in fed)
    assert all(np.isfinite(dl).all() and np.abs(dl).sum() > 0 for _, _, dl, _ in fed)
    rows = read_csv(d / "train.csv")
    assert all(k > 0 for k, b in zip(metric(rows, "kl_biased_vs_base"), metric(rows, "beta")) if b > 0)
    base = read_csv(train_cli(tmp_path, "a2c", "CartPole-v1", *RUN) / "train.csv")
    assert set(metric(base, "kl_biased_vs_base")) == {0.0}


def test_a2c_learns_cartpole(tmp_path):
    """Paper hyperparameters (8 envs, T = 5, lr 1e-3); A2C's greedy evaluations swing a lot on
    CartPole, so we check the best evaluation: random play scores ~20.  ~13 s on one CPU core."""
    d = train_cli(tmp_path, "a2c", "CartPole-v1", "--total-steps", "40000", "--eval-every", "4000",
                  "--no-early-stop")
    returns = metric(read_csv(d / "evals.csv"), "return_mean")
    assert returns[0] < 60
    assert max(returns) > 100, returns


def short_evaluate(self, policy):
    """Smoke tests only: one evaluation episode cut at 20 steps (Atari episodes run for minutes)."""
    env = self.task.make_env(train=False, with_predicates=False)
    obs, _ = env.reset(seed=0)
    total = 0.0
    for _ in range(20):
        action = policy(obs[None])[0]
        assert env.action_space.contains(action)
        obs, r, term, trunc, _ = env.step(action)
        total += float(r)
        if term or trunc:
            break
    env.close()
    return [total]


@pytest.mark.parametrize("task_name", list(all_tasks()))
def test_cli_smoke_every_task(task_name, tmp_path, monkeypatch):
    """h-a2c on every task (a superset of a2c's code path), a2c on CartPole and MiniGrid-DoorKey-5x5."""
    from hp_hr.runlog import Run
    monkeypatch.setattr(Run, "evaluate", short_evaluate)
    task = get_task(task_name)
    for algo in ("h-a2c", "a2c"):
        if algo not in task.algos or (algo == "a2c" and task_name not in ("CartPole-v1", "MiniGrid-DoorKey-5x5")):
            continue
        d = train_cli(tmp_path, algo, task_name, "--num-envs", "2", "--total-steps", "40", "--eval-every", "20",
                      "--no-early-stop")
        for name in ("config.json", "evals.csv", "train.csv", "summary.json"):
            assert (d / name).exists(), name
        assert [int(r["step"]) for r in read_csv(d / "evals.csv")] == [0, 20, 40]
