"""PPO / H-PPO / PBRS-PPO (algorithms/ppo.py): the loss by hand, the biased sampling, danda's soft
advantage, the beta = lambda = 0 equivalence, determinism, the KL log, shaping, learning, CLI smoke."""
import csv
from pathlib import Path

import numpy as np
import pytest
import torch

import run as entry
from algorithms import ppo
from hp_hr.prior import HeuristicPrior, kl_biased_vs_base
from hp_hr.runlog import run_dir
from predicates.registry import all_tasks, get_task

TINY = ["--num-envs", "2", "--steps-per-update", "32", "--minibatch-size", "16", "--update-epochs", "2"]


def train_cli(tmp_path, algo, env, *extra, seed=0):
    argv = ["--algo", algo, "--env", env, "--seed", str(seed), "--out", str(tmp_path), "--quiet", *extra]
    assert entry.main(argv) == 0
    return run_dir(tmp_path, env, algo, seed)


def read_csv(path: Path, drop=()):
    with open(path) as fh:
        rows = list(csv.DictReader(fh))
    return [{k: v for k, v in r.items() if k not in drop} for r in rows]


def metric(rows, key):
    return [float(r[key]) for r in rows if r.get(key, "") != ""]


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
    a_hat = ppo.soft_advantage(logits)
    p = torch.softmax(logits, -1)
    h = -(p * p.log()).sum(-1, keepdim=True)
    assert torch.allclose(a_hat, p.log() + h, atol=1e-6)
    assert torch.allclose((p * a_hat).sum(-1), torch.zeros(2), atol=1e-6)   # E_pi[A_hat] = 0
    assert torch.allclose(a_hat[1], torch.zeros(3), atol=1e-6)               # uniform policy: no preference
    assert a_hat[0, 0] > a_hat[0, 1] > a_hat[0, 2]


def test_sampling_distribution_is_softmax_of_biased_logits():
    """The Alg. 2 l.4 line of the file -- Categorical(logits=bias_logits(logits, HP, beta)) -- draws
    from softmax(logits + beta * HP), and its KL to pi_theta is the one logged."""
    logits = torch.tensor([[0.5, 0.0, -0.5, 1.0]])
    hp = torch.tensor([[1.0, -1.0, 0.5, -0.5]])
    beta = 0.6
    biased = HeuristicPrior().bias_logits(logits, hp, beta)
    torch.manual_seed(0)
    draws = torch.distributions.Categorical(logits=biased.expand(200_000, 4)).sample()
    freq = torch.bincount(draws, minlength=4).float() / 200_000
    target = torch.softmax(logits + beta * hp, -1)[0]
    assert torch.allclose(freq, target, atol=4e-3)
    assert not torch.allclose(freq, torch.softmax(logits, -1)[0], atol=4e-3)
    kl = (target * (target.log() - torch.log_softmax(logits, -1)[0])).sum()
    assert kl_biased_vs_base(logits, biased).item() == pytest.approx(kl.item(), abs=1e-6)
    assert HeuristicPrior().bias_logits(logits, hp, 0.0) is logits          # beta = 0: untouched


# ---- equivalences, determinism, logs ------------------------------------------------------------

RUN = [*TINY, "--total-steps", "256", "--eval-every", "64", "--eval-episodes", "2", "--no-early-stop"]


def test_h_ppo_with_hooks_off_reproduces_ppo(tmp_path):
    base = train_cli(tmp_path, "ppo", "CartPole-v1", *RUN)
    h = train_cli(tmp_path, "h-ppo", "CartPole-v1", *RUN, "--beta0", "0", "--lam", "0")
    assert read_csv(base / "evals.csv", ("wall_s",)) == read_csv(h / "evals.csv", ("wall_s",))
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
    assert rows and all(float(r["kl_biased_vs_base"]) > 0 for r in rows if float(r["beta"]) > 0)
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
    """h-ppo (the superset of ppo's and pbrs-ppo's code paths) for a few updates on every task;
    ppo and pbrs-ppo themselves on one vector task and one image task."""
    from hp_hr.runlog import Run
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
