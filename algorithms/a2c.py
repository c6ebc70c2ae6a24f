"""A2C and H-A2C (A2C with HP/HR): ``a2c`` and ``h-a2c``, following Alg. 2 of the paper line by line.

    repeat until the budget is spent:
        collect a T-step rollout (T = 5) from 8 envs:
            Alg. 2 l.4   sample a ~ pi'(.|s) = pi_theta(.|s) tilted by e^(beta_t HP)     (logits + beta_t HP)
            Alg. 2 l.5   s', r, terminated, truncated <- env.step(a)
            Alg. 2 l.6   r' = r + lambda dPhi, dPhi = gamma Phi(s') - Phi(s); the rollout keeps (s, a, r', s', terminated)
        Alg. 2 l.7   returns G and advantages A' on r' (GAE, gae_lambda = 0.95); a time limit is not
                     terminal: bootstrap from V(real final observation)
        HP memory    feed the TD errors delta_t = r'_t + gamma V(s_{t+1})(1 - terminated_t) - V(s_t)
        Alg. 2 l.8   L_pi = -E[log pi_theta(a|s) A']     (unchanged loss: pi_theta's own log-probs)
        Alg. 2 l.9   L_V  = E[(V(s) - G)^2]
        Alg. 2 l.10  one Adam step on L_pi + 0.5 L_V - 0.01 H(pi_theta), grad-norm clipped to 0.5

Line numbers of Alg. 2 count its Input line as l.1 and skip its comment line (README, "Deviations
and readings": Alg. 1 / Alg. 2 line numbers).

The hyperparameters are Sec. IV-D's; ``Args`` below gives each one with its default (8 envs of
5-step rollouts, Adam).  Readings (README, "Deviations and readings"): one optimiser for the shared
actor-critic network; beta_t annealed over the steps the whole rollouts cover, so it is exactly 0
at the last update; danda's A_hat is the memory's mean TD error of (s, a) (``--danda td``) or the
policy's own soft advantage (``--danda soft``).  Sampling from pi' while the loss uses pi_theta
makes the data slightly off-policy while beta_t > 0; the mean KL(pi' || pi_theta) is logged
(``kl_biased_vs_base``) and vanishes as beta_t -> 0.  Continuous actions: a diagonal Gaussian; HP
picks one of K candidates from pi_theta ∝ exp(beta_t HP) (hp_hr/sir.py).  The l.4 step is
``hp_hr.step.sample_action``, the one PPO calls too; the rollout's storage and GAE are
``runkeeper/rollout.py``'s, shared with PPO.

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
    num_envs: int = arg(8, "parallel envs (Sec. IV-D)")
    num_steps: int = arg(5, "rollout length T per env (Sec. IV-D)")
    learning_rate: float = arg(1e-3, "Adam learning rate, constant (Sec. IV-D)")
    gamma: float = arg(0.99, "discount factor (also the gamma of the shaping term)")
    gae_lambda: float = arg(0.95, "GAE lambda (Sec. IV-D)")
    ent_coef: float = arg(0.01, "entropy bonus coefficient (Sec. IV-D)")
    vf_coef: float = arg(0.5, "value-loss coefficient (Sec. IV-D)")
    max_grad_norm: float = arg(0.5, "global gradient-norm clip (Sec. IV-D)")
    hp_candidates: int = arg(16, "continuous actions only: K candidates for the HP resampling")
    danda: str = arg("td", "danda's A_hat: 'td' (the memory's mean TD error of (s, a)) or 'soft' (log pi + H(pi))")


METRICS = ("policy_loss", "value_loss", "entropy", "explained_variance", "kl_biased_vs_base", "beta")
LOG_EVERY = 2048                                     # agent steps per train.csv row (the means of its updates)


def validate(args: Args, task) -> None:
    """Bad arguments -> UsageError (run.py prints one line and exits 2)."""
    if args.num_envs < 1 or args.num_steps < 1:
        raise UsageError(f"--num-envs/--num-steps: must be >= 1, got {args.num_envs}/{args.num_steps}")
    if args.total_steps < args.num_envs * args.num_steps:
        raise UsageError(f"--total-steps: {args.total_steps} is less than one rollout of"
                         f" {args.num_envs} x {args.num_steps} steps; raise it")
    if task.action == "continuous" and args.beta0 > 0 and args.hp_candidates < 2:
        raise UsageError(f"--hp-candidates: the HP resampling needs K >= 2 candidates, got {args.hp_candidates}")
    if args.danda not in ("td", "soft"):
        raise UsageError(f"--danda: expected 'td' or 'soft', got {args.danda!r}")


def train(args: Args, task) -> dict:
    seed_everything(args.seed)
    device = torch.device(args.device)
    n, T = args.num_envs, args.num_steps
    num_updates = args.total_steps // (n * T)        # the budget is used in whole rollouts ...
    budget = num_updates * n * T                     # ... so beta_t reaches 0 at the last update's last step

    envs = make_vector_env(task, n, args.seed, train=True, alpha=args.alpha_v)
    obs_space, act_space = envs.single_observation_space, envs.single_action_space
    agent = ActorCritic(obs_space, act_space, task.network).to(device)
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, fused=True)   # fused: one kernel, same rule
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
            first, window = first + 1, state["window"]
        else:
            obs, info = envs.reset(seed=args.seed)
            phi_s = vector_phi(info, n)              # Phi of the current observations
            keeper.maybe_evaluate(0, policy, beta_schedule(args.beta0, 0, budget, args.beta_anneal))
            first, window = 1, []                    # window: metrics of the updates since the last log row
        psi_s = info.get("psi")                      # the predicates of the current observations (audit)

        # Alg. 2 l.2: repeat until the budget is spent
        for update in range(first, num_updates + 1):
            kl_sum, beta_t = 0.0, 0.0                # kl_sum: the rollout's sum of kl_biased_vs_base

            # ---- Alg. 2 l.3: collect a T-step rollout ------------------------------------------
            for t in range(T):
                global_step += n
                beta_t = beta_schedule(args.beta0, global_step, budget, args.beta_anneal)
                obs_t = obs_tensor(obs, device)
                with torch.no_grad():
                    head, value = agent(obs_t)
                    # Alg. 2 l.4: a ~ pi' ∝ pi_theta e^(beta_t HP) (logits + beta_t HP; continuous: the SIR
                    # pick of K candidates); the update recomputes pi_theta's own log-probs; audited (Sec. III-D)
                    action, _, kl_biased_vs_base = sample_action(agent, head, hook, beta_t, obs, info, phi_s,
                                                                 keeper.audit, global_step, args, keep_logp=False)
                kl_sum += kl_biased_vs_base                  # a tensor under the prior: read out once per rollout

                # Alg. 2 l.5: step the envs
                next_obs, reward, terminated, truncated, info = envs.step(env_action(action, act_space))
                keeper.check(global_step, observation=next_obs, reward=reward)   # not in Alg. 2: the guard
                keeper.track(reward, terminated, truncated, global_step, info)

                # Alg. 2 l.6: potential-based shaping r' = r + lambda dPhi, dPhi = gamma Phi(s') - Phi(s)
                phi_next = next_potential(info, terminated, truncated)
                r_shaped = shaped_reward(reward, phi_s, phi_next, args.gamma, args.lam)
                keeper.audit.reward(global_step, reward, r_shaped, psi_s, info, terminated, truncated)  # Sec. III-D
                # keep (s, a, V(s), r', terminated, truncated); at a time limit the target bootstraps
                # V(real final observation)
                rollout.store(t, obs_t, action, None, value, r_shaped, terminated, truncated, next_obs, info, agent)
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

            # ---- Alg. 2 l.8-10: the unchanged A2C loss and one gradient step ---------------------
            head, new_v = agent(rollout.obs.reshape((n * T,) + obs_space.shape))
            dist = agent.dist(head)
            logp = dist.log_prob(rollout.act.reshape((n * T,) + act_space.shape))
            # Alg. 2 l.8: L_pi = -E[log pi_theta(a|s) A']
            pg_loss = -(logp * advantages.reshape(-1)).mean()
            # Alg. 2 l.9: L_V = E[(V(s) - G)^2]
            v_loss = ((new_v - returns.reshape(-1)) ** 2).mean()
            entropy = dist.entropy().mean()
            # Alg. 2 l.10: gradient step on actor and critic (one optimiser over the shared network)
            loss = pg_loss + args.vf_coef * v_loss - args.ent_coef * entropy
            optimizer.zero_grad()
            loss.backward()
            grad_norm = nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
            keeper.check(global_step, loss=loss, gradient_norm=grad_norm)   # not in Alg. 2: the guard
            optimizer.step()

            # not in Alg. 2: a train.csv row per ~2048 steps (the means of that window's updates),
            # the parameters' guard, a checkpoint when due
            f_ret, f_val = returns.reshape(-1), rollout.val.reshape(-1)
            var_ret = f_ret.var()
            window.append((pg_loss.item(), v_loss.item(), entropy.item(),
                           float(1 - (f_ret - f_val).var() / var_ret) if var_ret > 0 else float("nan"), float(kl_sum) / T))
            if len(window) * n * T >= LOG_EVERY or update == num_updates:
                means = [float(np.nanmean(c)) if np.isfinite(c).any() else float("nan") for c in np.array(window).T]
                keeper.log(global_step, **dict(zip(METRICS[:5], means)), beta=beta_t)
                window.clear()
            keeper.check_parameters(global_step)
            keeper.maybe_save(global_step, update=update, obs=obs, info=info, phi_s=phi_s, window=list(window))
        summary = keeper.finish(global_step, policy)  # not in Alg. 2: the final policy's evaluation
    except RUN_FAILURES as exc:                  # not in Alg. 2: stop, mark the run failed
        summary = keeper.fail(exc, global_step)
    finally:
        keeper.close()
        envs.close()
    return summary
