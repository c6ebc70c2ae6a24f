"""RND-PPO: PPO with a Random Network Distillation exploration bonus (Burda et al. 2018), ``rnd-ppo``.

The exploration baseline of Sec. IV-B/IV-D.  It has no HP and no HR (beta0 = lambda = 0).

    target f (fixed, random) and predictor f_hat (trained): MLP [256, 256] -> 128-dim embedding
    for update = 1 .. U:
        lr <- lr0 * (1 - (update - 1) / U)
        collect a T-step rollout from pi_theta (as PPO; keep the real s' of every transition)
        update the running mean/std of observations with the rollout's s'; x = clip((s' - mu) / sd, -5, 5)
        intrinsic reward  i_t = mean_j (f_hat(x)_j - f(x)_j)^2            (prediction error: high when new)
        normalise         i_t <- i_t / std of the running discounted intrinsic return
        two value heads   V_E (extrinsic, episodic: cut at termination, bootstrapped at time limits) and
                          V_I (intrinsic, non-episodic: the intrinsic GAE runs across episode ends as one
                          stream, from the final state on to the next episode's first observation)
        advantages        A = A_E + c_t * A_I,  c_t = 0.25 annealed to 0 over the last 25% of the budget
        PPO epochs on A; value loss on both heads; predictor loss E[(f_hat(x) - f(x))^2] in the same step

Readings (README, "Deviations and readings": RND-PPO): one network with two value heads (as Burda
et al.); the extrinsic discount is the paper's 0.99 and so is the intrinsic one; the predictor trains
on every sample of each minibatch; observation statistics start from the first rollout (no random
warm-up rollout).  GAE is ``runkeeper/rollout.py``'s, the one A2C and PPO use; PPO's clipped losses
and the hyperparameters of Sec. IV-D are those of ``algorithms/ppo.py``, repeated here so that this
file reads on its own.

Run-keeping (``runkeeper.Keeper``) appears in the loop as one-line calls marked "not in RND-PPO".
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn

from hp_hr.prior import RunningNorm
from hp_hr.schedules import rnd_weight_schedule
from runkeeper.cli import CommonArgs, UsageError, arg
from runkeeper.envs import env_action, make_vector_env, obs_tensor, real_next_obs
from runkeeper.keeper import RUN_FAILURES, Keeper
from runkeeper.networks import ActorCritic, layer_init
from runkeeper.rollout import gae
from runkeeper.seeding import seed_everything


@dataclass
class Args(CommonArgs):
    num_envs: int = arg(16, "parallel envs (Sec. IV-D, as PPO)")
    steps_per_update: int = arg(2048, "transitions per update over all envs (T = this / num_envs = 128)")
    update_epochs: int = arg(4, "PPO epochs per update")
    minibatch_size: int = arg(64, "minibatch size")
    learning_rate: float = arg(3e-4, "Adam learning rate, annealed linearly to 0")
    anneal_lr: bool = arg(True, "anneal the learning rate linearly to 0 over the updates")
    adam_eps: float = arg(1e-5, "Adam epsilon")
    gamma: float = arg(0.99, "discount factor of the extrinsic return")
    gae_lambda: float = arg(0.95, "GAE lambda")
    clip_coef: float = arg(0.2, "PPO clip range of the ratio (and of the value change)")
    clip_vloss: bool = arg(True, "clip the value losses around the old values")
    norm_adv: bool = arg(True, "normalise the advantages within each minibatch")
    ent_coef: float = arg(0.01, "entropy bonus coefficient")
    vf_coef: float = arg(0.5, "value-loss coefficient (both heads)")
    max_grad_norm: float = arg(0.5, "global gradient-norm clip")
    int_coef: float = arg(0.25, "intrinsic-reward weight c (annealed to 0 over the last 25%% of the budget)")
    int_anneal: float = arg(0.25, "fraction of the budget over which the intrinsic weight goes to 0")
    int_gamma: float = arg(0.99, "discount of the intrinsic return")
    rnd_embed: int = arg(128, "RND embedding size (Sec. IV-D)")
    obs_clip: float = arg(5.0, "clip of the normalised RND input")


METRICS = ("policy_loss", "value_loss", "value_loss_int", "rnd_loss", "entropy", "approx_kl", "clip_frac",
           "explained_variance", "intrinsic_reward", "int_weight", "learning_rate")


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


# ---------------------------------------------------------------------------------------------
# Random Network Distillation
# ---------------------------------------------------------------------------------------------

def rnd_mlp(in_dim: int, out_dim: int) -> nn.Sequential:
    return nn.Sequential(layer_init(nn.Linear(in_dim, 256)), nn.ReLU(), layer_init(nn.Linear(256, 256)), nn.ReLU(),
                         layer_init(nn.Linear(256, out_dim)))


class RND(nn.Module):
    """A fixed random target and a trained predictor; ``forward`` gives the per-sample error."""

    def __init__(self, obs_dim: int, embed: int = 128, obs_clip: float = 5.0):
        super().__init__()
        self.target = rnd_mlp(obs_dim, embed)
        self.predictor = rnd_mlp(obs_dim, embed)
        for p in self.target.parameters():
            p.requires_grad_(False)
        self.obs_norm = RunningNorm(obs_dim)         # running mean / variance of the RND input
        self.obs_clip = obs_clip

    def normalise(self, obs: torch.Tensor) -> torch.Tensor:
        x = obs.reshape(obs.shape[0], -1).float()
        mu = torch.as_tensor(self.obs_norm.mean, dtype=torch.float32, device=x.device)
        sd = torch.as_tensor(self.obs_norm.std, dtype=torch.float32, device=x.device)
        return torch.clamp((x - mu) / sd, -self.obs_clip, self.obs_clip)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Prediction error mean_j (f_hat(x)_j - f(x)_j)^2 for normalised inputs ``x`` ``[B, obs_dim]``."""
        return ((self.predictor(x) - self.target(x)) ** 2).mean(-1)


# ---------------------------------------------------------------------------------------------
# PPO's losses (as in algorithms/ppo.py)
# ---------------------------------------------------------------------------------------------

def policy_loss(new_logp, old_logp, adv, clip: float, norm_adv: bool = True):
    """The clipped surrogate; also the approximate KL(old || new) and the clipped fraction."""
    if norm_adv and adv.numel() > 1:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    log_ratio = new_logp - old_logp
    ratio = log_ratio.exp()
    loss = -torch.min(ratio * adv, torch.clamp(ratio, 1.0 - clip, 1.0 + clip) * adv).mean()
    with torch.no_grad():
        approx_kl = ((ratio - 1.0) - log_ratio).mean()
        clip_frac = ((ratio - 1.0).abs() > clip).float().mean()
    return loss, {"approx_kl": float(approx_kl), "clip_frac": float(clip_frac)}


def value_loss(new_v, old_v, returns, clip: float, clipped: bool = True):
    """E[(V - G)^2], or with clipping E[max((V - G)^2, (V_old + clip(V - V_old) - G)^2)]."""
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
    num_updates = args.total_steps // batch
    budget = num_updates * batch                       # the steps actually taken: the weight reaches 0 there

    envs = make_vector_env(task, n, args.seed, train=True, alpha=args.alpha_v)
    obs_space, act_space = envs.single_observation_space, envs.single_action_space
    agent = ActorCritic(obs_space, act_space, task.network, value_heads=2).to(device)   # [V_E, V_I]
    rnd = RND(int(np.prod(obs_space.shape)), args.rnd_embed, args.obs_clip).to(device)
    params = list(agent.parameters()) + list(rnd.predictor.parameters())
    optimizer = torch.optim.Adam(params, lr=args.learning_rate, eps=args.adam_eps, fused=True)
    ret_norm = RunningNorm(1)                          # running variance of the discounted intrinsic return
    int_return = np.zeros(n)                           # the per-env discounted intrinsic return so far

    obs_dtype = torch.uint8 if obs_space.dtype == np.uint8 else torch.float32
    b_obs, b_next = (torch.zeros((T, n) + obs_space.shape, dtype=obs_dtype, device=device) for _ in range(2))
    b_act = torch.zeros((T, n) + act_space.shape, dtype=torch.long if agent.discrete else torch.float32, device=device)
    b_logp, b_rew = (torch.zeros((T, n), device=device) for _ in range(2))
    b_val, b_nextv = (torch.zeros((T, n, 2), device=device) for _ in range(2))
    b_term, b_trunc = (torch.zeros((T, n), dtype=torch.bool, device=device) for _ in range(2))

    # not in RND-PPO: run folder, evaluation, checkpoints, the non-finite guard (no prior, no shaping: no audit)
    keeper = Keeper(args, task, envs, {"agent": agent, "optimizer": optimizer, "rnd": rnd,
                                       "rnd_obs_norm": rnd.obs_norm, "int_return_norm": ret_norm}, METRICS)
    policy = agent.greedy(act_space, device)
    keeper.run.start()
    global_step = 0
    try:
        if keeper.resuming:                            # not in RND-PPO: continue from checkpoint.pt
            state = keeper.resume()
            obs, global_step, first, int_return = (state[k] for k in ("obs", "step", "update", "int_return"))
            first += 1
        else:
            obs, info = envs.reset(seed=args.seed)
            keeper.maybe_evaluate(0, policy, 0.0)
            first = 1

        for update in range(first, num_updates + 1):
            lr = args.learning_rate * (1.0 - (update - 1) / num_updates) if args.anneal_lr else args.learning_rate
            optimizer.param_groups[0]["lr"] = lr

            # ---- collect a T-step rollout from pi_theta ----------------------------------------
            for t in range(T):
                global_step += n
                obs_t = obs_tensor(obs, device)
                with torch.no_grad():
                    head, value = agent(obs_t)
                    dist = agent.dist(head)
                    action = dist.sample()
                    logp = dist.log_prob(action)
                b_obs[t], b_act[t], b_logp[t], b_val[t] = obs_t, action, logp, value
                next_obs, reward, terminated, truncated, info = envs.step(env_action(action, act_space))
                done = np.logical_or(terminated, truncated)
                keeper.check(global_step, observation=next_obs, reward=reward)   # not in RND-PPO: the guard
                keeper.track(reward, terminated, truncated, global_step, info)
                b_rew[t] = torch.as_tensor(reward, dtype=torch.float32, device=device)
                b_term[t] = torch.as_tensor(terminated, device=device)
                b_trunc[t] = torch.as_tensor(truncated, device=device)
                # the real s' of every transition: the RND input, and V_E(real final obs) at a time limit
                real = obs_tensor(real_next_obs(next_obs, info, done), device)
                b_next[t] = real
                if truncated.any():
                    mask = torch.as_tensor(truncated, device=device)
                    with torch.no_grad():
                        b_nextv[t, mask] = agent.value(real[mask])
                obs = next_obs
                keeper.maybe_evaluate(global_step, policy, 0.0)     # not in RND-PPO: evaluation
                if keeper.should_stop:
                    break
            if keeper.should_stop:
                break

            # ---- the intrinsic reward: prediction error on the normalised s', over a running std
            flat_next = b_next.reshape(batch, -1)
            rnd.obs_norm.update(flat_next.float().cpu().numpy())
            with torch.no_grad():
                int_raw = rnd(rnd.normalise(flat_next)).reshape(T, n)
            raw_np = int_raw.cpu().numpy().astype(np.float64)
            disc = np.zeros((T, n))
            for t in range(T):                          # the discounted intrinsic return, per env, never reset
                int_return = int_return * args.int_gamma + raw_np[t]
                disc[t] = int_return
            ret_norm.update(disc.reshape(-1, 1))
            int_rew = int_raw / float(np.sqrt(ret_norm.var[0] + 1e-8))

            # ---- returns and advantages: extrinsic (episodic) and intrinsic (non-episodic) ------
            with torch.no_grad():
                last_v = agent.value(obs_tensor(obs, device))
            next_values = torch.cat([b_val[1:], last_v[None]])           # V of the next observation in the stream
            # extrinsic (episodic): bootstrap V_E(real final obs) at time limits, cut at termination
            next_ve = torch.where(b_trunc, b_nextv[..., 0], next_values[..., 0])
            adv_e, ret_e = gae(b_rew, b_val[..., 0], next_ve, b_term, b_trunc, args.gamma, args.gae_lambda)
            # intrinsic (non-episodic, Burda et al.): one stream across episode ends -- no terminal, no cut;
            # after an episode ends, the next state of the stream is the next episode's first observation
            never = torch.zeros_like(b_term)
            adv_i, ret_i = gae(int_rew, b_val[..., 1], next_values[..., 1], never, never, args.int_gamma,
                               args.gae_lambda)
            int_weight = rnd_weight_schedule(args.int_coef, global_step, budget, args.int_anneal)
            advantages = adv_e + int_weight * adv_i

            # ---- the PPO update with two value heads and the predictor's distillation loss -----
            f_obs = b_obs.reshape((batch,) + obs_space.shape)
            f_next = rnd.normalise(flat_next)
            f_act = b_act.reshape((batch,) + act_space.shape)
            f_logp, f_adv = b_logp.reshape(-1), advantages.reshape(-1)
            f_ret = torch.stack([ret_e, ret_i], -1).reshape(batch, 2)
            f_val = b_val.reshape(batch, 2)
            stats = {k: [] for k in ("policy_loss", "value_loss", "value_loss_int", "rnd_loss", "entropy",
                                     "approx_kl", "clip_frac")}
            for _ in range(args.update_epochs):
                perm = torch.randperm(batch, device=device)
                for start in range(0, batch, args.minibatch_size):
                    idx = perm[start:start + args.minibatch_size]
                    head, new_v = agent(f_obs[idx])
                    dist = agent.dist(head)
                    pg_loss, info_pg = policy_loss(dist.log_prob(f_act[idx]), f_logp[idx], f_adv[idx],
                                                   args.clip_coef, args.norm_adv)
                    v_e = value_loss(new_v[:, 0], f_val[idx, 0], f_ret[idx, 0], args.clip_coef, args.clip_vloss)
                    v_i = value_loss(new_v[:, 1], f_val[idx, 1], f_ret[idx, 1], args.clip_coef, args.clip_vloss)
                    rnd_loss = rnd(f_next[idx]).mean()
                    entropy = dist.entropy().mean()
                    loss = pg_loss - args.ent_coef * entropy + args.vf_coef * (v_e + v_i) + rnd_loss
                    optimizer.zero_grad()
                    loss.backward()
                    grad_norm = nn.utils.clip_grad_norm_(params, args.max_grad_norm)
                    keeper.check(global_step, loss=loss, gradient_norm=grad_norm)   # not in RND-PPO: the guard
                    optimizer.step()
                    for key, val in (("policy_loss", pg_loss.item()), ("value_loss", v_e.item()),
                                     ("value_loss_int", v_i.item()), ("rnd_loss", rnd_loss.item()),
                                     ("entropy", entropy.item()), *info_pg.items()):
                        stats[key].append(val)

            # not in RND-PPO: the update's metrics, the parameters' guard, a checkpoint when due
            var_ret = f_ret[:, 0].var()
            explained = float(1 - (f_ret[:, 0] - f_val[:, 0]).var() / var_ret) if var_ret > 0 else float("nan")
            keeper.log(global_step, **{k: float(np.mean(v)) for k, v in stats.items()}, explained_variance=explained,
                       intrinsic_reward=float(int_raw.mean()), int_weight=int_weight, learning_rate=lr)
            keeper.check_parameters(global_step)
            keeper.maybe_save(global_step, update=update, obs=obs, info=info, int_return=int_return.copy())
        summary = keeper.finish(global_step, policy)   # not in RND-PPO: the final policy's evaluation
    except RUN_FAILURES as exc:                   # not in RND-PPO: stop, mark the run failed
        summary = keeper.fail(exc, global_step)
    finally:
        keeper.close()
        envs.close()
    return summary
