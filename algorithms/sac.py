"""SAC and H-SAC: soft actor-critic, optionally with the heuristic prior HP and the shaping HR.

The paper gives no separate pseudocode for SAC: Sec. IV-C (the note after Alg. 2) says the hooks
carry over "analogously" -- bias action sampling by exp(beta_t * HP) and compute the targets on the
shaped reward r' -- and Sec. IV-D gives the hyperparameters.  docs/design.md §3 fixes how a prior over a
*continuous* action is sampled: sampling-importance-resampling (SIR) over K candidates.  This file
follows the pseudocode below; each numbered line is marked in the code ("# l.7: ...").

    Input: actor pi_theta (tanh-squashed Gaussian), critics Q1, Q2, target critics Q1', Q2',
           temperature ent_coef, replay D, the prior HP and potential Phi, their strengths beta_t and lambda, gamma
     1  for t = 1 .. budget:
     2      if t <= warm-start:  a ~ Uniform(action box)                       (not in the paper)
     3      elif beta_t == 0:    a ~ pi_theta(.|s)                              (plain SAC)
     4      else:                a_1..a_K ~ pi_theta(.|s)                       (H-SAC, SIR)
     5                           HP_k = HP(s, a_k)   from critics, memory, predicates
     6                           a = a_k with probability softmax_k(beta_t * HP_k)
     7      s', r, terminated, truncated = env.step(a)
     8      r' = r + lambda * dPhi,  dPhi = gamma * Phi(s') - Phi(s)            # Alg. 1 l.8 / Alg. 2 l.6
     9      store (s, a, r', s'_real, terminated) in D                s'_real: final obs at time limits
    10      sample B from D;  a' ~ pi_theta(.|s')
    11      y = r' + gamma * (1 - terminated) * (min_i Q_i'(s', a') - ent_coef * log pi_theta(a'|s'))
    12      critics:     minimise sum_i (Q_i(s, a) - y)^2
    13      actor:       minimise ent_coef * log pi_theta(a~|s) - min_i Q_i(s, a~),  a~ ~ pi_theta(.|s)
    14      temperature: minimise -log(ent_coef) * (log pi_theta(a~|s) + target_entropy)
    15      Q_i' <- tau * Q_i + (1 - tau) * Q_i'                                 tau: the Polyak factor
    16      (H-SAC) feed the hashed memory with the batch's TD errors (docs/design.md §3, source 2)

As in Alg. 2, HP changes only which action is executed: losses and targets (l.10-14) are SAC's own.
SIR draws exactly from pi' ∝ pi_theta * exp(beta_t * HP) only as K -> infinity (the bias is O(1/K)).
With K = 16, HP ∈ [-1, 1] and beta_0 = 0.6 the weights exp(beta_t * HP) lie within a factor
exp(1.2) ≈ 3.3 of each other, so the effective sample size stays above ~K/1.4; each candidate costs
one row of a batched critic forward and one memory lookup.

With beta_t == 0 (plain SAC, ``h-sac --beta0 0``, or the end of the annealing) l.3 draws one action
as SAC does and the hook is never called: ``h-sac --beta0 0 --lam 0`` is ``sac`` bit for bit.

Run-keeping (``runkeeper.Keeper``; docs/sac.md, "Reliability and the audit trail") appears in the
loop as one-line calls marked "not in the pseudocode".  Run: ``python run.py --algo h-sac --env BipedalWalker-v3``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from hp_hr.hooks import PriorHook
from hp_hr.potential import final_info_field, next_potential, shaped_reward, vector_phi
from hp_hr.schedules import beta_schedule
from hp_hr.sir import sir_select
from runkeeper.cli import CommonArgs, UsageError, arg
from runkeeper.envs import make_vector_env, real_next_obs
from runkeeper.keeper import RUN_FAILURES, Keeper
from runkeeper.networks import encoder
from runkeeper.replay import ReplayBuffer
from runkeeper.seeding import seed_everything


# =============================================================================================
# Arguments (Sec. IV-D: SAC / H-SAC)
# =============================================================================================

@dataclass
class Args(CommonArgs):
    learning_rate: float = arg(3e-4, "Adam learning rate of actor, critics, temperature (Sec. IV-D)", aliases=("--lr",))
    buffer_size: int = arg(1_000_000, "replay capacity in transitions (Sec. IV-D)")
    batch_size: int = arg(256, "minibatch size (Sec. IV-D)")
    gamma: float = arg(0.99, "discount factor (Sec. IV-D)")
    tau: float = arg(0.005, "Polyak factor of the target critics (Sec. IV-D)")
    learning_starts: int = arg(5_000, "warm-start: uniform random actions and no updates for this many agent steps (not in Sec. IV-D for SAC; DQN's 5e3)")
    updates_per_step: int = arg(1, "gradient updates per vector-env step")
    autotune: bool = arg(True, "tune the temperature towards entropy -action_dim (Sec. IV-D)")
    alpha_init: float = arg(1.0, "initial temperature (the fixed value with --no-autotune)")
    num_candidates: int = arg(16, "H-SAC: K candidate actions per state for the SIR draw from pi' (docs/design.md §3)")
    num_envs: int = arg(1, "parallel training envs (one vector env)")
    log_every: int = arg(1_000, "write the losses to train.csv every N agent steps")


METRICS = ("qf_loss", "actor_loss", "alpha", "entropy", "q_mean", "beta_t", "sir_kl")   # alpha: the temperature
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


def validate(args: Args, task) -> None:
    """Bad SAC arguments -> UsageError (run.py prints it and exits 2)."""
    if task.network != "mlp":
        raise UsageError(f"--env {task.name}: SAC here uses the MLP backbone (low-dimensional observations);"
                         " the paper runs SAC on the Box2D tasks only")
    for name in ("batch_size", "num_candidates", "num_envs", "updates_per_step", "log_every"):
        if getattr(args, name) < 1:
            raise UsageError(f"--{name.replace('_', '-')}: must be >= 1, got {getattr(args, name)}")
    if args.buffer_size < args.batch_size:
        raise UsageError(f"--buffer-size: must hold at least one batch ({args.batch_size}), got {args.buffer_size}")
    if args.learning_starts < 0:
        raise UsageError(f"--learning-starts: must be >= 0, got {args.learning_starts}")


# =============================================================================================
# Networks: tanh-squashed Gaussian actor, twin Q critics (MLP [256, 256], Sec. IV-D)
# =============================================================================================

def squashed_gaussian_log_prob(u: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor,
                               scale: torch.Tensor) -> torch.Tensor:
    """log pi(a|s) of a = scale * tanh(u) + bias with u ~ N(mean, exp(log_std)^2), summed over dims.

    Change of variables: log pi(a) = log N(u) - sum_d log |da_d/du_d|, where
    da/du = scale * (1 - tanh(u)^2) and log(1 - tanh(u)^2) = 2 * (log 2 - u - softplus(-2u))
    (the stable form; it never takes the log of a number that rounds to 0).
    """
    gauss = -0.5 * ((u - mean) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
    log_det = torch.log(scale) + 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))
    return (gauss - log_det).sum(-1)


class Actor(nn.Module):
    """pi_theta(a|s): backbone -> (mean, log_std) of u; a = tanh(u) rescaled to the action box."""

    def __init__(self, obs_space, action_space, network: str):
        super().__init__()
        self.body = encoder(obs_space, network, ortho=False)
        d = int(np.prod(action_space.shape))
        self.mean = nn.Linear(self.body.out_dim, d)
        self.log_std = nn.Linear(self.body.out_dim, d)
        low = torch.as_tensor(action_space.low, dtype=torch.float32)
        high = torch.as_tensor(action_space.high, dtype=torch.float32)
        self.register_buffer("scale", (high - low) / 2.0)
        self.register_buffer("bias", (high + low) / 2.0)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.body(obs)
        log_std = torch.tanh(self.log_std(h))                      # squash to [LOG_STD_MIN, MAX]
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1.0)
        return self.mean(h), log_std

    def sample(self, obs: torch.Tensor, n: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
        """n reparameterised draws per state: actions [B, n, D] in env units and log pi [B, n]."""
        mean, log_std = self(obs)
        mean, log_std = mean.unsqueeze(1), log_std.unsqueeze(1)
        eps = torch.randn((mean.shape[0], n, mean.shape[-1]), device=mean.device)
        u = mean + log_std.exp() * eps
        action = torch.tanh(u) * self.scale + self.bias
        return action, squashed_gaussian_log_prob(u, mean, log_std, self.scale)

    def mean_action(self, obs: torch.Tensor) -> torch.Tensor:
        """The deterministic evaluation action tanh(mean), rescaled (Sec. V-C)."""
        return torch.tanh(self(obs)[0]) * self.scale + self.bias


class TwinQ(nn.Module):
    """The twin critics Q1(s, a), Q2(s, a): two independent MLPs [256, 256] ReLU on (s, a).

    Plainly, q_i = nn.Sequential(Linear, ReLU, Linear, ReLU, Linear)(cat(s, a)) for i = 1, 2; here their
    weights are stacked ([2, in, out]) and both run in one batched matmul (``baddbmm``), because two
    separate matmuls round differently in the last bit (the golden runs change).
    ``forward`` accepts actions [B, D] or K candidates per state [B, K, D] and returns [2, B(, K)].
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256):
        super().__init__()
        sizes = [obs_dim + act_dim, hidden, hidden, 1]
        self.weights, self.biases = nn.ParameterList(), nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
            bound = 1.0 / math.sqrt(fan_in)                      # nn.Linear's default initialisation
            self.weights.append(nn.Parameter(torch.empty(2, fan_in, fan_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(2, 1, fan_out).uniform_(-bound, bound)))

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        obs = obs.reshape(obs.shape[0], -1).float()
        if action.dim() == 3:                                      # K candidates per state
            obs = obs.unsqueeze(1).expand(-1, action.shape[1], -1)
        x = torch.cat([obs, action], dim=-1)
        lead = x.shape[:-1]
        x = x.reshape(1, -1, x.shape[-1]).expand(2, -1, -1)       # [2, N, in]: one copy per critic
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = torch.baddbmm(b, x, w)
            if i < len(self.weights) - 1:
                x = torch.relu(x)
        return x.reshape(2, *lead)


# =============================================================================================
# The pieces of the update and of the SIR draw (tested on their own in tests/test_sac.py)
# =============================================================================================

def soft_td_target(reward: torch.Tensor, terminated: torch.Tensor, next_q1: torch.Tensor, next_q2: torch.Tensor,
                   next_log_prob: torch.Tensor, ent_coef: float, gamma: float) -> torch.Tensor:
    """l.11: y = r' + gamma * (1 - terminated) * (min(Q1', Q2')(s', a') - ent_coef * log pi(a'|s')); only
    *termination* cuts the bootstrap: a transition truncated by a time limit bootstraps from its real final
    observation, which the replay stores."""
    soft_v = torch.min(next_q1, next_q2) - ent_coef * next_log_prob
    return reward + gamma * (1.0 - terminated.float()) * soft_v


def candidate_advantage(q1: torch.Tensor, q2: torch.Tensor) -> torch.Tensor:
    """danda's A_hat for K candidates [B, K]: Q(s, a_k) - mean_j Q(s, a_j), Q the mean of the twin
    critics (the mean over the candidates is a Monte-Carlo V(s) under pi_theta).  danda's one risk
    term, - kappa Var[delta(s, a_k)] (Sec. III-A), is added by the sub-score builder from the memory."""
    q = 0.5 * (q1 + q2)
    return q - q.mean(dim=1, keepdim=True)


def grad_norm(module: nn.Module) -> torch.Tensor:
    """The total L2 norm of a module's gradients (for the non-finite guard; nothing is clipped)."""
    return torch.nn.utils.get_total_norm([p.grad for p in module.parameters() if p.grad is not None])


# =============================================================================================
# Training
# =============================================================================================

class Temperature(nn.Module):
    """SAC's temperature ``ent_coef`` as its log, tuned (l.14) unless ``--no-autotune``."""

    def __init__(self, init: float, tuned: bool):
        super().__init__()
        self.log_ent_coef = nn.Parameter(torch.full((1,), math.log(init)), requires_grad=tuned)


def train(args: Args, task) -> dict:
    # ---- not in the pseudocode: seeds, envs --------------------------------------------------
    rng = seed_everything(args.seed)                                 # replay sampling draws
    device = torch.device(args.device)
    envs = make_vector_env(task, args.num_envs, args.seed, train=True, alpha=args.alpha_v)   # alpha: predicate weights
    obs_space, act_space = envs.single_observation_space, envs.single_action_space
    n_envs = args.num_envs
    obs_dim, act_dim = int(np.prod(obs_space.shape)), int(np.prod(act_space.shape))

    # ---- the networks of Sec. IV-D, the replay D, the hook -----------------------------------------
    actor = Actor(obs_space, act_space, task.network).to(device)
    qf = TwinQ(obs_dim, act_dim).to(device)                         # Q1, Q2
    qf_target = TwinQ(obs_dim, act_dim).to(device)                  # Q1', Q2'
    qf_target.load_state_dict(qf.state_dict())
    q_optim = torch.optim.Adam(qf.parameters(), lr=args.learning_rate, fused=True)        # fused: one kernel, same rule
    actor_optim = torch.optim.Adam(actor.parameters(), lr=args.learning_rate, fused=True)
    target_entropy = -float(act_dim)                                # Sec. IV-D: auto-tuned temperature
    temp = Temperature(args.alpha_init, args.autotune).to(device)
    ent_coef_optim = torch.optim.Adam([temp.log_ent_coef], lr=args.learning_rate, foreach=True) if args.autotune else None
    ent_coef = temp.log_ent_coef.exp().item()
    # the hook exists only when the prior is on, so that h-sac --beta0 0 runs SAC's exact operations
    hook = PriorHook(args, obs_space, act_space, args.device) if args.beta0 > 0 else None
    rb = ReplayBuffer(args.buffer_size, n_envs, obs_space, act_space,
                      extras=("reward", "phi_s", "phi_next", "violation") if hook is not None else ())

    def to_t(x) -> torch.Tensor:
        return torch.as_tensor(np.asarray(x), dtype=torch.float32, device=device)

    def policy(obs_np: np.ndarray) -> np.ndarray:
        """Evaluation: the deterministic mean action, no prior (Sec. V-C)."""
        with torch.no_grad():
            return actor.mean_action(to_t(obs_np).reshape(len(obs_np), -1)).cpu().numpy()

    # not in the pseudocode: run folder, evaluation, checkpoints, the non-finite guard, the audit trail
    keeper = Keeper(args, task, envs, {"actor": actor, "critic": qf, "target_critic": qf_target,
                                       "temperature": temp, "q_optim": q_optim, "actor_optim": actor_optim,
                                       "ent_coef_optim": ent_coef_optim, "replay": rb, "hook": hook},
                    METRICS, rngs={"replay": rng}, hook=hook, candidates=args.num_candidates)
    global_step, stats, sir_kl = 0, {}, float("nan")
    keeper.run.start()
    try:
        if keeper.resuming:                                          # not in the pseudocode: continue
            state = keeper.resume()
            obs, info, phi_s, global_step, stats, sir_kl = (state[k] for k in ("obs", "info", "phi_s", "step",
                                                                               "stats", "sir_kl"))
            ent_coef = temp.log_ent_coef.exp().item()
        else:
            obs, info = envs.reset(seed=args.seed)
            phi_s = vector_phi(info, n_envs)                         # Phi(s) of the current obs
            keeper.maybe_evaluate(0, policy, beta_schedule(args.beta0, 0, args.total_steps, args.beta_anneal))
        psi_s = info.get("psi")                                      # psi_j(s), for the reward audit

        # l.1: one iteration per vector-env step until the budget is spent (or early stopping fires)
        while global_step < args.total_steps and not keeper.should_stop:
            # not in the pseudocode: a checkpoint when due or on SIGTERM/SIGINT (then stop)
            keeper.maybe_save(global_step, obs=obs, info=info, phi_s=phi_s, stats=stats, sir_kl=sir_kl)
            # beta_t of the decision that takes the run to agent step global_step + n_envs (0 at the budget's end)
            beta_t = beta_schedule(args.beta0, global_step + n_envs, args.total_steps, args.beta_anneal)

            # ---- choose the action ------------------------------------------------------------
            if global_step < args.learning_starts:
                # l.2 (not in the paper): warm-start with uniform random actions
                actions = envs.action_space.sample()
            else:
                with torch.no_grad():
                    obs_t = to_t(obs).reshape(n_envs, -1)
                    if hook is None or beta_t == 0.0:
                        # l.3: plain SAC, one draw from pi_theta
                        actions = actor.sample(obs_t, 1)[0][:, 0].cpu().numpy()
                    else:
                        # l.4: K candidates from pi_theta(.|s)
                        cand, _ = actor.sample(obs_t, args.num_candidates)                  # [B, K, D]
                        # l.5: HP(s, a_k); danda from the critics, sama/dana/bheda from the memory
                        adv = candidate_advantage(*qf(obs_t, cand))
                        hp, h_hat = hook.scores(obs, adv.cpu().numpy(), None, phi_s, candidates=cand.cpu().numpy())
                        # l.6: SIR -- pick a_k with probability softmax(beta_t * HP)
                        chosen, idx, kl = sir_select(cand, hp.to(device), beta_t)
                        actions, sir_kl = chosen.cpu().numpy(), float(kl)
                        keeper.audit.decision(global_step, obs, idx, None, h_hat, beta_t, branch="sir")   # Sec. III-D

            # l.7: act
            next_obs, rewards, terminated, truncated, info = envs.step(actions)
            step_t, global_step = global_step, global_step + n_envs
            keeper.check(global_step, observation=next_obs, reward=rewards)    # not in the pseudocode: the guard
            keeper.track(rewards, terminated, truncated, global_step, info)
            done = np.logical_or(terminated, truncated)

            # l.8: potential-based shaping r' = r + lambda dPhi, dPhi = gamma Phi(s') - Phi(s)  (Alg. 1 l.8)
            phi_next = next_potential(info, terminated, truncated)      # 0 on termination (docs/design.md §2)
            r_shaped = shaped_reward(rewards, phi_s, phi_next, args.gamma, args.lam)
            keeper.audit.reward(step_t, rewards, r_shaped, psi_s, info, terminated, truncated)     # Sec. III-D

            # l.9: store (s, a, r', s'_real, terminated); s'_real is the final obs where an episode ended
            extras = {} if hook is None else dict(reward=rewards, phi_s=phi_s, phi_next=phi_next,
                                                  violation=final_info_field(info, "violation", done))
            rb.add(obs, actions, r_shaped, terminated, truncated, real_next_obs(next_obs, info, done), **extras)
            obs, phi_s, psi_s = next_obs, vector_phi(info, n_envs), info.get("psi")

            # ---- learn (l.10-16) ------------------------------------------------------------------
            if global_step >= args.learning_starts and len(rb) >= args.batch_size and len(rb) > n_envs:
                for _ in range(args.updates_per_step):
                    b = rb.sample(args.batch_size, rng)
                    b_obs, b_next = to_t(b.obs).reshape(args.batch_size, -1), to_t(b.next_obs).reshape(args.batch_size, -1)
                    with torch.no_grad():
                        # l.10: a' ~ pi_theta(.|s')
                        next_a, next_logp = actor.sample(b_next, 1)
                        tq1, tq2 = qf_target(b_next, next_a[:, 0])
                        # l.11: soft TD target on r', cut only by termination
                        y = soft_td_target(to_t(b.rewards), to_t(b.terminated), tq1, tq2, next_logp[:, 0], ent_coef, args.gamma)
                    # l.12: critic regression
                    q1, q2 = qf(b_obs, to_t(b.actions))
                    qf_loss = F.mse_loss(q1, y) + F.mse_loss(q2, y)
                    q_optim.zero_grad()
                    qf_loss.backward()
                    keeper.check(global_step, critic_loss=qf_loss, critic_gradient_norm=grad_norm(qf))   # the guard
                    q_optim.step()

                    # l.13: actor -- maximise min Q - ent_coef log pi (reparameterised)
                    pi_a, logp = actor.sample(b_obs, 1)
                    pi_a, logp = pi_a[:, 0], logp[:, 0]
                    actor_loss = (ent_coef * logp - qf(b_obs, pi_a).min(dim=0).values).mean()
                    actor_optim.zero_grad()
                    actor_loss.backward()
                    keeper.check(global_step, actor_loss=actor_loss, actor_gradient_norm=grad_norm(actor))
                    actor_optim.step()

                    # l.14: temperature towards entropy -action_dim
                    if args.autotune:
                        ent_coef_loss = -(temp.log_ent_coef * (logp.detach() + target_entropy)).mean()
                        keeper.check(global_step, temperature_loss=ent_coef_loss)
                        ent_coef_optim.zero_grad()
                        ent_coef_loss.backward()
                        ent_coef_optim.step()
                        ent_coef = temp.log_ent_coef.exp().item()

                    # l.15: Polyak averaging Q_i' <- tau Q_i + (1 - tau) Q_i', as lerp Q_i' + tau (Q_i - Q_i')
                    # (the first form written out rounds differently in the last bit: the golden runs change)
                    for target_param, param in zip(qf_target.parameters(), qf.parameters()):
                        target_param.data.lerp_(param.data, args.tau)

                    # l.16 (H-SAC): the batch's TD errors feed the hashed memory (docs/design.md §3, source 2);
                    # bheda's next-state spread is the twin target critics' variance (Q1' - Q2')^2 / 4
                    if hook is not None:
                        delta = (0.5 * (q1 + q2) - y).detach().cpu().numpy()
                        hook.observe(b.obs, b.actions, delta, b.extras["reward"], b.extras["phi_s"], b.extras["phi_next"],
                                     b.extras["violation"] > 0.5, next_qvar=((tq1 - tq2) ** 2 / 4.0).cpu().numpy())
                    stats = {"qf_loss": qf_loss.item(), "actor_loss": actor_loss.item(), "alpha": ent_coef,
                             "entropy": float(-logp.detach().mean()), "q_mean": float(q1.detach().mean())}

            # ---- not in the pseudocode: logs, evaluation, early stopping -------------------------------
            if stats and global_step % args.log_every < n_envs:
                keeper.log(global_step, beta_t=beta_t, sir_kl=sir_kl, **stats)
            keeper.maybe_evaluate(global_step, policy, beta_t)
        summary = keeper.finish(global_step, policy, beta_schedule(args.beta0, global_step, args.total_steps, args.beta_anneal))
    except RUN_FAILURES as exc:                                 # not in the pseudocode: mark the run failed
        summary = keeper.fail(exc, global_step)
    finally:
        keeper.close()
        envs.close()
    return summary
