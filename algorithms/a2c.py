"""A2C and H-A2C (A2C with HP/HR): ``a2c`` and ``h-a2c``, following Alg. 2 of the paper line by line.

    repeat until the budget is spent:
        collect a T-step rollout (T = 5) from 8 envs:
            Alg. 2 l.4   sample a ~ pi'(.|s) ∝ pi_theta(a|s) exp(beta_t HP(s, a))     (logits + beta_t HP)
            Alg. 2 l.5   s', r, terminated, truncated <- env.step(a)
            Alg. 2 l.6   r' <- r + lambda (gamma Phi(s') - Phi(s)); store (s, a, r', s', terminated)
        Alg. 2 l.7   returns G and advantages A' on r' (GAE, lambda_GAE = 0.95); a time limit is not
                     terminal: bootstrap from V(real final observation)
        HP memory    feed the TD errors delta_t = r'_t + gamma V(s_{t+1})(1 - terminated_t) - V(s_t)
        Alg. 2 l.8   L_pi = -E[log pi_theta(a|s) A']     (unchanged loss: pi_theta's own log-probs)
        Alg. 2 l.9   L_V  = E[(V(s) - G)^2]
        Alg. 2 l.10  one Adam step on L_pi + 0.5 L_V - 0.01 H(pi_theta), grad-norm clipped to 0.5

Line numbers of Alg. 2 count its Input line as l.1 and skip its comment line (as hp_hr does).

Hyperparameters of Sec. IV-D: 8 envs, T = 5, Adam lr 1e-3, gamma 0.99, GAE 0.95, value coef 0.5,
entropy coef 0.01, grad clip 0.5.  The network, GAE, the danda advantage and the continuous HP
resampling are PPO's (``algorithms/ppo.py``); see that file's docstring for the off-policy note and
the continuous-action reading.  So are the checkpoints, resumption, the non-finite guard and the
audit trail (``Keeper``, ``Audit``); a checkpoint is written at the end of a rollout's update.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn

from algorithms.ppo import (ActorCritic, Audit, Keeper, check_room, env_action, gae, greedy_policy, hp_resample,
                            obs_tensor, soft_advantage)
from runkeeper.checkpoint import NonFiniteError
from runkeeper.cli import CommonArgs, UsageError, arg
from runkeeper.envs import final_info_field, make_vector_env, real_next_obs
from hp_hr.potential import next_potential, shaped_reward, vector_phi
from hp_hr.prior import kl_biased_vs_base
from runkeeper.runlog import Run
from hp_hr.schedules import beta_schedule
from runkeeper.seeding import seed_everything


@dataclass
class Args(CommonArgs):
    num_envs: int = arg(8, "parallel envs (Sec. IV-D)")
    num_steps: int = arg(5, "rollout length T per env")
    learning_rate: float = arg(1e-3, "Adam learning rate (constant)")
    gamma: float = arg(0.99, "discount factor (also the gamma of the shaping term)")
    gae_lambda: float = arg(0.95, "GAE lambda")
    ent_coef: float = arg(0.01, "entropy bonus coefficient")
    vf_coef: float = arg(0.5, "value-loss coefficient")
    max_grad_norm: float = arg(0.5, "global gradient-norm clip")
    hp_candidates: int = arg(16, "continuous actions only: K candidates for the HP resampling")
    danda: str = arg("td", "danda's A_hat: 'td' (the memory's mean TD error of (s, a)) or 'soft' (log pi + H(pi))")


METRICS = ("policy_loss", "value_loss", "entropy", "explained_variance", "kl_biased_vs_base", "beta")


def validate(args: Args, task) -> None:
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
    hook = None
    if args.beta0 > 0:
        from hp_hr.hooks import PriorHook
        hook = PriorHook(args, obs_space, act_space, device=str(device))

    # rollout storage [T, N, ...]
    obs_dtype = torch.uint8 if obs_space.dtype == np.uint8 else torch.float32
    b_obs = torch.zeros((T, n) + obs_space.shape, dtype=obs_dtype, device=device)
    b_act = torch.zeros((T, n) + act_space.shape, dtype=torch.long if agent.discrete else torch.float32, device=device)
    b_val, b_rew, b_nextv = (torch.zeros((T, n), device=device) for _ in range(3))
    b_term, b_trunc = (torch.zeros((T, n), dtype=torch.bool, device=device) for _ in range(2))
    m_obs, m_act, m_rew, m_phi, m_phin, m_viol = [], [], [], [], [], []

    # not in Alg. 2: the run folder, the audit trail, checkpoints and the non-finite guard (ppo.py)
    check_room(args, agent, hook)
    run = Run(args, task, metrics=METRICS)
    audit = Audit(args, run, task, envs, hook, candidates=0 if agent.discrete else args.hp_candidates)
    keeper = Keeper(args, run, envs, {"agent": agent, "optimizer": optimizer, "hook": hook}, audit)
    policy = greedy_policy(agent, act_space, device)
    run.start()
    global_step = 0
    try:
        if run.resuming:                              # not in Alg. 2: continue from checkpoint.pt
            state = keeper.resume()
            obs, info, phi_s, global_step, first = (state[k] for k in ("obs", "info", "phi_s", "step", "update"))
            first, window = first + 1, state["window"]
        else:
            obs, info = envs.reset(seed=args.seed)
            phi_s = vector_phi(info, n)               # Phi of the current observations
            run.maybe_evaluate(0, policy, beta_schedule(args.beta0, 0, budget, args.beta_anneal))
            first, window = 1, []                     # window: metrics of the updates since the last log row
        psi_s = info.get("psi")                       # the predicates of the current observations (audit)

        # Alg. 2 l.2: repeat until the budget is spent
        for update in range(first, num_updates + 1):
            kl_sum, beta_t = 0.0, 0.0
            m_obs.clear(); m_act.clear(); m_rew.clear(); m_phi.clear(); m_phin.clear(); m_viol.clear()

            # ---- Alg. 2 l.3: collect a T-step rollout ---------------------------------------
            for t in range(T):
                global_step += n
                beta_t = beta_schedule(args.beta0, global_step, budget, args.beta_anneal)
                obs_t = obs_tensor(obs, device)
                with torch.no_grad():
                    head, value = agent(obs_t)
                    dist = agent.dist(head)
                    # Alg. 2 l.4: sample a ∝ pi_theta(a|s) exp(beta_t HP(s, a)), i.e. from logits + beta_t HP
                    if hook is None:
                        action = dist.sample()
                    elif agent.discrete:
                        # danda's A_hat: the memory's E[delta | s, a] (None), or pi's own soft advantage
                        adv = soft_advantage(head).cpu().numpy() if args.danda == "soft" else None
                        hp, h_hat = hook.scores(obs, adv, info, phi_s)
                        biased = hook.prior.bias_logits(head, hp, beta_t)
                        action = agent.dist(biased).sample()
                        kl_sum += kl_biased_vs_base(head, biased)    # a tensor: read out once per rollout
                        audit.decision(global_step, obs, action, head, h_hat, beta_t)      # Sec. III-D
                    elif beta_t > 0:
                        action, kl, pick, h_hat = hp_resample(dist, obs, hook, info, phi_s, beta_t, args.hp_candidates,
                                                              args.danda)
                        kl_sum += kl
                        audit.decision(global_step, obs, pick, None, h_hat, beta_t)
                    else:
                        action = dist.sample()
                b_obs[t], b_act[t], b_val[t] = obs_t, action, value

                # Alg. 2 l.5: step the envs
                next_obs, reward, terminated, truncated, info = envs.step(env_action(action, act_space))
                done = np.logical_or(terminated, truncated)
                keeper.check(global_step, observation=next_obs, reward=reward)   # not in Alg. 2: the guard
                run.track(reward, terminated, truncated, global_step)

                # Alg. 2 l.6: potential-based shaping r' = r + lambda (gamma Phi(s') - Phi(s)); store
                phi_next = next_potential(info, terminated, truncated)
                r_shaped = shaped_reward(reward, phi_s, phi_next, args.gamma, args.lam)
                audit.reward(global_step, reward, r_shaped, psi_s, info, terminated, truncated)   # Sec. III-D
                b_rew[t] = torch.as_tensor(r_shaped, dtype=torch.float32, device=device)
                b_term[t] = torch.as_tensor(terminated, device=device)
                b_trunc[t] = torch.as_tensor(truncated, device=device)

                # not in Alg. 2: V(real final observation) for the time-limit bootstrap
                if truncated.any():
                    final = real_next_obs(next_obs, info, done)[truncated]
                    with torch.no_grad():
                        b_nextv[t, torch.as_tensor(truncated, device=device)] = agent.value(obs_tensor(final, device))
                if hook is not None:
                    m_obs.append(obs); m_act.append(env_action(action, act_space)); m_rew.append(reward)
                    m_phi.append(phi_s); m_phin.append(phi_next)
                    m_viol.append(final_info_field(info, "violation", done))

                obs, phi_s, psi_s = next_obs, vector_phi(info, n), info.get("psi")
                run.maybe_evaluate(global_step, policy, beta_t)
                if run.should_stop:
                    break
            if run.should_stop:
                break                                   # early stop (Sec. V-C): no update on a partial rollout

            # ---- Alg. 2 l.7: returns and advantages on r' (GAE), bootstrapping at time limits -
            with torch.no_grad():
                last_v = agent.value(obs_tensor(obs, device))
            next_values = torch.cat([b_val[1:], last_v[None]])
            next_values = torch.where(b_trunc, b_nextv, next_values)
            advantages, returns = gae(b_rew, b_val, next_values, b_term, b_trunc, args.gamma, args.gae_lambda)

            # HP memory: the rollout's TD errors delta_t = r'_t + gamma V(s_{t+1})(1 - terminated) - V(s_t)
            if hook is not None:
                delta = b_rew + args.gamma * next_values * (~b_term).float() - b_val
                hook.observe(np.concatenate(m_obs), np.concatenate(m_act), delta.reshape(-1).cpu().numpy(),
                             np.concatenate(m_rew), np.concatenate(m_phi), np.concatenate(m_phin),
                             np.concatenate(m_viol))

            # ---- Alg. 2 l.8-10: the unchanged A2C loss and one gradient step ------------------
            head, new_v = agent(b_obs.reshape((n * T,) + obs_space.shape))
            dist = agent.dist(head)
            logp = dist.log_prob(b_act.reshape((n * T,) + act_space.shape))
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

            # not in Alg. 2: one train.csv row per ~2048 steps, the means of that window's updates
            f_ret, f_val = returns.reshape(-1), b_val.reshape(-1)
            var_ret = f_ret.var()
            window.append((pg_loss.item(), v_loss.item(), entropy.item(),
                           float(1 - (f_ret - f_val).var() / var_ret) if var_ret > 0 else float("nan"), float(kl_sum) / T))
            if len(window) * n * T >= 2048 or update == num_updates:
                means = [float(np.nanmean(c)) if np.isfinite(c).any() else float("nan") for c in np.array(window).T]
                run.log(global_step, **dict(zip(METRICS[:5], means)), beta=beta_t)
                window.clear()
            # not in Alg. 2: finite parameters?  checkpoint when due or on SIGTERM/SIGINT (then stop)
            keeper.after_update(global_step, update=update, obs=obs, info=info, phi_s=phi_s, window=list(window))

        keeper.check_parameters(global_step)
        run.final_evaluate(global_step, policy)       # not in Alg. 2: the final policy's evaluation
        summary = run.finish(global_step)
    except NonFiniteError as exc:                     # not in Alg. 2: stop, mark the run failed
        summary = keeper.fail(exc, global_step)
    finally:
        keeper.close()
        envs.close()
    summary["run_dir"] = str(run.dir)
    return summary
