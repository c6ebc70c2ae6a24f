"""A2C / H-A2C (algorithms/a2c.py): the beta = lambda = 0 equivalence, determinism, the KL log, the
HP memory being fed, learning on CartPole, CLI smoke on every task."""
from pathlib import Path

import copy

import numpy as np
import pytest
import torch

from algorithms import a2c
from conftest import (CORRIDOR_LENGTH, N_ACTIONS, TAKEN, TIME_COLUMNS, binomial_ok, corridor_args,
                      corridor_shaped_reward, metric, p_last, read_csv, short_evaluate, spy_on, train_cli)
from hp_hr.schedules import beta_schedule
from predicates.registry import all_tasks, get_task

RUN = ["--total-steps", "400", "--eval-every", "100", "--eval-episodes", "2", "--no-early-stop"]


def test_paper_hyperparameters_are_the_defaults():
    a = a2c.Args()
    assert (a.num_envs, a.num_steps, a.learning_rate, a.gamma, a.gae_lambda, a.vf_coef, a.ent_coef,
            a.max_grad_norm) == (8, 5, 1e-3, 0.99, 0.95, 0.5, 0.01, 0.5)


def test_h_a2c_with_hooks_off_reproduces_a2c(tmp_path):
    base = train_cli(tmp_path, "a2c", "CartPole-v1", *RUN)
    h = train_cli(tmp_path, "h-a2c", "CartPole-v1", *RUN, "--beta0", "0", "--lam", "0")
    assert read_csv(base / "evals.csv", TIME_COLUMNS) == read_csv(h / "evals.csv", TIME_COLUMNS)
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


# ---- the method's lines, through the real loop (the Corridor probe task of conftest.py) ------------

class RecordingAgent(a2c.ActorCritic):
    made: list = []

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        RecordingAgent.made.append(self)


def test_h_a2c_acts_from_pi_prime(tmp_path):
    """Alg. 2 l.4: taken actions follow pi' ∝ pi_theta exp(beta_t HP); with a learning rate of 1e-12
    pi_theta stays uniform on the Corridor, so the proportion is the formula's at each beta_t."""
    args, task = corridor_args(a2c, "h-a2c", tmp_path, total_steps=2000, beta0=1.0, lam=0.0, weights="0,1,0,0",
                               learning_rate=1e-12)
    a2c.train(args, task)
    acts = np.array([int(a) for _, a in TAKEN])
    assert len(acts) == 2000
    p = np.array([p_last(beta_schedule(1.0, s, 2000)) for s in (np.arange(2000) // 8 + 1) * 8])
    assert binomial_ok((acts == N_ACTIONS - 1).sum(), p.sum(), (p * (1 - p)).sum())
    # beta0 = 0: the prior is off and the actions follow pi_theta
    args, task = corridor_args(a2c, "h-a2c", tmp_path / "b0", total_steps=2000, beta0=0.0, lam=0.0,
                               learning_rate=1e-12)
    a2c.train(args, task)
    acts = np.array([int(a) for _, a in TAKEN])
    assert binomial_ok((acts == N_ACTIONS - 1).sum(), 2000 / 3, 2000 * 2 / 9)


def test_the_shaped_reward_reaches_gae(tmp_path, monkeypatch):
    """Alg. 2 l.6-7 on the Corridor: r' with Phi(s') = 0 at termination, the real final Phi at truncation."""
    calls = spy_on(monkeypatch, a2c, "gae")
    args, task = corridor_args(a2c, "h-a2c", tmp_path, total_steps=400, lam=0.7, gamma=0.9)
    a2c.train(args, task)
    rewards = torch.cat([c[0][0] for c in calls]).numpy()          # [updates * T, N], in step order
    terminated = torch.cat([c[0][3] for c in calls]).numpy()
    t = np.arange(len(rewards))
    k = t % CORRIDOR_LENGTH + 1
    term = (k == CORRIDOR_LENGTH) & ((t // CORRIDOR_LENGTH) % 2 == 0)
    expected = np.array([corridor_shaped_reward(int(kk), bool(tt), 0.9, 0.7) for kk, tt in zip(k, term)])
    np.testing.assert_allclose(rewards, np.repeat(expected[:, None], 8, 1), rtol=0, atol=1e-6)
    np.testing.assert_array_equal(terminated, np.repeat(term[:, None], 8, 1))


def test_the_update_is_alg2_loss_computed_by_hand(tmp_path, monkeypatch):
    """Alg. 2 l.8-10 on the sixth rollout (pi_theta is no longer uniform there): the gradient the loop clips and applies is the gradient of
    -E[log pi_theta(a|s) A'] + 0.5 E[(V(s) - G)^2] - 0.01 H(pi_theta), on pi_theta's own log-probs of
    the taken actions, with A' and G from the rollout's GAE."""
    RecordingAgent.made.clear()
    monkeypatch.setattr(a2c, "ActorCritic", RecordingAgent)
    gae_calls = spy_on(monkeypatch, a2c, "gae")
    seen, real_clip = [], torch.nn.utils.clip_grad_norm_

    def clip_spy(parameters, max_norm, *a, **kw):
        params = list(parameters)
        agent = RecordingAgent.made[0]                # each update's network before its Adam step
        seen.append((copy.deepcopy(agent), [p.grad.detach().clone() for p in params]))
        return real_clip(params, max_norm, *a, **kw)

    monkeypatch.setattr(torch.nn.utils, "clip_grad_norm_", clip_spy)
    args, task = corridor_args(a2c, "h-a2c", tmp_path, total_steps=80, num_envs=2, num_steps=4, beta0=0.6,
                               lam=0.5, learning_rate=0.05)
    a2c.train(args, task)
    u = 5
    agent, grads = seen[u]
    adv, ret = gae_calls[u][1]
    obs = torch.zeros(8, 4)                           # every state the Corridor lets the agent act in is zeros
    actions = torch.tensor([int(a) for _, a in TAKEN[8 * u:8 * u + 8]])
    agent.zero_grad()
    head, v = agent(obs)
    dist = torch.distributions.Categorical(logits=head)
    pg = -(dist.log_prob(actions) * adv.reshape(-1)).mean()
    vl = ((v - ret.reshape(-1)) ** 2).mean()
    assert dist.entropy().mean() < np.log(N_ACTIONS) - 1e-4      # not uniform: the entropy term has a gradient
    (pg + 0.5 * vl - 0.01 * dist.entropy().mean()).backward()
    for p, g in zip(agent.parameters(), grads):
        torch.testing.assert_close(p.grad, g, rtol=1e-5, atol=1e-7)
    assert any(g.abs().sum() > 0 for g in grads)


def test_logged_beta_follows_the_schedule_to_zero(tmp_path):
    args, task = corridor_args(a2c, "h-a2c", tmp_path, total_steps=4100)
    d = Path(a2c.train(args, task)["run_dir"])
    rows = [r for r in read_csv(d / "train.csv") if r.get("beta", "") != ""]
    budget = 4100 // 40 * 40
    for r in rows:
        assert float(r["beta"]) == pytest.approx(beta_schedule(0.6, int(r["step"]), budget), abs=1e-12)
    assert int(rows[-1]["step"]) == budget and float(rows[-1]["beta"]) == 0.0


def test_a2c_learns_cartpole(tmp_path):
    """Paper hyperparameters (8 envs, T = 5, lr 1e-3); A2C's greedy evaluations swing a lot on
    CartPole, so we check the best evaluation: random play scores ~20.  ~13 s on one CPU core."""
    d = train_cli(tmp_path, "a2c", "CartPole-v1", "--total-steps", "40000", "--eval-every", "4000",
                  "--no-early-stop")
    returns = metric(read_csv(d / "evals.csv"), "return_mean")
    assert returns[0] < 60
    assert max(returns) > 100, returns


@pytest.mark.parametrize("task_name", list(all_tasks()))
def test_cli_smoke_every_task(task_name, tmp_path, monkeypatch):
    """h-a2c on every task (a superset of a2c's code path), a2c on CartPole and MiniGrid-DoorKey-5x5."""
    from runkeeper.runlog import Run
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
