"""Tests of algorithms/dqn.py (DQN / H-DQN, Alg. 1): targets, replay, biased selection, shaping,
the bit-for-bit equivalence of h-dqn with the hooks off, the audit identity, learning, CLI smoke."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from scipy import stats

import run as run_py
from algorithms import dqn
from conftest import (CORRIDOR_LENGTH, N_ACTIONS, TAKEN, TIME_COLUMNS, binomial_ok, corridor_args,
                      corridor_shaped_reward, p_last, read_csv)
from hp_hr.schedules import beta_schedule
from runkeeper.cli import resolve
from predicates import registry


def make_args(algo: str, env: str, tmp_path: Path, **kw) -> dqn.Args:
    """Args exactly as run.py would build them (defaults, then ``resolve``)."""
    base = dict(algo=algo, env=env, out=str(tmp_path), quiet=True, early_stop=False)
    base.update(kw)
    args = dqn.Args(**base)
    task = registry.get_task(env)
    args = resolve(args, task)
    dqn.validate(args, task)
    return args, task


SMALL = dict(total_steps=600, eval_every=200, eval_episodes=2, learning_starts=100, buffer_size=2000,
             batch_size=16, target_update=100, epsilon_steps=400, log_every=100)


# ---- Alg. 1 l.11: the TD target ------------------------------------------------------------

def test_td_target_hand_batch_terminated_and_truncated():
    # three transitions: ongoing, terminated, truncated (time limit; next_q is Qbar at the real final obs)
    rewards = torch.tensor([1.0, 0.5, -1.0])
    terminated = torch.tensor([0.0, 1.0, 0.0])
    next_q = torch.tensor([[2.0, 3.0], [10.0, 20.0], [4.0, -1.0]])
    y = dqn.td_target(rewards, terminated, next_q, gamma=0.9)
    expected = torch.tensor([1.0 + 0.9 * 3.0, 0.5, -1.0 + 0.9 * 4.0])
    torch.testing.assert_close(y, expected)



# ---- Alg. 1 l.5-6: heuristic-biased selection ----------------------------------------------

def test_biased_selection_matches_softmax_q_over_tau_plus_beta_hp():
    q = torch.tensor([[1.0, 0.2, -0.5, 0.7]])
    hp = torch.tensor([[-1.0, 0.8, 0.3, 0.0]])
    beta, tau, n = 0.6, 0.5, 40_000
    rng = np.random.default_rng(3)
    # exploratory branch only (eps = 1): frequencies against the exact softmax, chi-square
    a, _ = dqn.select_actions(q.expand(n, 4), hp.expand(n, 4), beta, eps=1.0, temperature=tau, rng=rng)
    p = torch.softmax(q.double() / tau + beta * hp.double(), -1)[0].numpy()
    p = p / p.sum()
    counts = np.bincount(a, minlength=4)
    assert stats.chisquare(counts, p * n).pvalue > 1e-3
    # greedy branch (eps = 0): argmax(Q + beta HP), which differs here from argmax Q
    g, _ = dqn.select_actions(q, hp, beta, eps=0.0, temperature=tau, rng=rng)
    assert g[0] == int(torch.argmax(q + beta * hp)) == 3 and int(torch.argmax(q)) == 0
    # the mixture: eps * softmax + (1 - eps) * one-hot(greedy)
    eps = 0.3
    a, _ = dqn.select_actions(q.expand(n, 4), hp.expand(n, 4), beta, eps=eps, temperature=tau, rng=rng)
    mix = eps * p + (1 - eps) * np.eye(4)[3]
    mix = mix / mix.sum()
    assert stats.chisquare(np.bincount(a, minlength=4), mix * n).pvalue > 1e-3
    # without HP the exploratory branch is Boltzmann on Q/tau (plain dqn)
    a, _ = dqn.select_actions(q.expand(n, 4), None, 0.0, eps=1.0, temperature=tau, rng=rng)
    p0 = torch.softmax(q.double() / tau, -1)[0].numpy()
    p0 = p0 / p0.sum()
    assert stats.chisquare(np.bincount(a, minlength=4), p0 * n).pvalue > 1e-3


# ---- Alg. 1 l.8-9: the stored reward is the shaped one ---------------------------------------

def _cartpole_phi(obs: np.ndarray) -> np.ndarray:
    """Phi of CartPole's two predicates with uniform alpha (predicates/classic.py)."""
    up = np.clip(1 - np.abs(obs[..., 2]) / 0.2095, 0, 1)
    centred = np.clip(1 - np.abs(obs[..., 0]) / 2.4, 0, 1)
    return 0.5 * up + 0.5 * centred


def test_stored_reward_is_shaped_with_zero_potential_at_termination(tmp_path):
    args, task = make_args("h-dqn", "CartPole-v1", tmp_path, **{**SMALL, "total_steps": 400})
    box = {}
    dqn.train(args, task, inspect=box)
    rb = box["replay"]
    n = rb.pos                                                     # no wrap: buffer 2000 > 400 steps
    obs, term = rb.obs[:n, 0], rb.terminated[:n, 0]
    ex = {k: v[:n, 0].astype(np.float64) for k, v in rb.extras.items()}
    assert term.sum() >= 5 and not rb.truncated[:n].any()
    # Phi(s) is the potential of the stored observation, Phi(s') that of its successor or 0 at termination
    np.testing.assert_allclose(ex["phi_s"], _cartpole_phi(obs.astype(np.float64)), atol=1e-6)
    succ = _cartpole_phi(rb.obs[1:n, 0].astype(np.float64))
    np.testing.assert_allclose(ex["phi_next"][:-1][~term[:-1]], succ[~term[:-1]], atol=1e-6)
    assert np.all(ex["phi_next"][term] == 0.0)
    # r' = r + lambda dPhi, dPhi = gamma Phi(s') - Phi(s)
    expected = ex["reward"] + args.lam * (args.gamma * ex["phi_next"] - ex["phi_s"])
    np.testing.assert_allclose(rb.rewards[:n, 0], expected, atol=1e-6)
    assert np.all(ex["violation"][term] == 1.0)                    # CartPole's safety predicate = falling


# ---- bit-for-bit equivalence and determinism ------------------------------------------------

def _run(tmp_path, name, algo, **kw):
    args, task = make_args(algo, "CartPole-v1", tmp_path / name, **{**SMALL, **kw})
    box = {}
    summary = dqn.train(args, task, inspect=box)
    return read_csv(Path(summary["run_dir"]) / "evals.csv", drop=TIME_COLUMNS), box["q_net"].state_dict()


def _same_params(a, b) -> bool:
    return all(torch.equal(a[k], b[k]) for k in a)


def test_h_dqn_with_hooks_off_is_dqn_and_runs_are_deterministic(tmp_path):
    ev_dqn, p_dqn = _run(tmp_path, "a", "dqn")
    ev_h0, p_h0 = _run(tmp_path, "b", "h-dqn", beta0=0.0, lam=0.0)
    assert ev_dqn == ev_h0 and _same_params(p_dqn, p_h0)
    ev_h1, p_h1 = _run(tmp_path, "c", "h-dqn")
    ev_h2, p_h2 = _run(tmp_path, "d", "h-dqn")
    assert ev_h1 == ev_h2 and _same_params(p_h1, p_h2)             # same seed twice, hooks on
    assert not _same_params(p_dqn, p_h1)                           # and the hooks do change the run


def test_h_dqn_with_several_envs(tmp_path):
    args, task = make_args("h-dqn", "CartPole-v1", tmp_path, **{**SMALL, "total_steps": 300, "num_envs": 3})
    box = {}
    summary = dqn.train(args, task, inspect=box)
    rb = box["replay"]
    assert summary["budget_used"] == 300 and rb.obs.shape[1] == 3 and len(rb) == 300
    # each env's stream is contiguous: where no episode ended, s' of row i is the observation of row i+1
    ended = rb.terminated[:99] | rb.truncated[:99]
    x_next = rb.obs[:99, :, 0] + 0.02 * rb.obs[:99, :, 1]          # CartPole's Euler step of x
    assert np.allclose(rb.obs[1:100, :, 0][~ended], x_next[~ended], atol=1e-5)


# ---- HP active: the audit identity of Sec. III-D at the acting step --------------------------

def test_h_dqn_prior_is_active_and_log_odds_decompose(tmp_path):
    args, task = make_args("h-dqn", "CartPole-v1", tmp_path, **{**SMALL, "total_steps": 1000, "log_every": 50})
    summary = dqn.train(args, task)
    rows = [r for r in read_csv(Path(summary["run_dir"]) / "train.csv") if r["audit_err"] != ""]
    active = [r for r in rows if float(r["beta"]) > 0]
    assert len(active) >= 10
    assert max(float(r["kl_prior"]) for r in active) > 1e-4        # HP moves the behaviour policy
    assert max(float(r["audit_err"]) for r in active) < 1e-6       # sum of parts = log pi' - log pi


# ---- the method's lines, through the real loop (the Corridor probe task of conftest.py) ------------

def test_h_dqn_acts_by_alg1_l5_l6_with_the_prior(tmp_path):
    """Alg. 1 l.5-6 in the real loop: with Q = 0 (no update yet, zero observations) and epsilon 0.5 the
    last action is taken with probability 0.5 softmax(beta_t HP)[-1] + 0.5 [argmax(beta_t HP) is it],
    beta_t the schedule's at the step each decision brings the run to (0 at the last one: then
    argmax of equal values is action 0).  With beta0 = 0 the greedy branch never picks it."""
    for beta0 in (1.0, 0.0):
        args, task = corridor_args(dqn, "h-dqn", tmp_path / str(beta0), total_steps=2000, num_envs=4,
                                   beta0=beta0, lam=0.0, weights="0,1,0,0", learning_starts=10 ** 6,
                                   start_e=0.5, end_e=0.5, log_every=500)
        dqn.train(args, task)
        acts = np.array([int(a) for _, a in TAKEN])
        assert len(acts) == 2000
        betas = np.array([beta_schedule(beta0, s, 2000) for s in (np.arange(2000) // 4 + 1) * 4])
        p = np.array([0.5 * p_last(b) + 0.5 * (b > 0) for b in betas])
        assert binomial_ok((acts == N_ACTIONS - 1).sum(), p.sum(), (p * (1 - p)).sum()), beta0


def test_the_replay_holds_the_shaped_reward(tmp_path):
    """Alg. 1 l.8-9: D stores r' = r + lambda dPhi, dPhi = gamma Phi(s') - Phi(s), Phi(s') = 0 at termination and
    the real final observation's Phi at a truncation, and ``terminated`` only for terminations."""
    args, task = corridor_args(dqn, "h-dqn", tmp_path, total_steps=60, lam=0.7, gamma=0.9, learning_starts=20,
                               batch_size=4)
    box = {}
    dqn.train(args, task, inspect=box)
    rb = box["replay"]
    t = np.arange(60)
    k = t % CORRIDOR_LENGTH + 1
    term = (k == CORRIDOR_LENGTH) & ((t // CORRIDOR_LENGTH) % 2 == 0)
    expected = [corridor_shaped_reward(int(kk), bool(tt), 0.9, 0.7) for kk, tt in zip(k, term)]
    np.testing.assert_allclose(rb.rewards[:60, 0], expected, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(rb.terminated[:60, 0], term)
    np.testing.assert_array_equal(rb.truncated[:60, 0], (k == CORRIDOR_LENGTH) & ~term)


@pytest.mark.parametrize("num_envs", [1, 3])
def test_warm_start_train_freq_and_target_copies_happen_on_schedule(tmp_path, monkeypatch, num_envs):
    """Not in Alg. 1 but in Sec. IV-D: no update before --learning-starts, then one every --train-freq
    agent steps (l.10-11); Qbar <- Q every --target-update agent steps (l.12).  With N envs a vector
    step takes agent steps t-N+1..t and runs the updates and the copy of each of them at t."""
    updates, copies = [], []
    real_loss, real_load = dqn.F.smooth_l1_loss, dqn.QNetwork.load_state_dict

    def loss_spy(*a, **kw):
        updates.append(len(TAKEN))                    # the agent steps taken so far
        return real_loss(*a, **kw)

    def load_spy(self, *a, **kw):
        copies.append(len(TAKEN))
        return real_load(self, *a, **kw)

    monkeypatch.setattr(dqn.F, "smooth_l1_loss", loss_spy)
    monkeypatch.setattr(dqn.QNetwork, "load_state_dict", load_spy)
    args, task = corridor_args(dqn, "h-dqn", tmp_path, total_steps=300, learning_starts=50, train_freq=4,
                               target_update=70, batch_size=8, num_envs=num_envs)
    dqn.train(args, task)
    n = num_envs
    assert updates == [t for t in range(n, 301, n) if t >= 50 for s in range(t - n + 1, t + 1) if s % 4 == 0]
    assert copies == [0] + [t for t in range(n, 301, n) if any(s % 70 == 0 for s in range(t - n + 1, t + 1))]


def test_logged_beta_follows_the_schedule_to_zero(tmp_path):
    args, task = corridor_args(dqn, "h-dqn", tmp_path, total_steps=1000, learning_starts=100, log_every=100)
    d = Path(dqn.train(args, task)["run_dir"])
    rows = [r for r in read_csv(d / "train.csv") if r.get("beta", "") != ""]
    assert [int(r["step"]) for r in rows] == list(range(100, 1001, 100))
    for r in rows:
        assert float(r["beta"]) == pytest.approx(beta_schedule(0.6, int(r["step"]), 1000), abs=1e-12)
    assert float(rows[-1]["beta"]) == 0.0 and float(read_csv(d / "evals.csv")[-1]["beta"]) == 0.0


# ---- learning check ---------------------------------------------------------------------------

def test_dqn_learns_cartpole(tmp_path):
    # a quick configuration (small replay, short schedules); the paper's defaults are for 2.5M steps.
    # Seeds 0 and 1 both end above 150 here (random policy: about 20).
    args, task = make_args("dqn", "CartPole-v1", tmp_path, total_steps=15_000, eval_every=5_000, eval_episodes=5,
                           learning_starts=1_000, buffer_size=20_000, epsilon_steps=8_000, target_update=1_000,
                           batch_size=64, learning_rate=5e-4, log_every=5_000)
    summary = dqn.train(args, task)
    evals = [float(r["return_mean"]) for r in read_csv(Path(summary["run_dir"]) / "evals.csv")]
    assert evals[0] < 50 and evals[-1] >= 150, evals


# ---- CLI smoke on every registered discrete task ----------------------------------------------

def _short_episodes(task, limit=200):
    """The task with episodes cut at ``limit`` steps, so that the evaluation of an untrained greedy
    policy (which may never press FIRE) takes seconds, not a 27,000-step Atari episode."""
    build = task.build
    return dataclasses.replace(task, build=lambda train: gym.wrappers.TimeLimit(build(train), limit))


DISCRETE = [n for n in registry.task_names() if "h-dqn" in registry.get_task(n).algos]
WANTED = ("Pong-RAM", "Sokoban-10x10", "MiniGrid-DoorKey-8x8", "CoinRun", "LunarLander-v2")


@pytest.mark.parametrize("name", DISCRETE + [w for w in WANTED if w not in DISCRETE])
def test_cli_smoke(name, tmp_path, monkeypatch):
    if name not in DISCRETE:
        pytest.skip(f"{name} is not registered yet")
    real_get = registry.get_task
    monkeypatch.setattr(registry, "get_task", lambda n: _short_episodes(real_get(n)))
    argv = ["--algo", "h-dqn", "--env", name, "--total-steps", "64", "--eval-every", "64", "--eval-episodes", "1",
            "--learning-starts", "32", "--batch-size", "8", "--buffer-size", "1000", "--quiet", "--out", str(tmp_path)]
    assert run_py.main(argv) == 0
    folder = next(tmp_path.glob("*/h-dqn/seed0"))
    for f in ("config.json", "evals.csv", "train.csv", "summary.json"):
        assert (folder / f).is_file(), f
    evals = read_csv(folder / "evals.csv")
    assert [int(r["step"]) for r in evals] == [0, 64]


def test_dqn_on_continuous_task_exits_2(capsys):
    with pytest.raises(SystemExit) as exc:
        run_py.main(["--algo", "dqn", "--env", "Pendulum-v1", "--total-steps", "10", "--quiet"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "discrete" in err and "Pendulum-v1" in err
