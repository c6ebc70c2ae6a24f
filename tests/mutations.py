"""Do the tests bite?  Break each line that carries the method, one at a time, and watch a test fail.

    python tests/mutations.py              # every mutation; prints one line each and "caught K of N"
    python tests/mutations.py --list       # the mutations, without running anything
    python tests/mutations.py --only NAME  # some of them (comma-separated names)

Each mutation replaces one exact piece of text in one file of a temporary copy of the tree, checks
that the file still compiles (a mutation that breaks the syntax would be "caught" for nothing),
and runs the fast tests named beside it there.  It is *caught* when at least one of them fails.
The exit status is 0 only when every mutation is caught.  Not collected by pytest (no ``test_``
prefix); about five minutes on two cores.
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SKIP = {".git", "runs", "results", ".venv", ".venv-ci", "__pycache__", ".pytest_cache", ".hypothesis"}


@dataclass(frozen=True)
class Mutation:
    name: str
    what: str              # the line of the paper it breaks, in words
    path: str
    old: str
    new: str
    tests: tuple[str, ...]  # pytest node ids or "file::-k expression" selections
    env: tuple[tuple[str, str], ...] = ()   # set for the tests: COMPILED forces the prior's compiled path


# the prior has two paths (hp_hr/hooks.py): the numpy reference, which runs by default, and the
# compiled path of hp_hr/speed/ (--fast-prior).  A mutation of the reference runs its tests on the
# default path; each is repeated on the kernels with HPHR_KERNELS=numba, which forces the compiled
# path into every hook the tests build, so that both paths are shown to bite.
COMPILED = (("HPHR_KERNELS", "numba"),)


M = Mutation
MUTATIONS = (
    # ---- the four of the issue ---------------------------------------------------------------
    M("ppo-samples-pi-theta", "Alg. 2 l.4 (PPO): sample from pi_theta instead of pi'", "hp_hr/step.py",
      "action = agent.dist(biased).sample()", "action = dist.sample()",
      ("tests/test_ppo.py::test_h_ppo_acts_from_pi_prime_and_keeps_pi_theta_log_probs",)),
    M("a2c-samples-pi-theta", "Alg. 2 l.4 (A2C): sample from pi_theta instead of pi'", "algorithms/a2c.py",
      "sample_action(agent, head, hook, beta_t", "sample_action(agent, head, None, beta_t",
      ("tests/test_a2c.py::test_h_a2c_acts_from_pi_prime",)),
    M("dqn-selects-without-hp", "Alg. 1 l.5-6: select without beta_t HP", "algorithms/dqn.py",
      "select_actions(q, hp, beta_t, eps, temperature, rng)", "select_actions(q, None, 0.0, eps, temperature, rng)",
      ("tests/test_dqn.py::test_h_dqn_acts_by_alg1_l5_l6_with_the_prior",)),
    M("sac-takes-first-candidate", "H-SAC l.6: always the first of the K candidates", "algorithms/sac.py",
      "chosen, idx, kl = sir_select(cand, hp.to(device), beta_t)",
      "chosen, idx, kl = sir_select(cand, hp.to(device), beta_t); chosen = cand[:, 0]",
      ("tests/test_sac.py::test_h_sac_takes_the_sir_pick_among_its_candidates",)),
    M("ppo-stores-pi-prime-logp", "Alg. 2's unchanged loss: store log pi'(a|s) as the old log-prob",
      "hp_hr/step.py", "logp = dist.log_prob(action)",
      "logp = (agent.dist(biased) if hook is not None and agent.discrete else dist).log_prob(action)",
      ("tests/test_ppo.py::test_h_ppo_acts_from_pi_prime_and_keeps_pi_theta_log_probs",)),
    # ---- the prior (Sec. III-A) --------------------------------------------------------------
    M("prior-no-clip", "Sec. III-A: drop the clip of the z-scores to [-1, 1]", "hp_hr/prior.py",
      "return np.minimum(h_hat, self.clip, out=h_hat)", "return (x - self.norm.mean) / self.norm.std",
      ("tests/test_ppo.py::test_h_ppo_acts_from_pi_prime_and_keeps_pi_theta_log_probs",)),
    M("prior-no-zscore", "Sec. III-A: drop the online z-score (clip the raw sub-scores)", "hp_hr/prior.py",
      "h_hat = (x - self.norm.mean) / self.norm.std", "h_hat = x.copy()",
      ("tests/test_dqn.py::test_h_dqn_acts_by_alg1_l5_l6_with_the_prior",)),
    M("dana-wrong-sign", "Sec. III-A: dana with the wrong sign", "hp_hr/subscores.py",
      "raw[..., 1] = progress", "raw[..., 1] = -progress",
      ("tests/test_a2c.py::test_h_a2c_acts_from_pi_prime",)),
    M("kernel-no-clip", "Sec. III-A, compiled path: drop the clip of the z-scores", "hp_hr/speed/kernels.py",
      "            if z < -clip:                               # np.maximum / np.minimum: NaN stays NaN\n"
      "                z = -clip\n            if z > clip:\n                z = clip\n", "",
      ("tests/test_ppo.py::test_h_ppo_acts_from_pi_prime_and_keeps_pi_theta_log_probs",), COMPILED),
    M("kernel-no-zscore", "Sec. III-A, compiled path: drop the online z-score", "hp_hr/speed/kernels.py",
      "z = (x[i, j] - mean[j]) / std[j]", "z = x[i, j]",
      ("tests/test_dqn.py::test_h_dqn_acts_by_alg1_l5_l6_with_the_prior",), COMPILED),
    M("kernel-dana-wrong-sign", "Sec. III-A, compiled path: dana with the wrong sign", "hp_hr/speed/kernels.py",
      "raw[b, a, 1] = prog ", "raw[b, a, 1] = -prog ",
      ("tests/test_a2c.py::test_h_a2c_acts_from_pi_prime",), COMPILED),
    M("kernel-centre-plain-sum", "Sec. III-A danda (DQN), compiled path: Q's mean by a plain loop, not numpy's",
      "hp_hr/speed/kernels.py", "    if n < 8:\n        for i in range(n):", "    if n < 10 ** 9:\n        for i in range(n):",
      ("tests/test_kernels.py::test_centred_q_sums_each_row_in_numpys_order",)),
    M("kernel-centre-long-rows", "Sec. III-A danda (DQN), compiled path: centre rows beyond PAIRWISE_MAX too",
      "hp_hr/speed/fast.py", "advantage.shape[1] <= kernels.PAIRWISE_MAX", "advantage.shape[1] > 0",
      ("tests/test_kernels.py::test_a_dqn_stream_centres_q_and_zeroes_the_spread_of_absorbing_states_on_both_paths",)),
    M("dqn-danda-uncentred", "Sec. III-A danda (DQN): A_hat = Q instead of Q - mean Q", "hp_hr/hooks.py",
      "                advantage = centred_q(advantage)\n", "                advantage = np.asarray(advantage)\n",
      ("tests/test_kernels.py::test_a_dqn_stream_centres_q_and_zeroes_the_spread_of_absorbing_states_on_both_paths",)),
    M("kernel-danda-uncentred", "Sec. III-A danda (DQN), compiled path: A_hat = Q instead of Q - mean Q",
      "hp_hr/speed/kernels.py", "a_hat = centred(adv) if centre else adv.astype(np.float64)", "a_hat = adv.astype(np.float64)",
      ("tests/test_kernels.py::test_a_dqn_stream_centres_q_and_zeroes_the_spread_of_absorbing_states_on_both_paths",)),
    M("dqn-danda-not-centred", "Sec. III-A danda (H-DQN): Q passed as A_hat, uncentred", "algorithms/dqn.py",
      "hook.scores(obs, q, info, phi_s, numpy=True, centre=True)", "hook.scores(obs, q, info, phi_s, numpy=True)",
      ("tests/test_golden.py::test_golden_run_is_unchanged[h-dqn-CartPole]",)),
    M("dqn-spread-not-zeroed", "bheda (H-DQN): Var Qbar(s') fed back unmasked at termination", "algorithms/dqn.py",
      "next_qvar,\n                                     absorbing=b.terminated)", "next_qvar)",
      ("tests/test_golden.py::test_golden_run_is_unchanged[h-dqn-CartPole]",)),
    M("kernel-spread-kept-at-absorbing", "bheda (DQN), compiled path: Var Qbar(s') kept where s' is absorbing",
      "hp_hr/speed/kernels.py", "sq += float(next_qvar[i] * (one - absorbing[i]))", "sq += float(next_qvar[i])",
      ("tests/test_kernels.py::test_a_dqn_stream_centres_q_and_zeroes_the_spread_of_absorbing_states_on_both_paths",)),
    M("spread-kept-at-absorbing", "bheda (DQN): Var Qbar(s') kept where s' is absorbing", "hp_hr/hooks.py",
      "next_qvar = np.asarray(next_qvar) * (1.0 - np.asarray(absorbing))", "next_qvar = np.asarray(next_qvar)",
      ("tests/test_kernels.py::test_a_dqn_stream_centres_q_and_zeroes_the_spread_of_absorbing_states_on_both_paths",)),
    M("prior-default-compiled", "the readable prior is what runs: --fast-prior on by default", "runkeeper/cli.py",
      "fast_prior: bool = arg(False,", "fast_prior: bool = arg(True,",
      ("tests/test_prior_path.py::test_a_default_run_executes_subscores_py_and_fast_prior_the_compiled_path",)),
    M("prior-beta-twice", "Sec. III-A: logits + 2 beta_t HP", "hp_hr/prior.py",
      "return logits + beta * hp", "return logits + 2 * beta * hp",
      ("tests/test_ppo.py::test_h_ppo_acts_from_pi_prime_and_keeps_pi_theta_log_probs",)),
    M("sac-danda-double-risk", "Sec. III-A: H-SAC's danda with a second risk term", "algorithms/sac.py",
      "return q - q.mean(dim=1, keepdim=True)", "return q - q.mean(dim=1, keepdim=True) - 0.5 * (q1 - q2).abs()",
      ("tests/test_sac.py::test_candidate_advantage_is_centred_and_carries_no_risk_term_of_its_own",)),
    # ---- the schedule (Sec. III-C) -------------------------------------------------------------
    M("beta-anneals-over-65", "Sec. III-C: anneal over the last 65% instead of 35%", "hp_hr/schedules.py",
      "start = (1.0 - anneal_frac) * total", "start = anneal_frac * total",
      ("tests/test_schedules.py",)),
    M("ppo-beta-ends-early", "Sec. III-C: PPO's beta_t over the nominal budget (not 0 at the last update)",
      "algorithms/ppo.py", "beta_t = beta_schedule(args.beta0, global_step, budget, args.beta_anneal)",
      "beta_t = beta_schedule(args.beta0, global_step, args.total_steps, args.beta_anneal)",
      ("tests/test_ppo.py::test_logged_beta_and_learning_rate_follow_their_schedules_to_zero",)),
    # ---- the shaping (Sec. III-B) --------------------------------------------------------------
    M("terminal-phi-not-zeroed", "Sec. III-B: Phi(s') kept at termination", "hp_hr/potential.py",
      "    phi[terminated] = 0.0\n", "",
      ("tests/test_ppo.py::test_the_shaped_reward_reaches_gae",)),
    M("shaping-gamma-one", "Sec. III-B: shaping with gamma = 1", "hp_hr/potential.py",
      "return reward + lam * (gamma * np.asarray(phi_next) - np.asarray(phi_s))",
      "return reward + lam * (np.asarray(phi_next) - np.asarray(phi_s))",
      ("tests/test_dqn.py::test_the_replay_holds_the_shaped_reward",)),
    M("ppo-learns-unshaped", "Alg. 2 l.6: GAE on r instead of r'", "algorithms/ppo.py",
      "rollout.store(t, obs_t, action, logp, value, r_shaped,", "rollout.store(t, obs_t, action, logp, value, reward,",
      ("tests/test_ppo.py::test_the_shaped_reward_reaches_gae",)),
    M("gae-trace-crosses-episodes", "Alg. 2 l.7: the GAE trace not cut at episode ends", "runkeeper/rollout.py",
      "last = deltas[t] + gamma * gae_lambda * not_done[t] * last", "last = deltas[t] + gamma * gae_lambda * last",
      ("tests/test_gae.py::test_gae_matches_hand_computation",)),
    M("rollout-no-time-limit-bootstrap", "Alg. 2 l.7: no V(real final observation) at a time limit",
      "runkeeper/rollout.py", "        if truncated.any():\n", "        if False:\n",
      ("tests/test_gae.py::test_ppo_bootstraps_from_the_real_final_observation",
       "tests/test_gae.py::test_a2c_bootstraps_from_the_real_final_observation")),
    M("sac-stores-unshaped", "H-SAC l.8-9: the replay stores r instead of r'", "algorithms/sac.py",
      "rb.add(obs, actions, r_shaped, terminated, truncated, real_next_obs(next_obs, info, done), **extras)",
      "rb.add(obs, actions, rewards, terminated, truncated, real_next_obs(next_obs, info, done), **extras)",
      ("tests/test_sac.py::test_the_replay_holds_the_shaped_reward",)),
    # ---- the learners around the hooks ---------------------------------------------------------
    M("dqn-no-warm-start", "Sec. IV-D: DQN updates before the warm-start ends", "algorithms/dqn.py",
      "if global_step >= args.learning_starts and len(rb) > N:", "if len(rb) > N:",
      ("tests/test_dqn.py::test_warm_start_train_freq_and_target_copies_happen_on_schedule",)),
    M("dqn-train-every-step", "DQN: one update every step instead of every train_freq", "algorithms/dqn.py",
      "n_updates = sum(s % args.train_freq == 0 for s in steps)", "n_updates = N",
      ("tests/test_dqn.py::test_warm_start_train_freq_and_target_copies_happen_on_schedule",)),
    M("dqn-train-period-per-vector-step", "DQN: at most one update per vector step (N envs lose updates)",
      "algorithms/dqn.py", "n_updates = sum(s % args.train_freq == 0 for s in steps)",
      "n_updates = int(global_step % args.train_freq == 0)",
      ("tests/test_dqn.py::test_warm_start_train_freq_and_target_copies_happen_on_schedule",)),
    M("dqn-target-every-step", "Alg. 1 l.12: Qbar <- Q at every step", "algorithms/dqn.py",
      "if any(s % args.target_update == 0 for s in steps):", "if True:",
      ("tests/test_dqn.py::test_warm_start_train_freq_and_target_copies_happen_on_schedule",)),
    M("a2c-entropy-sign", "Alg. 2 l.10: the entropy bonus with the wrong sign", "algorithms/a2c.py",
      "loss = pg_loss + args.vf_coef * v_loss - args.ent_coef * entropy",
      "loss = pg_loss + args.vf_coef * v_loss + args.ent_coef * entropy",
      ("tests/test_a2c.py::test_the_update_is_alg2_loss_computed_by_hand",)),
    M("ppo-no-lr-annealing", "PPO: the learning rate not annealed", "algorithms/ppo.py",
      "lr = args.learning_rate * (1.0 - (update - 1) / num_updates) if args.anneal_lr else args.learning_rate",
      "lr = args.learning_rate",
      ("tests/test_ppo.py::test_logged_beta_and_learning_rate_follow_their_schedules_to_zero",)),
    M("sac-temperature-sign", "SAC l.14: the temperature loss with the wrong sign", "algorithms/sac.py",
      "ent_coef_loss = -(temp.log_ent_coef * (logp.detach() + target_entropy)).mean()",
      "ent_coef_loss = (temp.log_ent_coef * (logp.detach() + target_entropy)).mean()",
      ("tests/test_sac.py::test_the_temperature_moves_towards_the_target_entropy",)),
    M("rnd-intrinsic-episodic", "RND: the intrinsic GAE cut at episode ends", "algorithms/rnd_ppo.py",
      "adv_i, ret_i = gae(int_rew, b_val[..., 1], next_values[..., 1], never, never,",
      "adv_i, ret_i = gae(int_rew, b_val[..., 1], next_values[..., 1], b_term, b_trunc,",
      ("tests/test_rnd_ppo.py::test_intrinsic_gae_normalisation_and_combined_advantage",)),
    M("rnd-no-intrinsic-advantage", "RND: the policy gets A_E only", "algorithms/rnd_ppo.py",
      "advantages = adv_e + int_weight * adv_i", "advantages = adv_e + 0.0 * adv_i",
      ("tests/test_rnd_ppo.py::test_intrinsic_gae_normalisation_and_combined_advantage",)),
    # ---- run-keeping: episode statistics, evaluation cost, old run folders, TensorBoard ------------
    M("train-csv-length-off-by-one", "train.csv: an episode's length not the one RecordEpisodeStatistics reported",
      "runkeeper/runlog.py", 'ret, length = float(stats["r"][i]), int(stats["l"][i])',
      'ret, length = float(stats["r"][i]), int(stats["l"][i]) + 1',
      ("tests/test_runlog.py::test_folder_files_and_columns",)),
    M("eval-steps-one-env", "evals.csv: eval_steps counts the vector steps, not every sub-env's",
      "runkeeper/runlog.py", "return returns.tolist(), calls * n", "return returns.tolist(), calls",
      ("tests/test_runlog.py::test_folder_files_and_columns",)),
    M("checkpoint-checksum-ignored", "checkpoint.pt: a payload whose sha256 differs from its header is loaded",
      "runkeeper/checkpoint.py", 'if sha.hexdigest() != match.group(1).decode():', 'if False:',
      ("tests/test_robust.py::test_a_checkpoint_round_trips_and_any_changed_byte_is_refused",)),
    M("resume-with-short-evals", "resume: evals.csv with fewer evaluations than the checkpoint counts is accepted",
      "runkeeper/runlog.py", "if name == \"evals.csv\" and [s for s in steps if s <= step][:len(expected)] != expected:",
      "if False:", ("tests/test_cli.py", "-k", "rows and cut and evals")),
    M("room-check-ignores-the-old-checkpoint", "--out's room: the checkpoint the next write replaces is not counted",
      "runkeeper/keeper.py", "held = min(old.stat().st_size, needed) if old.is_file() else 0", "held = 0",
      ("tests/test_robust.py::test_the_room_check_counts_the_checkpoint_it_replaces",)),
    M("tensorboard-wrong-tag", "--track: value_loss not under CleanRL's losses/value_loss",
      "runkeeper/track.py", '"value_loss": "losses/value_loss"', '"value_loss": "losses/v_loss"',
      ("tests/test_track.py::test_tensorboard_event_file_has_the_documented_tags_and_the_csv_numbers",)),
    # ---- the memory's reading of unseen slots (--unseen shrink) -------------------------------------
    M("unseen-shrink-drops-the-mean", "--unseen shrink: (n x + k x_bar) / (n + k) without its k x_bar term",
      "hp_hr/memory.py", "(count * x + SHRINK_K * xb) / (count + SHRINK_K)", "(count * x) / (count + SHRINK_K)",
      ("tests/test_unseen.py::test_an_unvisited_slot_reads_the_running_means_and_its_count_stays_zero",
       "tests/test_unseen.py::test_a_visited_slot_moves_towards_the_mean_by_k_over_n_plus_k")),
)


def copy_tree(dst: Path) -> None:
    def ignore(folder, names):
        return [n for n in names if n in SKIP or n.endswith(".pyc")]
    shutil.copytree(ROOT, dst, ignore=ignore, dirs_exist_ok=True)


def run_one(m: Mutation, scratch: Path, pristine: Path) -> tuple[bool, str]:
    """(caught, detail) for one mutation applied in ``scratch`` (a copy of ``pristine``)."""
    target = scratch / m.path
    original = (pristine / m.path).read_text()
    if original.count(m.old) != 1:
        return False, f"the text to replace occurs {original.count(m.old)} times in {m.path} (update this mutation)"
    target.write_text(original.replace(m.old, m.new))
    try:
        compile(target.read_text(), str(target), "exec")
        env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONDONTWRITEBYTECODE": "1", **dict(m.env)}
        cmd = [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", *m.tests]
        out = subprocess.run(cmd, cwd=scratch, env=env, capture_output=True, text=True)
    except SyntaxError as exc:
        return False, f"the mutated file does not compile ({exc.msg}); fix the mutation"
    finally:
        target.write_text(original)
    failed = [ln.split(" - ")[0].replace("FAILED ", "") for ln in out.stdout.splitlines() if ln.startswith("FAILED")]
    if out.returncode == 1 and failed:
        return True, failed[0]
    if out.returncode == 0:
        return False, "every selected test passed"
    return False, f"pytest exited {out.returncode} without a failing test:\n" + out.stdout[-800:] + out.stderr[-800:]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--list", action="store_true", help="list the mutations and exit")
    p.add_argument("--only", default="", help="comma-separated mutation names")
    ns = p.parse_args(argv)
    chosen = MUTATIONS
    if ns.only:
        names = {n.strip() for n in ns.only.split(",") if n.strip()}
        unknown = names - {m.name for m in MUTATIONS}
        if unknown:
            print(f"--only: unknown mutation(s) {', '.join(sorted(unknown))}; see --list", file=sys.stderr)
            return 2
        chosen = tuple(m for m in MUTATIONS if m.name in names)
    if ns.list:
        for m in chosen:
            print(f"{m.name:30s} {m.path:24s} {m.what}")
        return 0
    caught = 0
    with tempfile.TemporaryDirectory(prefix="hp_hr-mutations-") as tmp:
        scratch = Path(tmp) / "tree"
        copy_tree(scratch)
        for m in chosen:
            t0 = time.perf_counter()
            ok, detail = run_one(m, scratch, ROOT)
            caught += ok
            print(f"{'caught' if ok else 'MISSED':6s}  {m.name:30s} {time.perf_counter() - t0:5.1f} s  {m.what}"
                  f"  -> {detail}", flush=True)
    print(f"caught {caught} of {len(chosen)}")
    return 0 if caught == len(chosen) else 1


if __name__ == "__main__":
    sys.exit(main())
