"""RND-PPO (algorithms/rnd_ppo.py): the bonus falls as a state is revisited, the target stays fixed,
the weight schedule (in code and in the log), determinism, learning, CLI smoke on every task."""

import numpy as np
import pytest
import torch

import run as entry
from algorithms import rnd_ppo
from conftest import (CORRIDOR_LENGTH, corridor_args, metric, read_csv, short_evaluate, spy_on, train_cli)
from hp_hr.schedules import rnd_weight_schedule
from predicates.registry import all_tasks, get_task

TINY = ["--num-envs", "2", "--steps-per-update", "32", "--minibatch-size", "16", "--update-epochs", "2"]


def test_intrinsic_reward_falls_as_a_state_is_revisited():
    torch.manual_seed(0)
    rnd = rnd_ppo.RND(obs_dim=4, embed=128)
    opt = torch.optim.Adam(rnd.predictor.parameters(), lr=1e-3)
    visited = torch.tensor([[0.5, -1.0, 0.2, 1.5]])
    novel = torch.tensor([[-2.0, 1.0, 1.5, -0.5]])
    target_before = [p.clone() for p in rnd.target.parameters()]
    first = rnd(visited).item()
    errors = []
    for _ in range(50):                               # 50 visits, each one a predictor step
        loss = rnd(visited).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        errors.append(rnd(visited).item())
    assert errors[-1] < 0.1 * first
    assert all(b <= a * 1.05 for a, b in zip(errors, errors[1:]))   # falling (up to Adam's wobble)
    assert rnd(novel).item() > 10 * errors[-1]                       # a new state still pays
    assert all(torch.equal(a, b) for a, b in zip(target_before, rnd.target.parameters()))


def test_weight_schedule():
    assert rnd_weight_schedule(0.25, 0, 1000) == 0.25
    assert rnd_weight_schedule(0.25, 750, 1000) == 0.25
    assert rnd_weight_schedule(0.25, 875, 1000) == pytest.approx(0.125)
    assert rnd_weight_schedule(0.25, 1000, 1000) == 0.0
    assert rnd_ppo.Args().int_coef == 0.25 and rnd_ppo.Args().int_anneal == 0.25


def test_run_logs_the_schedule_and_a_positive_bonus(tmp_path):
    d = train_cli(tmp_path, "rnd-ppo", "CartPole-v1", *TINY, "--total-steps", "320", "--eval-every", "160",
                  "--eval-episodes", "1", "--no-early-stop")
    rows = [r for r in read_csv(d / "train.csv") if r["int_weight"] != ""]
    steps, weights = metric(rows, "step"), metric(rows, "int_weight")
    assert weights == pytest.approx([rnd_weight_schedule(0.25, s, 320) for s in steps])
    assert weights[0] == 0.25 and weights[-1] == 0.0
    assert all(x > 0 for x in metric(rows, "intrinsic_reward"))
    again = train_cli(tmp_path / "again", "rnd-ppo", "CartPole-v1", *TINY, "--total-steps", "320",
                      "--eval-every", "160", "--eval-episodes", "1", "--no-early-stop")
    assert read_csv(d / "train.csv", ("sps",)) == read_csv(again / "train.csv", ("sps",))


# ---- the loop's lines, on the Corridor probe task of conftest.py -----------------------------------

class RecordingRND(rnd_ppo.RND):
    made: list = []

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        RecordingRND.made.append(self)


def test_intrinsic_gae_normalisation_and_combined_advantage(tmp_path, monkeypatch):
    """On the first update: the RND input is normalised by the statistics of the rollout's real next
    observations; the intrinsic reward is the prediction error over the std of the non-episodic
    discounted intrinsic return; the intrinsic GAE runs across episode ends (no terminal, no cut,
    and its next value after an episode end is V_I of the next episode's first observation, not of
    the final one); the policy loss receives A_E + c_t A_I."""
    RecordingRND.made.clear()
    monkeypatch.setattr(rnd_ppo, "RND", RecordingRND)
    gae_calls, real_gae = [], rnd_ppo.gae

    def gae_spy(*a, **kw):
        out = real_gae(*a, **kw)
        rnd = RecordingRND.made[0]
        with torch.no_grad():                         # the RND as it was at this GAE (before the update)
            nxt = torch.zeros(T, 2, 4)
            nxt[k == CORRIDOR_LENGTH] = 1.0           # the real next observation of every step
            raw = rnd(rnd.normalise(nxt.reshape(-1, 4))).reshape(T, 2)
            stats = (rnd.obs_norm.mean.copy(), rnd.obs_norm.var.copy())
        gae_calls.append(([x.clone() if isinstance(x, torch.Tensor) else x for x in a], out, raw, stats))
        return out

    monkeypatch.setattr(rnd_ppo, "gae", gae_spy)
    losses = spy_on(monkeypatch, rnd_ppo, "policy_loss")
    T = 32
    k = np.arange(T) % CORRIDOR_LENGTH + 1
    args, task = corridor_args(rnd_ppo, "rnd-ppo", tmp_path, total_steps=2 * T * 2, num_envs=2,
                               steps_per_update=2 * T, minibatch_size=16, update_epochs=1)
    rnd_ppo.train(args, task)
    (ext_args, (adv_e, _), _, _), (int_args, (adv_i, _), raw, (mean, var)) = gae_calls[0], gae_calls[1]
    # observation normalisation: the statistics of this rollout's real next observations
    frac = np.mean(k == CORRIDOR_LENGTH)
    np.testing.assert_allclose(mean, frac, atol=1e-9)
    np.testing.assert_allclose(var, frac * (1 - frac), atol=1e-9)
    # reward normalisation: raw / std of the discounted intrinsic return, never reset at episode ends
    ret, disc = np.zeros(2), []
    for t in range(T):
        ret = ret * args.int_gamma + raw[t].numpy().astype(np.float64)
        disc.append(ret)
    expected = raw.numpy() / np.sqrt(np.var(np.array(disc)) + 1e-8)
    rewards, values, next_values, terminated, truncated = int_args[:5]
    np.testing.assert_allclose(rewards.numpy(), expected, rtol=1e-5)
    # non-episodic: nothing is terminal or cut, and the next value is that of the stream's next state
    assert not terminated.any() and not truncated.any()
    torch.testing.assert_close(next_values[:-1], values[1:])
    assert ext_args[3].any() and ext_args[4].any()            # the extrinsic GAE does see both kinds of end
    # the policy loss of the first epoch gets A = A_E + c_t A_I (c_t = 0.25 here), in some order
    first_epoch = torch.cat([c[0][2] for c in losses[:2 * T // 16]])
    combined = (adv_e + 0.25 * adv_i).reshape(-1)
    torch.testing.assert_close(first_epoch.sort().values, combined.sort().values)


def test_rnd_ppo_has_no_hooks(capsys):
    with pytest.raises(SystemExit):
        entry.main(["--algo", "rnd-ppo", "--env", "CartPole-v1", "--beta0", "0.5", "--quiet"])
    assert "--beta0" in capsys.readouterr().err


def test_rnd_ppo_learns_cartpole(tmp_path):
    """~10 s; random play scores ~20."""
    d = train_cli(tmp_path, "rnd-ppo", "CartPole-v1", "--total-steps", "16384", "--eval-every", "4096",
                  "--no-early-stop")
    returns = metric(read_csv(d / "evals.csv"), "return_mean")
    assert np.mean(returns[-3:]) > 200, returns


@pytest.mark.parametrize("task_name", list(all_tasks()))
def test_cli_smoke_every_task(task_name, tmp_path, monkeypatch):
    from runkeeper.runlog import Run
    monkeypatch.setattr(Run, "evaluate", short_evaluate)
    if "rnd-ppo" not in get_task(task_name).algos:
        pytest.skip(f"rnd-ppo is not offered on {task_name}")
    d = train_cli(tmp_path, "rnd-ppo", task_name, *TINY, "--total-steps", "64", "--eval-every", "32",
                  "--no-early-stop")
    for name in ("config.json", "evals.csv", "train.csv", "summary.json"):
        assert (d / name).exists(), name
    assert [int(r["step"]) for r in read_csv(d / "evals.csv")] == [0, 32, 64]
