"""SAC / H-SAC (algorithms/sac.py): the pieces of the update, the SIR draw, the contracts of run.py.

Budgets are tiny; the one learning check (Pendulum-v1) is the slowest test.
"""
from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
import torch
from gymnasium import spaces

import run
from algorithms import sac
from conftest import CORRIDOR_LENGTH, TAKEN, TIME_COLUMNS, binomial_ok, corridor_args, corridor_shaped_reward
from hp_hr.hooks import PriorHook
from hp_hr.schedules import beta_schedule
from predicates.registry import all_tasks

TINY = ["--total-steps", "400", "--learning-starts", "150", "--batch-size", "32", "--eval-every", "200",
        "--eval-episodes", "1", "--no-early-stop", "--quiet", "--log-every", "100"]


def _evals(run_dir) -> list[list[str]]:
    """evals.csv without the time columns (wall_s, eval_s)."""
    with open(f"{run_dir}/evals.csv") as fh:
        rows = list(csv.reader(fh))
    keep = [i for i, col in enumerate(rows[0]) if col not in TIME_COLUMNS]
    return [[r[i] for i in keep] for r in rows]


def _train(root, algo: str, *extra: str, sub: str) -> str:
    """One tiny Pendulum-v1 run through run.py; returns its run folder."""
    argv = ["--algo", algo, "--env", "Pendulum-v1", "--out", str(root / sub), *TINY, *extra]
    assert run.main(argv) == 0
    return str(root / sub / "Pendulum-v1" / algo / "seed0")


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory) -> dict[str, str]:
    """Four tiny runs shared by the whole-run tests: sac twice, h-sac with the hooks off, h-sac."""
    root = tmp_path_factory.mktemp("sac_runs")
    return {"sac": _train(root, "sac", sub="sac"), "sac_again": _train(root, "sac", sub="sac2"),
            "hsac_off": _train(root, "h-sac", "--beta0", "0", "--lam", "0", sub="off"),
            "hsac": _train(root, "h-sac", sub="on")}            # beta0 = 0.6, lam = 0.5 (defaults)


# ---------------------------------------------------------------------------------------------
# the tanh-squashed Gaussian
# ---------------------------------------------------------------------------------------------

def test_squashed_log_prob_matches_torch_transformed_distribution():
    """Our change-of-variables formula equals torch's own TransformedDistribution (independent code),
    on an asymmetric action box [-1, 3] x [-2, 2], including actions close to the bounds."""
    torch.manual_seed(0)
    f64 = torch.float64                      # float64 so that torch's atanh(a) recovers u accurately
    mean = torch.tensor([[0.3, -1.0]], dtype=f64).expand(4000, 2)
    log_std = torch.tensor([[-0.5, 0.7]], dtype=f64).expand(4000, 2)
    low, high = torch.tensor([-1.0, -2.0], dtype=f64), torch.tensor([3.0, 2.0], dtype=f64)
    scale, bias = (high - low) / 2, (high + low) / 2
    u = mean + log_std.exp() * torch.randn(4000, 2, dtype=f64)
    a = torch.tanh(u) * scale + bias
    ours = sac.squashed_gaussian_log_prob(u, mean, log_std, scale)
    dist = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(mean, log_std.exp()),
        [torch.distributions.TanhTransform(cache_size=1), torch.distributions.AffineTransform(bias, scale)])
    ref = dist.log_prob(a).sum(-1)
    ok = torch.isfinite(ref)                 # where |tanh(u)| rounds to 1 torch's inverse overflows
    assert ok.float().mean() > 0.99
    torch.testing.assert_close(ours[ok], ref[ok], atol=1e-6, rtol=1e-6)


def test_squashed_density_integrates_to_one_and_matches_histogram():
    """In 1-D on [-2, 2]: exp(log pi) integrates to 1 over the box, and Monte-Carlo samples of the
    actor's sampler fall into bins with the probabilities the density predicts (tolerance 0.01)."""
    scale = torch.tensor([2.0])
    mean, log_std = torch.tensor([0.4]), torch.tensor([0.2])
    grid_a = torch.linspace(-2 + 1e-5, 2 - 1e-5, 200_001, dtype=torch.float64)
    u = torch.atanh(grid_a / 2.0)
    dens = sac.squashed_gaussian_log_prob(u[:, None], mean.double(), log_std.double(), scale.double()).exp()
    assert torch.trapezoid(dens, grid_a).item() == pytest.approx(1.0, abs=2e-3)

    torch.manual_seed(1)
    draws = torch.tanh(mean + log_std.exp() * torch.randn(200_000)) * 2.0
    edges = torch.linspace(-2, 2, 9, dtype=torch.float64)
    emp = torch.histc(draws.double(), bins=8, min=-2, max=2) / len(draws)
    pred = torch.stack([torch.trapezoid(dens[(grid_a >= lo) & (grid_a < hi)], grid_a[(grid_a >= lo) & (grid_a < hi)])
                        for lo, hi in zip(edges[:-1], edges[1:])])
    assert (emp - pred).abs().max().item() < 0.01


def test_actor_sample_shapes_bounds_and_mean_action():
    obs_space = spaces.Box(-1, 1, (3,), np.float32)
    act_space = spaces.Box(np.array([-2.0, 0.0], np.float32), np.array([2.0, 1.0], np.float32))
    torch.manual_seed(0)
    actor = sac.Actor(obs_space, act_space, "mlp")
    obs = torch.randn(5, 3)
    a, logp = actor.sample(obs, 7)
    assert a.shape == (5, 7, 2) and logp.shape == (5, 7)
    assert (a[..., 0].abs() <= 2).all() and (a[..., 1] >= 0).all() and (a[..., 1] <= 1).all()
    mean, _ = actor(obs)
    torch.testing.assert_close(actor.mean_action(obs), torch.tanh(mean) * actor.scale + actor.bias)


# ---------------------------------------------------------------------------------------------
# the soft TD target: termination cuts the bootstrap, truncation does not
# ---------------------------------------------------------------------------------------------

def test_soft_td_target_on_a_hand_built_batch():
    # rows: ongoing, terminated, truncated by the time limit (s' = real final obs, terminated = 0)
    reward = torch.tensor([1.0, -1.0, 0.5])
    terminated = torch.tensor([0.0, 1.0, 0.0])
    q1, q2 = torch.tensor([10.0, 10.0, 4.0]), torch.tensor([12.0, 8.0, 3.0])
    logp = torch.tensor([-1.0, 2.0, 0.5])
    y = sac.soft_td_target(reward, terminated, q1, q2, logp, ent_coef=0.2, gamma=0.9)
    expect = torch.tensor([1.0 + 0.9 * (10.0 + 0.2),      # min(10, 12) - 0.2 * (-1)
                           -1.0,                          # terminated: no bootstrap at all
                           0.5 + 0.9 * (3.0 - 0.2 * 0.5)])  # truncated: bootstraps from the final obs
    torch.testing.assert_close(y, expect)


# ---------------------------------------------------------------------------------------------
# H-SAC's SIR draw from pi' ∝ pi * exp(beta * HP)
# ---------------------------------------------------------------------------------------------

def test_candidate_advantage_is_centred_and_carries_no_risk_term_of_its_own():
    q1 = torch.tensor([[1.0, 2.0, 3.0]])
    q2 = torch.tensor([[1.0, 4.0, 3.0]])                       # the critics disagree at candidate 1
    adv = sac.candidate_advantage(q1, q2)
    qm = torch.tensor([[1.0, 3.0, 3.0]])
    torch.testing.assert_close(adv, qm - qm.mean())           # Q_bar - mean over candidates, nothing else
    torch.testing.assert_close(adv.sum(), torch.tensor(0.0))


def test_sac_danda_subtracts_the_td_variance_once(monkeypatch):
    """Sec. III-A writes one risk term, - kappa Var[delta]: the raw danda that reaches the prior is
    A_hat - kappa Var[delta] with A_hat the critics' centred value and nothing else."""
    from hp_hr.memory import SlotStats
    from hp_hr.subscores import raw_subscores
    q1 = torch.tensor([[1.0, 2.0, 3.0]])
    q2 = torch.tensor([[1.0, 4.0, 3.0]])
    var = np.array([[0.0, 2.0, 1.0]])
    z = np.zeros((1, 3))
    stats = SlotStats(count=z, delta_mean=z, delta_var=var, progress=z, violation=z, next_qvar=z)
    raw = raw_subscores(stats, sac.candidate_advantage(q1, q2).numpy(), eta=1.0, kappa=0.5)
    np.testing.assert_allclose(raw[0, :, 3], np.array([1.0, 3.0, 3.0]) - 7.0 / 3.0 - 0.5 * var[0], rtol=1e-6)


# ---------------------------------------------------------------------------------------------
# the method's lines, through the real loop (the Corridor probe task of conftest.py)
# ---------------------------------------------------------------------------------------------

def test_h_sac_takes_the_sir_pick_among_its_candidates(tmp_path, monkeypatch):
    """l.4-6: the taken action is one of the K candidates, picked with probability softmax(beta_t HP).
    The prior is forced through the hook: HP = +1 for candidates with a > 0, -1 otherwise, so the
    chance of a positive action is the softmax mass of the positive candidates at that step's beta_t."""
    seen = []

    def forced_scores(self, obs, advantage, info=None, phi_s=None, candidates=None, update=True, numpy=False):
        hp = np.where(candidates[..., 0] > 0, 1.0, -1.0)                       # [B, K]
        seen.append((candidates.copy(), hp))
        h_hat = np.repeat(hp[..., None], 4, -1)
        return torch.as_tensor(hp, dtype=torch.float32), torch.as_tensor(h_hat, dtype=torch.float32)

    monkeypatch.setattr(PriorHook, "scores", forced_scores)
    # batch larger than the budget: no update, the actor is the same at every decision
    args, task = corridor_args(sac, "h-sac", tmp_path, continuous=True, total_steps=1200, num_envs=2,
                               learning_starts=0, batch_size=5000, beta0=1.0, lam=0.0, num_candidates=8)
    sac.train(args, task)
    taken = np.array([float(a[0]) for _, a in TAKEN])
    assert len(taken) == 1200 and len(seen) == 600 - 1          # the last decision has beta_t = 0: plain SAC
    expected = var = 0.0
    for i, (cand, hp) in enumerate(seen):
        beta = beta_schedule(1.0, (i + 1) * 2, 1200)
        q = np.exp(beta * hp)
        q /= q.sum(-1, keepdims=True)
        p_pos = (q * (cand[..., 0] > 0)).sum(-1)                                 # [B]
        expected += p_pos.sum()
        var += (p_pos * (1 - p_pos)).sum()
        for b in range(2):                                      # the env got one of this state's candidates
            assert np.isclose(cand[b, :, 0], taken[2 * i + b], atol=1e-6).any()
    assert binomial_ok((taken[:-2] > 0).sum(), expected, var)


def test_the_replay_holds_the_shaped_reward(tmp_path, monkeypatch):
    """l.8-9: the replay receives r' with Phi(s') = 0 at termination and the real final Phi at truncation."""
    calls, real = [], sac.ReplayBuffer.add

    def add_spy(self, obs, actions, rewards, terminated, truncated, real_next, **extras):
        calls.append({"reward": np.array(rewards, copy=True), "terminated": np.array(terminated, copy=True)})
        return real(self, obs, actions, rewards, terminated, truncated, real_next, **extras)

    monkeypatch.setattr(sac.ReplayBuffer, "add", add_spy)
    args, task = corridor_args(sac, "h-sac", tmp_path, continuous=True, total_steps=40, learning_starts=10,
                               batch_size=8, lam=0.7, gamma=0.9)
    sac.train(args, task)
    t = np.arange(40)
    k = t % CORRIDOR_LENGTH + 1
    term = (k == CORRIDOR_LENGTH) & ((t // CORRIDOR_LENGTH) % 2 == 0)
    expected = [corridor_shaped_reward(int(kk), bool(tt), 0.9, 0.7) for kk, tt in zip(k, term)]
    np.testing.assert_allclose([float(c["reward"][0]) for c in calls], expected, rtol=0, atol=1e-6)
    np.testing.assert_array_equal([bool(c["terminated"][0]) for c in calls], term)


def test_the_temperature_moves_towards_the_target_entropy(tmp_path):
    """l.14: minimising -log(ent_coef) (log pi + target), target = -action_dim, one Adam step moves
    log ent_coef by lr against the sign of (entropy - target): the first logged temperature (the
    ``alpha`` column) is exp(-+ lr)."""
    args, task = corridor_args(sac, "sac", tmp_path, continuous=True, total_steps=80, learning_starts=40,
                               batch_size=16, log_every=1)
    d = sac.train(args, task)["run_dir"]
    rows = [r for r in _rows(d) if r.get("alpha", "") != ""]
    first = rows[0]
    sign = np.sign(float(first["entropy"]) - (-1.0))
    assert sign != 0
    assert float(first["alpha"]) == pytest.approx(math.exp(-3e-4 * sign), rel=1e-6)
    # and it keeps moving that way while the entropy stays on the same side of the target
    alphas = [float(r["alpha"]) for r in rows[:10]]
    assert all((b - a) * -sign > 0 for a, b in zip(alphas, alphas[1:]))


def test_logged_beta_follows_the_schedule_to_zero(tmp_path):
    args, task = corridor_args(sac, "h-sac", tmp_path, continuous=True, total_steps=300, learning_starts=50,
                               batch_size=16, log_every=50, num_candidates=4)
    d = sac.train(args, task)["run_dir"]
    rows = [r for r in _rows(d) if r.get("beta_t", "") != ""]
    assert [int(r["step"]) for r in rows] == list(range(50, 301, 50))
    for r in rows:
        assert float(r["beta_t"]) == pytest.approx(beta_schedule(0.6, int(r["step"]), 300), abs=1e-12)
    assert float(rows[-1]["beta_t"]) == 0.0


def _rows(run_dir) -> list[dict]:
    with open(f"{run_dir}/train.csv") as fh:
        return list(csv.DictReader(fh))


# ---------------------------------------------------------------------------------------------
# whole runs: equivalence, determinism, CLI contracts, learning
# ---------------------------------------------------------------------------------------------

def test_hsac_with_hooks_off_reproduces_sac_and_runs_are_deterministic(tiny_runs):
    base, again, off = tiny_runs["sac"], tiny_runs["sac_again"], tiny_runs["hsac_off"]
    assert _evals(base) == _evals(again)
    assert _evals(base) == _evals(off)
    assert len(_evals(base)) == 4              # header + evaluations at 0, 200, 400
    drop_sps = lambda line: line.split(",")[:3] + line.split(",")[4:]
    with open(f"{base}/train.csv") as a, open(f"{off}/train.csv") as b:
        assert [drop_sps(r) for r in a.read().splitlines()] == [drop_sps(r) for r in b.read().splitlines()]


def test_hsac_prior_on_changes_behaviour_and_logs_sir(tiny_runs):
    hsac = tiny_runs["hsac"]
    assert _evals(tiny_runs["sac"]) != _evals(hsac)
    with open(f"{hsac}/train.csv") as fh:
        rows = [r for r in csv.DictReader(fh) if r["sir_kl"] not in ("", "nan")]
    # KL(softmax(beta HP) || uniform over K) lies in [0, log K]
    assert rows and all(0.0 <= float(r["sir_kl"]) <= math.log(16) + 1e-9 for r in rows)
    assert all(float(r["beta_t"]) == pytest.approx(0.6) for r in rows if int(r["step"]) <= 0.65 * 400)
    cfg = json.load(open(f"{hsac}/config.json"))["args"]
    assert cfg["beta0"] == 0.6 and cfg["lam"] == 0.5 and cfg["num_candidates"] == 16


def test_sac_on_a_discrete_task_exits_2_with_a_clear_message(capsys):
    with pytest.raises(SystemExit) as exc:
        run.main(["--algo", "sac", "--env", "CartPole-v1", "--quiet"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--algo sac" in err and "continuous" in err and "discrete" in err


def test_bad_argument_exits_2(capsys):
    with pytest.raises(SystemExit) as exc:
        run.main(["--algo", "h-sac", "--env", "Pendulum-v1", "--num-candidates", "0", "--quiet"])
    assert exc.value.code == 2
    assert "--num-candidates" in capsys.readouterr().err


CONTINUOUS = ["Pendulum-v1", "BipedalWalker-v3", "LunarLanderContinuous-v2"]


@pytest.mark.parametrize("algo", ["sac", "h-sac"])
@pytest.mark.parametrize("env", sorted(set(CONTINUOUS) | {n for n, t in all_tasks().items() if "sac" in t.algos}))
def test_cli_smoke_on_every_continuous_task(tmp_path, env, algo):
    if env not in all_tasks():
        pytest.skip(f"{env} is not registered yet (predicates/box2d.py)")
    argv = ["--algo", algo, "--env", env, "--out", str(tmp_path), "--total-steps", "300",
            "--learning-starts", "100", "--batch-size", "32", "--eval-every", "150", "--eval-episodes", "1",
            "--no-early-stop", "--quiet"]
    assert run.main(argv) == 0
    folder = tmp_path / env.replace("/", "_") / algo / "seed0"
    for name in ("config.json", "evals.csv", "train.csv", "summary.json"):
        assert (folder / name).is_file(), name
    summary = json.load(open(folder / "summary.json"))
    assert summary["status"] == "finished" and summary["budget_used"] == 300
    assert int(_evals(folder)[-1][0]) == 300                        # the last evaluation is at the budget


def test_sac_learns_pendulum(tmp_path):
    """A random policy scores about -1200 to -1500 on Pendulum-v1.  SAC with 1,000 warm-start steps,
    batch 64 and 4,000 updates reaches about -125 (seed 0; seed 1: -309); we require > -600."""
    argv = ["--algo", "sac", "--env", "Pendulum-v1", "--out", str(tmp_path), "--total-steps", "5000",
            "--learning-starts", "1000", "--batch-size", "64", "--eval-every", "2500", "--eval-episodes", "5",
            "--no-early-stop", "--quiet"]
    assert run.main(argv) == 0
    rows = _evals(tmp_path / "Pendulum-v1" / "sac" / "seed0")
    first, final = float(rows[1][1]), float(rows[-1][1])
    assert first < -1000 and final > -600, rows
