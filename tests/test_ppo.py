"""PPO / H-PPO / PBRS-PPO (algorithms/ppo.py): the loss by hand, the biased sampling, danda's soft
advantage, the beta = lambda = 0 equivalence, determinism, the KL log, shaping, learning, CLI smoke."""
from pathlib import Path

import numpy as np
import pytest
import torch

import run as entry
from algorithms import ppo
from conftest import (CORRIDOR_LENGTH, N_ACTIONS, TAKEN, TIME_COLUMNS, binomial_ok, corridor_args,
                      corridor_shaped_reward, metric, p_last, read_csv, short_evaluate, spy_on, train_cli)
from hp_hr.schedules import beta_schedule
from hp_hr.subscores import soft_advantage
from predicates.registry import all_tasks, get_task

TINY = ["--num-envs", "2", "--steps-per-update", "32", "--minibatch-size", "16", "--update-epochs", "2"]


# ---- the loss and its pieces, by hand ------------------------------------------------------------

def test_policy_and_value_loss_match_hand_computation():
    old_logp = torch.log(torch.tensor([0.5, 0.5, 0.25]))
    new_logp = torch.log(torch.tensor([0.75, 0.25, 0.25]))     # ratios 1.5, 0.5, 1.0
    adv = torch.tensor([1.0, 1.0, -2.0])
    loss, info = ppo.policy_loss(new_logp, old_logp, adv, clip=0.2, norm_adv=False)
    # per sample: min(rho A, clip(rho) A) = min(1.5, 1.2) = 1.2; min(.5, .8) = .5; min(-2, -2) = -2
    assert loss.item() == pytest.approx(-(1.2 + 0.5 - 2.0) / 3, abs=1e-6)
    assert info["clip_frac"] == pytest.approx(2 / 3)
    kl = np.mean([(1.5 - 1) - np.log(1.5), (0.5 - 1) - np.log(0.5), 0.0])
    assert info["approx_kl"] == pytest.approx(kl, abs=1e-6)
    # normalised advantages: (A - mean) / std (unbiased std)
    loss_n, _ = ppo.policy_loss(new_logp, old_logp, adv, clip=0.2, norm_adv=True)
    a = (adv - adv.mean()) / adv.std()
    rho = torch.tensor([1.5, 0.5, 1.0])
    expect = -torch.min(rho * a, torch.clamp(rho, 0.8, 1.2) * a).mean()
    assert loss_n.item() == pytest.approx(expect.item(), abs=1e-5)

    new_v, old_v, ret = torch.tensor([1.0, 3.0]), torch.tensor([0.5, 2.0]), torch.tensor([2.0, 2.0])
    # sample 1: unclipped (1-2)^2 = 1, clipped V = .5+.2 = .7 -> (.7-2)^2 = 1.69; max 1.69
    # sample 2: unclipped (3-2)^2 = 1, clipped V = 2.2 -> .04; max 1
    assert ppo.value_loss(new_v, old_v, ret, 0.2).item() == pytest.approx((1.69 + 1.0) / 2, abs=1e-6)
    assert ppo.value_loss(new_v, old_v, ret, 0.2, clipped=False).item() == pytest.approx(1.0, abs=1e-6)


def test_soft_advantage_is_log_pi_plus_entropy_and_centred():
    logits = torch.tensor([[1.0, 0.0, -1.0], [2.0, 2.0, 2.0]])
    a_hat = soft_advantage(logits)
    p = torch.softmax(logits, -1)
    h = -(p * p.log()).sum(-1, keepdim=True)
    assert torch.allclose(a_hat, p.log() + h, atol=1e-6)
    assert torch.allclose((p * a_hat).sum(-1), torch.zeros(2), atol=1e-6)   # E_pi[A_hat] = 0
    assert torch.allclose(a_hat[1], torch.zeros(3), atol=1e-6)               # uniform policy: no preference
    assert a_hat[0, 0] > a_hat[0, 1] > a_hat[0, 2]


# ---- the method's lines, through the real loop (the Corridor probe task of conftest.py) ------------

class RecordingAgent(ppo.ActorCritic):
    made: list = []

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        RecordingAgent.made.append(self)


def test_h_ppo_acts_from_pi_prime_and_keeps_pi_theta_log_probs(tmp_path, monkeypatch):
    """Alg. 2 l.4: the *taken* actions follow pi' ∝ pi_theta exp(beta_t HP) in the formula's
    proportion at every step's beta_t; the stored old log-probability is pi_theta's (the loss is
    unchanged), so the first minibatch's ratio is exactly 1."""
    losses = spy_on(monkeypatch, ppo, "policy_loss")
    args, task = corridor_args(ppo, "h-ppo", tmp_path, total_steps=2048, num_envs=8, steps_per_update=2048,
                               beta0=1.0, lam=0.0, weights="0,1,0,0")
    ppo.train(args, task)                            # one rollout: every decision comes from the initial net
    acts = np.array([int(a) for _, a in TAKEN])
    assert len(acts) == 2048
    steps = (np.arange(2048) // 8 + 1) * 8           # the agent step each decision brings the run to
    p = np.array([p_last(beta_schedule(1.0, s, 2048)) for s in steps])
    assert binomial_ok((acts == N_ACTIONS - 1).sum(), p.sum(), (p * (1 - p)).sum())
    new_logp, old_logp = losses[0][0][0], losses[0][0][1]
    torch.testing.assert_close(new_logp, old_logp)   # old log pi is pi_theta's, not pi''s
    torch.testing.assert_close(old_logp, torch.full_like(old_logp, -np.log(N_ACTIONS)))


def test_h_ppo_with_beta_zero_acts_from_pi_theta(tmp_path):
    args, task = corridor_args(ppo, "h-ppo", tmp_path, total_steps=2048, num_envs=8, steps_per_update=2048,
                               beta0=0.0, lam=0.0, weights="0,1,0,0")
    ppo.train(args, task)
    acts = np.array([int(a) for _, a in TAKEN])
    assert binomial_ok((acts == N_ACTIONS - 1).sum(), 2048 / 3, 2048 * 2 / 9)


@pytest.mark.parametrize("algo", ["pbrs-ppo", "h-ppo"])
def test_the_shaped_reward_reaches_gae(algo, tmp_path, monkeypatch):
    """Alg. 2 l.6-7: GAE receives r' = r + lambda dPhi, dPhi = gamma Phi(s') - Phi(s) with Phi(s') = 0 after a
    termination and the real final observation's Phi after a truncation; at a truncation it
    bootstraps V(real final observation), which on the Corridor differs from V(next first obs)."""
    RecordingAgent.made.clear()
    monkeypatch.setattr(ppo, "ActorCritic", RecordingAgent)
    calls, real = [], ppo.gae

    def spy(*a, **kw):                               # V(final obs) as the critic was at this GAE
        with torch.no_grad():
            calls.append((a, float(RecordingAgent.made[0].value(torch.ones(1, 4)))))
        return real(*a, **kw)

    monkeypatch.setattr(ppo, "gae", spy)
    args, task = corridor_args(ppo, algo, tmp_path, total_steps=64, num_envs=2, steps_per_update=64,
                               lam=0.7, gamma=0.9)
    ppo.train(args, task)
    (rewards, values, next_values, terminated, truncated, *_), v_final = calls[0]
    T = rewards.shape[0]
    k = np.arange(T) % CORRIDOR_LENGTH + 1
    term = (k == CORRIDOR_LENGTH) & ((np.arange(T) // CORRIDOR_LENGTH) % 2 == 0)
    trunc = (k == CORRIDOR_LENGTH) & ~term
    expected = [corridor_shaped_reward(int(kk), bool(tt), 0.9, 0.7) for kk, tt in zip(k, term)]
    np.testing.assert_allclose(rewards.numpy(), np.repeat(np.array(expected)[:, None], 2, 1), rtol=0, atol=1e-6)
    np.testing.assert_array_equal(terminated.numpy(), np.repeat(term[:, None], 2, 1))
    np.testing.assert_array_equal(truncated.numpy(), np.repeat(trunc[:, None], 2, 1))
    assert abs(v_final) > 1e-6
    np.testing.assert_allclose(next_values.numpy()[trunc], v_final, rtol=1e-6)
    np.testing.assert_allclose(next_values.numpy()[~term & ~trunc][:-2], 0.0, atol=1e-7)   # V(zeros) = 0


def test_logged_beta_and_learning_rate_follow_their_schedules_to_zero(tmp_path):
    """beta_t of each update is beta_schedule at its last step over the steps the run takes (whole
    updates), so it is exactly 0 at the last update; the learning rate anneals lr0 (1 - (u - 1) / U)."""
    args, task = corridor_args(ppo, "h-ppo", tmp_path, total_steps=5 * 64 + 30, num_envs=4, steps_per_update=64,
                               minibatch_size=32, update_epochs=1)
    d = Path(ppo.train(args, task)["run_dir"])
    rows = [r for r in read_csv(d / "train.csv") if r.get("beta", "") != ""]
    assert [int(r["step"]) for r in rows] == [64 * u for u in range(1, 6)]
    for u, r in enumerate(rows, start=1):
        assert float(r["beta"]) == pytest.approx(beta_schedule(0.6, 64 * u, 5 * 64), abs=1e-12)
        assert float(r["learning_rate"]) == pytest.approx(3e-4 * (1 - (u - 1) / 5), rel=1e-9)
    assert float(rows[-1]["beta"]) == 0.0
    assert float(read_csv(d / "evals.csv")[-1]["beta"]) == 0.0


# ---- equivalences, determinism, logs ------------------------------------------------------------

RUN = [*TINY, "--total-steps", "256", "--eval-every", "64", "--eval-episodes", "2", "--no-early-stop"]


def test_h_ppo_with_hooks_off_reproduces_ppo(tmp_path):
    base = train_cli(tmp_path, "ppo", "CartPole-v1", *RUN)
    h = train_cli(tmp_path, "h-ppo", "CartPole-v1", *RUN, "--beta0", "0", "--lam", "0")
    assert read_csv(base / "evals.csv", TIME_COLUMNS) == read_csv(h / "evals.csv", TIME_COLUMNS)
    assert read_csv(base / "train.csv", ("sps",)) == read_csv(h / "train.csv", ("sps",))


def test_same_seed_same_run_and_other_seed_differs(tmp_path):
    a = read_csv(train_cli(tmp_path / "a", "h-ppo", "CartPole-v1", *RUN) / "train.csv", ("sps",))
    b = read_csv(train_cli(tmp_path / "b", "h-ppo", "CartPole-v1", *RUN) / "train.csv", ("sps",))
    c = read_csv(train_cli(tmp_path / "c", "h-ppo", "CartPole-v1", *RUN, seed=1) / "train.csv", ("sps",))
    assert a == b
    assert a != c


def test_kl_is_logged_positive_for_h_ppo_and_zero_for_ppo(tmp_path):
    h = read_csv(train_cli(tmp_path, "h-ppo", "CartPole-v1", *RUN) / "train.csv")
    rows = [r for r in h if r["kl_biased_vs_base"] != ""]
    # the first rollout meets an empty memory (CartPole has no lookahead): every action scores alike there
    assert rows and all(float(r["kl_biased_vs_base"]) > 0 for r in rows[1:] if float(r["beta"]) > 0)
    assert all(r["approx_kl"] != "" and r["clip_frac"] != "" for r in rows)
    base = read_csv(train_cli(tmp_path, "ppo", "CartPole-v1", *RUN) / "train.csv")
    assert set(metric(base, "kl_biased_vs_base")) == {0.0}


def test_pbrs_ppo_shapes_rewards_without_a_prior(tmp_path, monkeypatch):
    seen = []
    real = ppo.shaped_reward

    def spy(reward, phi_s, phi_next, gamma, lam):
        out = real(reward, phi_s, phi_next, gamma, lam)
        seen.append((np.asarray(reward, dtype=np.float64), out, lam))
        return out

    monkeypatch.setattr(ppo, "shaped_reward", spy)
    d = train_cli(tmp_path, "pbrs-ppo", "CartPole-v1", *RUN)
    assert seen and all(lam == 0.5 for _, _, lam in seen)
    assert any(not np.allclose(r, s) for r, s, _ in seen)            # CartPole's predicates shape something
    rows = read_csv(d / "train.csv")
    assert set(metric(rows, "beta")) == {0.0} and set(metric(rows, "kl_biased_vs_base")) == {0.0}
    assert set(metric(read_csv(d / "evals.csv"), "beta")) == {0.0}


def test_continuous_h_ppo_resamples_candidates(tmp_path):
    d = train_cli(tmp_path, "h-ppo", "Pendulum-v1", *TINY, "--total-steps", "128", "--eval-every", "64",
                  "--eval-episodes", "1", "--no-early-stop", "--hp-candidates", "4")
    rows = [r for r in read_csv(d / "train.csv") if r["kl_biased_vs_base"] != ""]
    assert any(float(r["kl_biased_vs_base"]) > 0 for r in rows if float(r["beta"]) > 0)


def test_bad_input_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as exc:
        entry.main(["--algo", "ppo", "--env", "CartPole-v1", "--total-steps", "100", "--quiet"])
    assert exc.value.code == 2
    assert "--total-steps" in capsys.readouterr().err


# ---- learning -----------------------------------------------------------------------------------

def test_ppo_learns_cartpole(tmp_path):
    """Paper hyperparameters; random play scores ~20.  ~10 s on one CPU core."""
    d = train_cli(tmp_path, "ppo", "CartPole-v1", "--total-steps", "16384", "--eval-every", "4096",
                  "--no-early-stop")
    returns = metric(read_csv(d / "evals.csv"), "return_mean")
    assert returns[0] < 60
    assert np.mean(returns[-3:]) > 250, returns


# ---- CLI smoke on every task ----------------------------------------------------------------------

@pytest.mark.parametrize("task_name", list(all_tasks()))
def test_cli_smoke_every_task(task_name, tmp_path, monkeypatch):
    """h-ppo (the superset of ppo's and pbrs-ppo's code paths) for a few updates on every task;
    ppo and pbrs-ppo themselves on one vector task and one image task."""
    from runkeeper.runlog import Run
    monkeypatch.setattr(Run, "evaluate", short_evaluate)
    task = get_task(task_name)
    for algo in ("h-ppo", "ppo", "pbrs-ppo"):
        if algo not in task.algos or (algo != "h-ppo" and task_name not in ("CartPole-v1", "MiniGrid-DoorKey-5x5")):
            continue
        d = train_cli(tmp_path, algo, task_name, *TINY, "--total-steps", "64", "--eval-every", "32",
                      "--no-early-stop")
        for name in ("config.json", "evals.csv", "train.csv", "summary.json"):
            assert (d / name).exists(), name
        evals = read_csv(d / "evals.csv")
        assert [int(r["step"]) for r in evals] == [0, 32, 64]
