"""How the hashed memory reads a slot it has seen little of (hp_hr/memory.py, ``--unseen``): ``zero``
reads the table as it is; ``shrink`` pulls each statistic towards its count-weighted mean over all
absorbed transitions, ``(n x + k x_bar) / (n + k)``, and keeps the count."""
import json

import numpy as np
import pytest

import run as entry
from hp_hr import speed
from hp_hr.memory import SHRINK_K, HashedMemory
from runkeeper.runlog import run_dir

STATS = ("delta_mean", "delta_var", "progress", "violation", "next_qvar")


def batches(seed: int = 0, n_batches: int = 5, size: int = 64):
    """Batches of transitions on 6 distinct states x 2 actions, so slots repeat within and across batches."""
    rng = np.random.default_rng(seed)
    states = rng.standard_normal((6, 4))
    for _ in range(n_batches):
        s = rng.integers(0, 6, size)
        yield (states[s], rng.integers(0, 2, size), rng.standard_normal(size), rng.random(size),
               (rng.random(size) < 0.3).astype(np.float64), rng.random(size))


def filled(unseen: str, **kw) -> tuple[HashedMemory, list]:
    mem = HashedMemory(4, bits=16, size=4096, unseen=unseen)
    seen = list(batches(**kw))
    for b in seen:
        mem.update(*b)
    return mem, seen


def exact_means(mem: HashedMemory, seen: list) -> np.ndarray:
    """x_bar of each statistic by numpy over all transitions: plain means, and for the variance the
    slots' within-slot sum of squares over the number of transitions (their count-weighted variance)."""
    obs, act, d, prog, viol, qvar = (np.concatenate(c) for c in zip(*seen))
    idx = mem.slots(mem.codes(obs), mem.action_keys(act))
    ss = sum(((d[idx == i] - d[idx == i].mean()) ** 2).sum() for i in np.unique(idx))
    return np.array([d.mean(), ss / len(d), prog.mean(), viol.mean(), qvar.mean()])


def test_running_means_are_exact_after_batched_updates():
    mem, seen = filled("shrink")
    n = sum(len(b[2]) for b in seen)
    assert mem.sums[0] == n
    np.testing.assert_allclose(mem.sums[1:] / n, exact_means(mem, seen), rtol=1e-12, atol=1e-14)


def test_an_unvisited_slot_reads_the_running_means_and_its_count_stays_zero():
    mem, seen = filled("shrink")
    far = np.full((1, 4), 50.0) * np.array([1, -1, 1, -1])     # a state none of the batches visited
    q = mem.query(far, np.arange(2))
    ref = HashedMemory(4, bits=16, size=4096)
    for b in seen:
        ref.update(*b)
    assert np.all(ref.query(far, np.arange(2)).count == 0)      # it really is unvisited
    assert np.all(q.count == 0)
    x_bar = exact_means(mem, seen)
    for name, xb in zip(STATS, x_bar):
        np.testing.assert_allclose(getattr(q, name), xb, rtol=1e-12, atol=1e-14)


def test_a_visited_slot_moves_towards_the_mean_by_k_over_n_plus_k():
    shrunk, seen = filled("shrink")
    plain, _ = filled("zero")
    obs = seen[0][0][:8]
    q, z = shrunk.query(obs, np.arange(2)), plain.query(obs, np.arange(2))
    assert np.all(z.count > 0)
    np.testing.assert_array_equal(q.count, z.count)             # the count is not shrunk
    x_bar = shrunk.sums[1:] / shrunk.sums[0]
    for name, xb in zip(STATS, x_bar):
        x = getattr(z, name)
        np.testing.assert_allclose(getattr(q, name) - x, (xb - x) * SHRINK_K / (z.count + SHRINK_K),
                                   rtol=1e-10, atol=1e-13)


def test_zero_is_todays_reading_bit_for_bit():
    plain, seen = filled("zero")
    assert plain.sums is None and "sums" not in plain.state_dict()
    obs = np.concatenate([seen[0][0][:8], np.full((2, 4), 50.0)])
    q = plain.query(obs, np.arange(2))
    rows = plain.table[:, plain.slots(plain.codes(obs)[:, None], plain.action_keys(np.arange(2))[None, :])]
    np.testing.assert_array_equal(q.count, rows[0])
    np.testing.assert_array_equal(q.delta_mean, rows[1])
    np.testing.assert_array_equal(q.delta_var, rows[2] / np.maximum(rows[0], 1.0))
    for name, r in zip(("progress", "violation", "next_qvar"), (3, 4, 5)):
        np.testing.assert_array_equal(getattr(q, name), rows[r])
    assert np.all(q.count[-2:] == 0) and np.all(q.delta_mean[-2:] == 0)


def test_state_dict_round_trip_and_an_old_checkpoint_rebuilds_the_sums():
    mem, seen = filled("shrink")
    back = HashedMemory(4, bits=16, size=4096, unseen="shrink", seed=999)
    back.load_state_dict(mem.state_dict())
    np.testing.assert_array_equal(back.sums, mem.sums)
    obs = np.concatenate([seen[1][0][:5], np.full((1, 4), 50.0)])
    for name in ("count", *STATS):
        np.testing.assert_array_equal(getattr(back.query(obs, np.arange(2)), name),
                                      getattr(mem.query(obs, np.arange(2)), name))
    old, _ = filled("zero")                                     # written without shrink: no sums
    again = HashedMemory(4, bits=16, size=4096, unseen="shrink")
    again.load_state_dict(old.state_dict())
    np.testing.assert_allclose(again.sums, mem.sums, rtol=1e-12, atol=1e-12)


def test_a_bad_value_is_one_line_and_exit_2(tmp_path, capsys):
    with pytest.raises(ValueError):
        HashedMemory(4, unseen="mean")
    with pytest.raises(SystemExit) as exc:
        entry.main(["--algo", "h-dqn", "--env", "CartPole-v1", "--unseen", "mean", "--out", str(tmp_path)])
    code = exc.value.code
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "--unseen" in err[0]
    assert not any(tmp_path.iterdir())


H_PPO = ["--algo", "h-ppo", "--env", "CartPole-v1", "--seed", "0", "--total-steps", "256", "--num-envs", "2",
         "--steps-per-update", "64", "--minibatch-size", "32", "--update-epochs", "1", "--eval-every", "128",
         "--eval-episodes", "1", "--quiet", "--checkpoint-every", "0", "--audit-records", "20"]


def test_shrink_with_fast_prior_runs_the_reference_path(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv(speed.ENV, raising=False)
    capsys.readouterr()
    assert entry.main([*H_PPO, "--out", str(tmp_path), "--unseen", "shrink", "--fast-prior"]) == 0
    out, err = capsys.readouterr()
    config = json.loads((run_dir(tmp_path, "CartPole-v1", "h-ppo", 0) / "config.json").read_text())
    assert out.splitlines()[0] == "prior: " + speed.label(False)
    assert config["prior"] == speed.label(False) and config["args"]["unseen"] == "shrink"
    assert config["args"]["fast_prior"] is False
    if speed.available():                                       # without numba a warning says it instead
        assert sum(line.startswith("note: --unseen") for line in err.splitlines()) == 1


def test_a_hook_told_to_compile_keeps_the_reference_under_shrink():
    from types import SimpleNamespace

    from gymnasium import spaces

    from hp_hr.hooks import PriorHook
    args = SimpleNamespace(weights_v=(0.25,) * 4, eta=1.0, kappa=1.0, seed=0, unseen="shrink")
    hook = PriorHook(args, spaces.Box(-1, 1, (4,)), spaces.Discrete(2), compiled=True)
    assert hook.fast is None and hook.memory.unseen == "shrink"
