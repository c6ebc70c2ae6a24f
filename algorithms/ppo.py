"""PPO and its HP/HR variants: ``ppo``, ``h-ppo`` (HP + HR) and ``pbrs-ppo`` (HR only).

Alg. 2 of the paper is written for A2C; its closing note extends the hooks "analogously to PPO".
This file is Alg. 2 with PPO's update in place of A2C's (Schulman et al. 2017):

    for update = 1 .. U:                                    (U = budget / (num_envs * T))
        lr <- lr0 * (1 - (update - 1) / U)                  learning-rate annealing (not in Alg. 2)
        collect a T-step rollout from num_envs envs:
            Alg. 2 l.4   sample a ~ pi'(.|s) = pi_theta(.|s) tilted by e^(beta_t HP)   (logits + beta_t HP)
                         store log pi_theta(a|s) (not log pi': the loss is unchanged) and V(s)
            Alg. 2 l.5   s', r, terminated, truncated <- env.step(a)
            Alg. 2 l.6   r' = r + lambda dPhi, dPhi = gamma Phi(s') - Phi(s); the rollout keeps (s, a, r', s', terminated)
        Alg. 2 l.7   advantages A' and returns G on r' by GAE(gamma, gae_lambda); at a time limit the
                     episode is *not* terminal: bootstrap from V(real final observation)
        HP memory    feed the TD errors delta_t = r'_t + gamma V(s_{t+1})(1 - terminated_t) - V(s_t)
        for epoch = 1 .. 4, for each minibatch of 64:
            Alg. 2 l.8   clipped surrogate on the normalised A', ratio pi_theta / pi_theta_old
            Alg. 2 l.9   clipped value loss (V - G)^2; entropy bonus
            Alg. 2 l.10  one Adam step on the sum, global grad-norm clipped to 0.5

Line numbers of Alg. 2 count its Input line as l.1 and skip its comment line (README, "Deviations
and readings": Alg. 1 / Alg. 2 line numbers).

Readings (README, "Deviations and readings"): "2048 steps per update" with 16 envs is 2048
transitions in total, T = 128 per env, 32 minibatches of 64; advantages are normalised per minibatch;
beta_t is annealed over the steps the whole updates cover, so it is exactly 0 at the last one.
Sampling from pi' while the ratio uses pi_theta makes the data slightly off-policy while beta_t > 0;
the mean KL(pi' || pi_theta) of each rollout is logged (``kl_biased_vs_base``) and vanishes as
beta_t -> 0 (Lemma 2's annealing).  danda's A_hat is the memory's mean TD error of (s, a)
(``--danda td``) or the policy's own soft advantage (``--danda soft``).

Continuous actions: a diagonal Gaussian with a state-independent log-std; HP picks one of K
candidates from pi_theta with probabilities softmax(beta_t HP(s, a_k)) (hp_hr/sir.py).  The l.4 step
is ``hp_hr.step.sample_action``, the one A2C calls too; the rollout's storage and GAE are
``runkeeper/rollout.py``'s, shared with A2C (and GAE with RND-PPO).

Run-keeping (``runkeeper.Keeper``: run folder, evaluation, checkpoints at update ends and on
SIGTERM/SIGINT, resumption, the non-finite guard, the audit trail of Sec. III-D) appears in the
loop as one-line calls marked "not in Alg. 2".
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn

from hp_hr.hooks import PriorHook
from hp_hr.potential import next_potential, shaped_reward, vector_phi
from hp_hr.schedules import beta_schedule
from hp_hr.step import sample_action
from runkeeper.cli import CommonArgs, UsageError, arg
from runkeeper.envs import env_action, make_vector_env, obs_tensor
from runkeeper.keeper import RUN_FAILURES, Keeper
from runkeeper.networks import ActorCritic
from runkeeper.rollout import Rollout, gae, td_errors
from runkeeper.seeding import seed_everything


@dataclass
class Args(CommonArgs):
    num_envs: int = arg(16, "parallel envs (Sec. IV-D)")
    steps_per_update: int = arg(2048, "transitions per update over all envs (T = this / num_envs = 128)")
    update_epochs: int = arg(4, "PPO epochs per update (Sec. IV-D)")
    minibatch_size: int = arg(64, "minibatch size (Sec. IV-D)")
    learning_rate: float = arg(3e-4, "Adam learning rate (Sec. IV-D), annealed linearly to 0")
    anneal_lr: bool = arg(True, "anneal the learning rate linearly to 0 over the updates (not in the paper)")
    adam_eps: float = arg(1e-5, "Adam epsilon (not in the paper; the usual PPO value)")
    gamma: float = arg(0.99, "discount factor (also the gamma of the shaping term)")
    gae_lambda: float = arg(0.95, "GAE lambda (Sec. IV-D)")
    clip_coef: float = arg(0.2, "PPO clip range of the ratio (and of the value change)")
    clip_vloss: bool = arg(True, "clip the value loss around the old values")
    norm_adv: bool = arg(True, "normalise the advantages within each minibatch")
    ent_coef: float = arg(0.01, "entropy bonus coefficient (Sec. IV-D)")
    vf_coef: float = arg(0.5, "value-loss coefficient (Sec. IV-D)")
    max_grad_norm: float = arg(0.5, "global gradient-norm clip (Sec. IV-D)")
    hp_candidates: int = arg(16, "continuous actions only: K candidates for the HP resampling")
    danda: str = arg("td", "danda's A_hat: 'td' (the memory's mean TD error of (s, a)) or 'soft' (log pi + H(pi))")


METRICS = ("policy_loss", "value_loss", "entropy", "approx_kl", "clip_frac", "explained_variance",
           "kl_biased_vs_base", "beta", "learning_rate")


def validate(args: Args, task) -> None:
    """Bad arguments -> UsageError (run.py prints one line and exits 2)."""
    if args.num_envs < 1:
        raise UsageError(f"--num-envs: must be >= 1, got {args.num_envs}")
    if args.steps_per_update % args.num_envs or args.steps_per_update < args.num_envs:
        raise UsageError(f"--steps-per-update: must be a positive multiple of --num-envs ({args.num_envs}),"
                         f" got {args.steps_per_update}")
    if args.total_steps < args.steps_per_update:
        raise UsageError(f"--total-steps: {args.total_steps} is less than one update of --steps-per-update"
                         f" {args.steps_per_update} transitions; raise it or lower --steps-per-update")
    if args.minibatch_size < 1 or args.update_epochs < 1:
        raise UsageError("--minibatch-size/--update-epochs: must be >= 1")
    if args.minibatch_size > args.steps_per_update:
        raise UsageError(f"--minibatch-size: {args.minibatch_size} is larger than the batch of --steps-per-update"
                         f" {args.steps_per_update}; lower it")
    if task.action == "continuous" and args.beta0 > 0 and args.hp_candidates < 2:
        raise UsageError(f"--hp-candidates: the HP resampling needs K >= 2 candidates, got {args.hp_candidates}")
    if args.danda not in ("td", "soft"):
        raise UsageError(f"--danda: expected 'td' or 'soft', got {args.danda!r}")


# ---------------------------------------------------------------------------------------------
# Alg. 2 l.8-9 in PPO's form: unchanged by HP -- the log-probabilities are pi_theta's own
# ---------------------------------------------------------------------------------------------

def policy_loss(new_logp: torch.Tensor, old_logp: torch.Tensor, adv: torch.Tensor, clip: float,
                norm_adv: bool = True) -> tuple[torch.Tensor, dict]:
    """PPO's clipped surrogate, -E[min(rho A, clip(rho, 1 -+ clip) A)], rho = pi_theta / pi_theta_old.

    Also returns the approximate KL(old || new) (the estimator E[(rho - 1) - log rho]) and the
    fraction of samples whose ratio was clipped.
    """
    if norm_adv and adv.numel() > 1:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    log_ratio = new_logp - old_logp
    ratio = log_ratio.exp()
    loss = -torch.min(ratio * adv, torch.clamp(ratio, 1.0 - clip, 1.0 + clip) * adv).mean()
    with torch.no_grad():
        approx_kl = ((ratio - 1.0) - log_ratio).mean()
        clip_frac = ((ratio - 1.0).abs() > clip).float().mean()
    return loss, {"approx_kl": float(approx_kl), "clip_frac": float(clip_frac)}


def value_loss(new_v: torch.Tensor, old_v: torch.Tensor, returns: torch.Tensor, clip: float,
               clipped: bool = True) -> torch.Tensor:
    """L_V = E[(V - G)^2] (Alg. 2 l.9, no factor 1/2: the paper's value-loss coef 0.5 multiplies this),
    or with clipping E[max((V - G)^2, (V_old + clip(V - V_old) - G)^2)]."""
    unclipped = (new_v - returns) ** 2
    if not clipped:
        return unclipped.mean()
    v_clip = old_v + torch.clamp(new_v - old_v, -clip, clip)
    return torch.max(unclipped, (v_clip - returns) ** 2).mean()


# ---------------------------------------------------------------------------------------------
# Training
# ---------------------------------------------------------------------------------------------

def train(args: Args, task) -> dict:
    seed_everything(args.seed)
    device = torch.device(args.device)
    n, T = args.num_envs, args.steps_per_update // args.num_envs
    batch = n * T
    num_updates = args.total_steps // batch          # the budget is used in whole updates ...
    budget = num_updates * batch                     # ... so beta_t reaches 0 at the last update's last step

    envs = make_vector_env(task, n, args.seed, train=True, alpha=args.alpha_v)
    obs_space, act_space = envs.single_observation_space, envs.single_action_space
    agent = ActorCritic(obs_space, act_space, task.network).to(device)
    # fused: Adam's update for all parameters in one kernel (the same rule; its step costs ~1/3 on the CPU)
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=args.adam_eps, fused=True)
    # the HP hook exists only when the prior is on: with beta0 = 0 nothing of it runs (docs/design.md §1)
    hook = PriorHook(args, obs_space, act_space, device=str(device)) if args.beta0 > 0 else None

    # the rollout's storage [T, N, ...], and with the prior what the HP memory needs besides delta
    rollout = Rollout(T, n, obs_space, act_space, device, memory=hook is not None)

    # not in Alg. 2: run folder, evaluation, checkpoints, the non-finite guard, the audit trail
    keeper = Keeper(args, task, envs, {"agent": agent, "optimizer": optimizer, "hook": hook}, METRICS, hook=hook,
                    candidates=0 if agent.discrete else args.hp_candidates)
    policy = agent.greedy(act_space, device)         # evaluation: argmax / the mean action, no prior
    keeper.run.start()
    global_step = 0
    try:
        if keeper.resuming:                          # not in Alg. 2: continue from checkpoint.pt
            state = keeper.resume()
            obs, info, phi_s, global_step, first = (state[k] for k in ("obs", "info", "phi_s", "step", "update"))
            first += 1
        else:
            obs, info = envs.reset(seed=args.seed)
            phi_s = vector_phi(info, n)              # Phi of the current observations
            keeper.maybe_evaluate(0, policy, beta_schedule(args.beta0, 0, budget, args.beta_anneal))
            first = 1
        psi_s = info.get("psi")                      # the predicates of the current observations (audit)

        # Alg. 2 l.2: repeat, one PPO update per rollout, until the budget is spent
        for update in range(first, num_updates + 1):
            # not in Alg. 2: PPO's learning-rate annealing
            lr = args.learning_rate * (1.0 - (update - 1) / num_updates) if args.anneal_lr else args.learning_rate
            optimizer.param_groups[0]["lr"] = lr
            kl_sum, beta_t = 0.0, 0.0                # kl_sum: the rollout's sum of kl_biased_vs_base

            # ---- collect a T-step rollout ------------------------------------------------------
            for t in range(T):
                global_step += n
                beta_t = beta_schedule(args.beta0, global_step, budget, args.beta_anneal)
                obs_t = obs_tensor(obs, device)
                with torch.no_grad():
                    head, value = agent(obs_t)
                    # Alg. 2 l.4: a ~ pi' ∝ pi_theta e^(beta_t HP) (logits + beta_t HP; continuous: the SIR
                    # pick of K candidates), keeping log pi_theta(a|s): the loss is unchanged; audited (Sec. III-D)
                    action, logp, kl_biased_vs_base = sample_action(agent, head, hook, beta_t, obs, info, phi_s,
                                                                    keeper.audit, global_step, args)
                kl_sum += kl_biased_vs_base                  # a tensor under the prior: read out once per rollout

                # Alg. 2 l.5: step the envs
                next_obs, reward, terminated, truncated, info = envs.step(env_action(action, act_space))
                keeper.check(global_step, observation=next_obs, reward=reward)   # not in Alg. 2: the guard
                keeper.track(reward, terminated, truncated, global_step, info)

                # Alg. 2 l.6: potential-based shaping r' = r + lambda dPhi, dPhi = gamma Phi(s') - Phi(s)
                phi_next = next_potential(info, terminated, truncated)
                r_shaped = shaped_reward(reward, phi_s, phi_next, args.gamma, args.lam)
                keeper.audit.reward(global_step, reward, r_shaped, psi_s, info, terminated, truncated)  # Sec. III-D
                # keep (s, a, log pi_theta(a|s), V(s), r', terminated, truncated); at a time limit the target
                # bootstraps V(real final observation)
                rollout.store(t, obs_t, action, logp, value, r_shaped, terminated, truncated, next_obs, info, agent)
                if hook is not None:                 # the HP memory's inputs besides delta
                    rollout.remember(obs, action, reward, phi_s, phi_next, info, terminated, truncated)

                obs, phi_s, psi_s = next_obs, vector_phi(info, n), info.get("psi")
                keeper.maybe_evaluate(global_step, policy, beta_t)       # not in Alg. 2: evaluation
                if keeper.should_stop:
                    break
            if keeper.should_stop:
                break                                 # early stop (Sec. V-C): no update on a partial rollout

            # ---- Alg. 2 l.7: returns and advantages on r' (GAE), bootstrapping at time limits ----
            with torch.no_grad():
                last_v = agent.value(obs_tensor(obs, device))
            next_values = rollout.next_values(last_v)      # V(real s_{t+1}): V(final obs) at time limits
            advantages, returns = gae(rollout.rew, rollout.val, next_values, rollout.term, rollout.trunc, args.gamma,
                                      args.gae_lambda)

            # HP memory: the rollout's TD errors delta_t = r'_t + gamma V(s_{t+1})(1 - terminated) - V(s_t)
            if hook is not None:
                delta = td_errors(rollout.rew, rollout.val, next_values, rollout.term, args.gamma)
                hook.observe(*rollout.memory_batch(delta))

            # ---- the PPO update (Alg. 2 l.8-10), unchanged by HP ---------------------------------
            f_obs = rollout.obs.reshape((batch,) + obs_space.shape)
            f_act = rollout.act.reshape((batch,) + act_space.shape)
            f_logp, f_adv, f_ret, f_val = (x.reshape(-1) for x in (rollout.logp, advantages, returns, rollout.val))
            stats = {"policy_loss": [], "value_loss": [], "entropy": [], "approx_kl": [], "clip_frac": []}
            for _ in range(args.update_epochs):
                perm = torch.randperm(batch, device=device)
                for start in range(0, batch, args.minibatch_size):
                    idx = perm[start:start + args.minibatch_size]
                    head, new_v = agent(f_obs[idx])
                    dist = agent.dist(head)
                    # Alg. 2 l.8 (PPO form): clipped surrogate with the ratio pi_theta / pi_theta_old
                    pg_loss, info_pg = policy_loss(dist.log_prob(f_act[idx]), f_logp[idx], f_adv[idx],
                                                   args.clip_coef, args.norm_adv)
                    # Alg. 2 l.9: value loss towards the returns on r' (clipped around the old values)
                    v_loss = value_loss(new_v, f_val[idx], f_ret[idx], args.clip_coef, args.clip_vloss)
                    entropy = dist.entropy().mean()
                    # Alg. 2 l.10: one gradient step on the combined loss (shared network, one Adam)
                    loss = pg_loss - args.ent_coef * entropy + args.vf_coef * v_loss
                    optimizer.zero_grad()
                    loss.backward()
                    grad_norm = nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
                    keeper.check(global_step, loss=loss, gradient_norm=grad_norm)   # not in Alg. 2: the guard
                    optimizer.step()
                    for key, val in (("policy_loss", pg_loss.item()), ("value_loss", v_loss.item()),
                                     ("entropy", entropy.item()), *info_pg.items()):
                        stats[key].append(val)

            # not in Alg. 2: the update's metrics, the parameters' guard, a checkpoint when due
            var_ret = f_ret.var()
            explained = float(1 - (f_ret - f_val).var() / var_ret) if var_ret > 0 else float("nan")
            keeper.log(global_step, **{k: float(np.mean(v)) for k, v in stats.items()}, explained_variance=explained,
                       kl_biased_vs_base=float(kl_sum) / T, beta=beta_t, learning_rate=lr)
            keeper.check_parameters(global_step)
            keeper.maybe_save(global_step, update=update, obs=obs, info=info, phi_s=phi_s)
        summary = keeper.finish(global_step, policy)  # not in Alg. 2: the final policy's evaluation
    except RUN_FAILURES as exc:                  # not in Alg. 2: stop, mark the run failed
        summary = keeper.fail(exc, global_step)
    finally:
        keeper.close()
        envs.close()
    return summary
