"""Test-wide settings: one torch thread (steady on small machines) and Box2D's SWIG warnings
silenced (turning them into errors crashes Box2D)."""
import os
import sys
import warnings

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch  # noqa: E402

torch.set_num_threads(1)
warnings.filterwarnings("ignore", message=r".*(SwigPy|swigvarlink|builtin type).*", category=DeprecationWarning)


# ---------------------------------------------------------------------------------------------
# The probe task: a tiny env whose numbers are known in advance, for tests that drive the real
# training loops and check the lines that carry the method (Alg. 1 l.5-6/l.8, Alg. 2 l.4/l.6).
# ---------------------------------------------------------------------------------------------

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
from gymnasium import spaces  # noqa: E402

from runkeeper.cli import resolve  # noqa: E402
from hp_hr.potential import PredicateSet  # noqa: E402
from predicates.task import Task  # noqa: E402

CORRIDOR_LENGTH = 5
N_ACTIONS = 3
#: (step count k after the step, action) of every training step, in the order the envs took them
TAKEN: list[tuple[int, object]] = []


class Corridor(gym.Env):
    """Episodes of ``CORRIDOR_LENGTH`` steps.  While an episode runs the observation is all zeros, so
    every network built from ``runkeeper.networks.layer_init`` outputs its (zero) biases: pi_theta is
    exactly uniform and Q and V are exactly 0 until the first update.  The final observation is all
    ones (a marker, so that V(real final obs) differs from V(next first obs)).  The reward of the step
    that brings the count to k is 0.1 k.  Even-numbered episodes (0, 2, ...) end *terminated*, odd
    ones *truncated*."""

    metadata = {"render_modes": []}

    def __init__(self, continuous: bool = False, train: bool = True):
        self.observation_space = spaces.Box(-2.0, 2.0, shape=(4,), dtype=np.float32)
        self.action_space = (spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32) if continuous
                             else spaces.Discrete(N_ACTIONS))
        self.train, self.k, self.episode = train, 0, -1

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.k, self.episode = 0, self.episode + 1
        return np.zeros(4, dtype=np.float32), {}

    def step(self, action):
        self.k += 1
        end = self.k >= CORRIDOR_LENGTH
        terminated = end and self.episode % 2 == 0
        obs = np.ones(4, dtype=np.float32) if end else np.zeros(4, dtype=np.float32)
        return obs, 0.1 * self.k, terminated, end and not terminated, {}


class CorridorPredicates(PredicateSet):
    """One predicate, progress = k / L (so Phi(s_k) = k / L); a lookahead that promises reward 1 for
    the last action and 0 for the others (dana then favours the last action: after the z-score and
    the clip its h_hat is +1 there and -1/sqrt(2) elsewhere); training steps are recorded in TAKEN."""

    names = ("progress",)
    has_lookahead = True

    def psi(self, env, obs, info):
        return np.array([env.unwrapped.k / CORRIDOR_LENGTH])

    def observe_step(self, env, obs, info, action):
        if env.unwrapped.train:
            TAKEN.append((env.unwrapped.k, np.array(action).copy()))

    def lookahead(self, env):
        if not isinstance(env.unwrapped.action_space, spaces.Discrete):
            return None
        nxt = min(env.unwrapped.k + 1, CORRIDOR_LENGTH) / CORRIDOR_LENGTH
        return {"reward": np.eye(N_ACTIONS)[-1], "psi_next": np.full((N_ACTIONS, 1), nxt),
                "violation": np.zeros(N_ACTIONS, dtype=bool)}


#: h_hat of dana on the Corridor (exact from the first decision: every batch has the same values)
DANA_HAT = np.array([-1.0 / np.sqrt(2.0)] * (N_ACTIONS - 1) + [1.0])


def corridor_task(continuous: bool = False) -> Task:
    algos = ("sac", "h-sac", "ppo", "h-ppo", "a2c", "h-a2c", "pbrs-ppo", "rnd-ppo") if continuous else \
        ("dqn", "h-dqn", "a2c", "h-a2c", "ppo", "h-ppo", "pbrs-ppo", "rnd-ppo")
    return Task(name="Corridor" + ("-cont" if continuous else ""), gym_id="test/Corridor",
                build=lambda train: Corridor(continuous, train), domain="classic",
                action="continuous" if continuous else "discrete", network="mlp", budget=2048,
                eval_every=10 ** 9, eval_episodes=1, algos=algos, predicates=CorridorPredicates)


def corridor_args(module, algo: str, tmp_path, continuous: bool = False, **kw):
    """(args, task) for ``module.train`` on the Corridor, built as run.py builds them."""
    TAKEN.clear()
    task = corridor_task(continuous)
    base = dict(algo=algo, env=task.name, out=str(tmp_path), quiet=True, audit=False, checkpoint_every=0,
                eval_episodes=1)
    base.update(kw)
    args = resolve(module.Args(**base), task)
    module.validate(args, task)
    return args, task


def corridor_shaped_reward(k: int, terminated: bool, gamma: float, lam: float) -> float:
    """r' of the Corridor step that brings the count to k (Alg. 1 l.8, Alg. 2 l.6): Phi(s') = 0 when
    the episode terminates, k / L otherwise (at a truncation: the real final observation's)."""
    phi_s, phi_next = (k - 1) / CORRIDOR_LENGTH, 0.0 if terminated else k / CORRIDOR_LENGTH
    return 0.1 * k + lam * (gamma * phi_next - phi_s)


def binomial_ok(count: float, expected: float, variance: float, z: float = 4.5) -> bool:
    """|count - expected| within z standard deviations (a sum of independent Bernoulli draws)."""
    return abs(count - expected) <= z * np.sqrt(max(variance, 1e-12))


def p_last(beta: float) -> float:
    """pi'(last action) on the Corridor where pi_theta is uniform and HP = dana's h_hat
    (``--weights 0,1,0,0``): softmax(beta * DANA_HAT)[-1]."""
    z = np.exp(beta * DANA_HAT)
    return float(z[-1] / z.sum())


def spy_on(monkeypatch, module, name):
    """Replace ``module.name`` by a wrapper that records (arguments, result) of every call; tensor
    arguments are copied at call time."""
    import torch
    calls, real = [], getattr(module, name)

    def spy(*args, **kw):
        out = real(*args, **kw)
        calls.append(([a.detach().clone() if isinstance(a, torch.Tensor) else a for a in args], out))
        return out

    monkeypatch.setattr(module, name, spy)
    return calls


# ---------------------------------------------------------------------------------------------
# Helpers the algorithm tests share
# ---------------------------------------------------------------------------------------------

def train_cli(tmp_path, algo, env, *extra, seed=0):
    """One run through run.py's main, as a user types it; returns the run folder."""
    import run as entry
    from runkeeper.runlog import run_dir
    argv = ["--algo", algo, "--env", env, "--seed", str(seed), "--out", str(tmp_path), "--quiet", *extra]
    assert entry.main(argv) == 0
    return run_dir(tmp_path, env, algo, seed)


#: the columns that hold seconds or rates, which no two runs repeat (tests/golden/record.py drops the same)
TIME_COLUMNS = ("wall_s", "sps", "eval_s")


def copy_committed_runs(folder, dest, names=("config.json", "evals.csv", "summary.json")) -> None:
    """Copy the files ``names`` of every run under ``folder`` that git tracks into ``dest`` (same
    relative paths): the runs a clean clone has, for the tests that rebuild a committed report. A
    run the grid is still making (untracked) is left out; without git every finished run counts."""
    import shutil
    import subprocess
    from pathlib import Path
    folder, dest = Path(folder), Path(dest)
    repo = Path(__file__).resolve().parents[1]
    tracked = None
    if shutil.which("git") is not None and (repo / ".git").exists():
        out = subprocess.run(["git", "-C", str(repo), "ls-files", "--", str(folder.relative_to(repo))],
                             capture_output=True, text=True).stdout
        tracked = {repo / line for line in out.splitlines()}
    for summary in sorted(folder.glob("*/*/seed*/summary.json")):
        if tracked is not None and summary not in tracked:
            continue
        target = dest / summary.parent.relative_to(folder)
        target.mkdir(parents=True)
        for name in names:
            shutil.copy2(summary.parent / name, target / name)


def read_csv(path, drop=()):
    """The rows of a run's CSV as dicts, without the columns in ``drop`` (e.g. the time columns)."""
    import csv
    with open(path) as fh:
        return [{k: v for k, v in r.items() if k not in drop} for r in csv.DictReader(fh)]


def metric(rows, key):
    """The non-empty values of one column, as floats."""
    return [float(r[key]) for r in rows if r.get(key, "") != ""]


def short_evaluate(self, policy, step=0):
    """Smoke tests only (patched over ``Run.evaluate``): one evaluation episode cut at 20 steps
    (Atari episodes run for minutes); returns ([its return], the env steps taken)."""
    env = self.task.make_env(train=False, with_predicates=False)
    obs, _ = env.reset(seed=0)
    total, n = 0.0, 0
    for n in range(1, 21):
        action = policy(obs[None])[0]
        assert env.action_space.contains(action)
        obs, r, term, trunc, _ = env.step(action)
        total += float(r)
        if term or trunc:
            break
    env.close()
    return [total], n


# ---------------------------------------------------------------------------------------------
# The fast tier: ``python -m pytest -q -m "not slow"`` for the edit-test loop
# ---------------------------------------------------------------------------------------------

import pytest  # noqa: E402

#: The tests the fast tier leaves out, marked ``slow`` here in one table (the test files are left
#: alone).  An entry is a file of tests/ (all its tests) or ``file::function`` (every
#: parametrisation of that test function).  Slow: the golden runs, the learning runs, the
#: every-task smoke runs, the kill-and-resume runs, the grid and report runs through run.py, Ray, the
#: benchmarks and the convergence experiments, and whatever shares a module fixture with them.
#: Kept fast: the unit tests of the method (prior, sub-scores, memory, SIR, potential, schedules)
#: and each algorithm's quick tests of its method lines on the Corridor probe task (those
#: tests/mutations.py names).  tests/test_tiers.py fails when an entry names no test.
SLOW = (
    "test_bench_smoke.py",
    "test_golden.py",
    "test_explain_browser.py",
    "test_figures.py",
    "test_a2c.py::test_a2c_learns_cartpole",
    "test_a2c.py::test_cli_smoke_every_task",
    "test_a2c.py::test_same_seed_same_run",
    "test_dqn.py::test_cli_smoke",
    "test_dqn.py::test_dqn_learns_cartpole",
    "test_dqn_reliability.py::test_atari_resumes_with_new_episodes_and_finishes",
    "test_dqn_reliability.py::test_audit_changes_nothing",
    "test_dqn_reliability.py::test_explain_on_a_real_h_dqn_run",
    "test_dqn_reliability.py::test_non_finite_update_stops_and_marks_the_run_failed",
    "test_dqn_reliability.py::test_resume_refuses_other_settings_and_unreadable_checkpoints",
    "test_dqn_reliability.py::test_sigkill_then_resume_equals_the_uninterrupted_run",
    "test_dqn_reliability.py::test_sigterm_saves_and_exits_then_the_run_resumes_exactly",
    "test_explain_view.py::test_explain_html_from_a_real_hppo_doorkey_run",
    "test_explain_view.py::test_explain_html_refuses_what_it_cannot_show",
    "test_grid.py::test_a_run_outlives_its_killed_grid_without_a_broken_pipe",
    "test_grid.py::test_grid_process_killed_midway_then_restarted",
    "test_grid.py::test_hours_starts_only_the_runs_that_end_in_time_and_the_same_command_starts_the_rest",
    "test_grid.py::test_killed_grid_finishes_what_is_missing_and_duplicates_nothing",
    "test_grid.py::test_ray_backend_runs_two_tiny_runs",
    "test_grid.py::test_ray_backend_skips_a_run_another_process_finished_meanwhile",
    "test_grid.py::test_real_tiny_grid_through_run_py",
    "test_grid.py::test_sigterm_to_the_grid_stops_its_runs_unfinished_and_the_same_command_continues",
    "test_grid.py::test_tuning_selects_by_median_steps_reduction",
    "test_kernels.py::test_continuous_candidates_give_the_same_bits",
    "test_kernels.py::test_discrete_stream_gives_the_same_bits_with_and_without_lookahead_and_advantage",
    "test_kernels.py::test_tensor_outputs_match_and_frozen_statistics_stay_frozen",
    "test_powered.py::test_welch_power_matches_a_simulation",
    "test_ppo.py::test_cli_smoke_every_task",
    "test_ppo.py::test_h_ppo_with_beta_zero_acts_from_pi_theta",
    "test_ppo.py::test_kl_is_logged_positive_for_h_ppo_and_zero_for_ppo",
    "test_ppo.py::test_ppo_learns_cartpole",
    "test_ppo.py::test_same_seed_same_run_and_other_seed_differs",
    "test_ppo_reliability.py::test_an_env_that_cannot_be_saved_resumes_with_fresh_episodes_and_finishes",
    "test_ppo_reliability.py::test_continuous_h_ppo_audits_the_candidate_pick",
    "test_ppo_reliability.py::test_h_ppo_audit_is_exact_bounded_and_explained",
    "test_ppo_reliability.py::test_injected_nan_stops_marks_failed_and_keeps_the_good_checkpoint",
    "test_ppo_reliability.py::test_sigkill_then_resume_gives_the_uninterrupted_run",
    "test_ppo_reliability.py::test_sigterm_checkpoints_and_exits_then_resume_is_exact_with_prior_and_audit",
    "test_ppo_reliability.py::test_the_audit_changes_nothing_in_the_run",
    "test_prior.py::test_lemma2_q_learning_with_misleading_prior_converges_to_optimal_policy",
    "test_prior.py::test_without_annealing_the_misleading_prior_keeps_q_learning_from_the_optimum",
    "test_properties.py::test_decomposition_and_bounds_hold_for_any_input",
    "test_report.py::test_figures_are_non_empty_pngs",
    "test_report.py::test_numbers_make_sense",
    "test_report.py::test_overhead_and_robustness",
    "test_report.py::test_report_through_run_py",
    "test_report.py::test_tables_have_the_papers_columns",
    "test_report_robust.py::test_bad_summary_and_bad_out_give_one_line",
    "test_report_robust.py::test_report_is_byte_identical_when_run_twice",
    "test_results.py::test_every_committed_run_comes_from_code_that_computes_the_golden_numbers",
    "test_results.py::test_the_report_rebuilt_from_the_committed_runs_gives_the_committed_tables",
    "test_rnd_ppo.py::test_cli_smoke_every_task",
    "test_rnd_ppo.py::test_rnd_ppo_learns_cartpole",
    "test_sac.py::test_cli_smoke_on_every_continuous_task",
    "test_sac.py::test_hsac_prior_on_changes_behaviour_and_logs_sir",
    "test_sac.py::test_hsac_with_hooks_off_reproduces_sac_and_runs_are_deterministic",
    "test_sac.py::test_logged_beta_follows_the_schedule_to_zero",
    "test_sac.py::test_sac_learns_pendulum",
    "test_sac_reliability.py::test_a_checkpoint_of_another_version_is_refused",
    "test_sac_reliability.py::test_a_nan_stops_the_run_marks_it_failed_and_keeps_the_checkpoint",
    "test_sac_reliability.py::test_explain_on_a_real_hsac_run_and_a_box2d_resume",
    "test_sac_reliability.py::test_no_audit_gives_the_same_run",
    "test_sac_reliability.py::test_sigkill_then_resume_equals_the_uninterrupted_run",
    "test_sac_reliability.py::test_sigterm_checkpoints_exits_143_and_resumes_exactly",
    "test_sokoban.py::test_lookahead_matches_copied_env",
    "test_tasks.py::test_atari_episode_statistics_count_the_native_score",
    "test_tasks.py::test_atari_score_bytes_follow_native_reward",
    "test_tasks.py::test_atari_train_clips_reward_eval_does_not",
    "test_tasks.py::test_breakout_ball_is_served_on_reset_and_after_each_lost_life",
    "test_tasks.py::test_breakout_first_evaluation_of_an_untrained_policy_is_short",
    "test_tasks.py::test_doorkey_lookahead_matches_copied_env",
    "test_tasks.py::test_fire_only_where_the_game_has_it",
    "test_track.py::test_capture_video_writes_one_mp4_per_evaluation_and_changes_no_number",
    "test_track.py::test_wandb_run_is_synced_from_the_tensorboard_files",
)


def slow_keys(item) -> tuple[str, str]:
    """The two ways an entry of SLOW can name a collected test: its file, and file::function (the
    function's name without the parametrisation, so that an entry covers every case of it)."""
    try:
        file = item.path.relative_to(os.path.dirname(os.path.abspath(__file__))).as_posix()
    except ValueError:                   # a test outside tests/ (named on the command line)
        return "", ""
    function = getattr(item, "originalname", None) or item.name.split("[")[0]
    return file, f"{file}::{function}"


def pytest_collection_modifyitems(config, items):
    slow = set(SLOW)
    for item in items:
        if slow.intersection(slow_keys(item)):
            item.add_marker(pytest.mark.slow)


def stop_at_first_checkpoint(monkeypatch, argv):
    """Run until the first checkpoint is due and stop there as SIGTERM would (no sleeping)."""
    import signal

    import run
    from runkeeper import keeper as keeper_mod
    original = keeper_mod.Keeper.maybe_save

    def save_then_stop(self, step, **loop):
        if step >= self.next_save:
            self.flag.requested, self.flag.signum = True, signal.SIGTERM
        return original(self, step, **loop)

    monkeypatch.setattr(keeper_mod.Keeper, "maybe_save", save_then_stop)
    with pytest.raises(SystemExit) as exc:
        run.main(argv)
    assert exc.value.code == 128 + signal.SIGTERM
    monkeypatch.setattr(keeper_mod.Keeper, "maybe_save", original)
