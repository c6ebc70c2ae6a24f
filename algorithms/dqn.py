"""DQN and H-DQN (DQN with the heuristic prior HP and the shaped reward HR), following Alg. 1.

    python run.py --algo h-dqn --env Pong-RAM                     # beta0 = 0.6, lambda = 0.5
    python run.py --algo dqn   --env Pong-RAM                     # the same file, beta0 = lambda = 0

The pseudocode this file follows (paper Alg. 1; "l.N" in the comments below counts its lines with
the Input line as l.1 and comment lines unnumbered, as everywhere in this project):

    l.2   for episode = 1..E:
    l.3     s <- env.reset()
    l.4     while not terminal:
              # heuristic-biased selection
    l.5       if rand() < eps: sample a ~ exp{Q(s,.)/tau + beta_t HP(s,.)}
    l.6       else:            a <- argmax_a [Q(s,a) + beta_t HP(s,a)]
    l.7       s', r, done <- env.step(a)
    l.8       r' <- r + lambda dPhi, dPhi = gamma Phi(s') - Phi(s)              # potential-based shaping
    l.9       the replay D receives (s, a, r', s', done); then s <- s'
              # TD update
    l.10      sample B from D;  y <- r' + gamma (1 - done) max_a' Qbar(s', a')
    l.11      theta <- theta - lr grad (Q(s,a) - y)^2                       # lr: the learning rate
    l.12      periodically: Qbar <- Q

``dqn`` is this file with beta0 = 0 and lambda = 0: its exploratory branch (l.5) is then a
Boltzmann draw from softmax(Q/tau), not a uniform random action, and the shaping term vanishes.
The hooks are never constructed when beta0 = 0, so ``h-dqn --beta0 0 --lam 0`` draws the same random
numbers and writes the same evals.csv as ``dqn`` (tests/test_dqn.py).

Readings of the places where Alg. 1 is loose (README, "Deviations and readings"):

* ``done`` in l.9/l.10 is gymnasium's ``terminated``; at a time limit (``truncated``) the target
  bootstraps from the *real* final observation (docs/design.md §2).
* l.11: Huber loss (smooth L1, delta 1) and gradient-norm clip 10 (Sec. IV-D), Adam with L2 weight
  decay 1e-5 (torch's coupled ``weight_decay``).
* Not in Alg. 1: warm-start (no update before 5e3 steps), one update every 4 agent steps (the paper
  gives no train frequency; 4 is Mnih et al. 2015's value), the target copy every 10,000 agent steps,
  evaluation (greedy Q, no prior, native reward, on its own seeded envs).
* HP's inputs (docs/design.md §3): danda's advantage is A_hat(s,a) = Q(s,a) - mean_a' Q(s,a') (the
  dueling-style centring: a per-state constant moves neither the softmax nor the argmax, and the
  mean keeps A_hat centred where the z-score's clip works best); sama, dana and bheda's count read
  the hashed memory, which each TD update feeds with the TD errors of its replay batch
  delta = y - Q(s,a); bheda's next-state spread is next_qvar = Var_a' Qbar(s', a') of that batch
  (0 at termination, where every Q(s', .) is 0); where the task has a lookahead (Sokoban,
  MiniGrid) it replaces the memory's violation rate and progress estimate.  N(s,a) therefore counts
  replayed updates of (s, a), which is proportional to visits in expectation.
* epsilon: 1.0 -> 0.05 over 1e6 agent steps; tau: 1.0 -> 0.5 over the whole budget (the paper gives
  the end points only).

Replay memory D (the paper's 5e5 transitions): ``runkeeper.replay.ReplayBuffer``, shared with SAC;
observations are stored once, in their own dtype, and a truncated transition keeps its real final
observation (about 70 MB for 5e5 Pong-RAM transitions).

Run-keeping (``runkeeper.Keeper``: the run folder, evaluation, a checkpoint every
``--checkpoint-every`` agent steps and on SIGTERM/SIGINT taken at the top of the loop, exact
resumption where the envs can be saved, the non-finite guard, the audit trail of Sec. III-D that
says which branch of l.5-6 chose) appears in the loop as one-line calls marked "not in Alg. 1".
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from gymnasium import spaces

from hp_hr.hooks import PriorHook
from hp_hr.potential import final_info_field, next_potential, shaped_reward, vector_phi
from hp_hr.prior import kl_biased_vs_base
from hp_hr.schedules import beta_schedule, epsilon_schedule, tau_schedule
from runkeeper.cli import CommonArgs, UsageError, arg
from runkeeper.envs import make_vector_env, real_next_obs
from runkeeper.keeper import RUN_FAILURES, Keeper
from runkeeper.networks import encoder, layer_init
from runkeeper.replay import ReplayBuffer
from runkeeper.seeding import seed_everything


# =============================================================================================
# Arguments (Sec. IV-D, "DQN / H-DQN")
# =============================================================================================

@dataclass
class Args(CommonArgs):
    learning_rate: float = arg(2.5e-4, "Adam learning rate (Sec. IV-D)")
    adam_beta1: float = arg(0.9, "Adam beta_1 (Sec. IV-D)")
    adam_beta2: float = arg(0.999, "Adam beta_2 (Sec. IV-D)")
    weight_decay: float = arg(1e-5, "Adam L2 weight decay (Sec. IV-D)")
    buffer_size: int = arg(500_000, "replay capacity in transitions (Sec. IV-D)")
    batch_size: int = arg(32, "replay batch size (Sec. IV-D)")
    learning_starts: int = arg(5_000, "warm-start: agent steps before the first update (Sec. IV-D)")
    gamma: float = arg(0.99, "discount, also used in the shaping term (Sec. IV-D)")
    target_update: int = arg(10_000, "agent steps between copies Qbar <- Q (Sec. IV-D)")
    train_freq: int = arg(4, "agent steps per gradient update (not in the paper; Mnih et al. 2015)")
    start_e: float = arg(1.0, "epsilon at step 0 (Sec. IV-D)")
    end_e: float = arg(0.05, "final epsilon (Sec. IV-D)")
    epsilon_steps: int = arg(1_000_000, "agent steps over which epsilon moves to --end-e (Sec. IV-D)")
    tau_start: float = arg(1.0, "Boltzmann temperature of the exploratory branch at step 0 (Sec. IV-D)")
    tau_end: float = arg(0.5, "Boltzmann temperature at the end of the budget (Sec. IV-D)")
    max_grad_norm: float = arg(10.0, "gradient-norm clip (Sec. IV-D)")
    num_envs: int = arg(1, "parallel envs (agent steps = vector steps x num_envs)")
    log_every: int = arg(1_000, "agent steps between rows of training metrics in train.csv")


# =============================================================================================
# Network: the shared backbone of Sec. IV-D with a linear Q head
# =============================================================================================

class QNetwork(nn.Module):
    def __init__(self, obs_space: spaces.Box, n_actions: int, kind: str):
        super().__init__()
        self.body = encoder(obs_space, kind)                     # MLP [256, 256] or the paper CNN
        self.head = layer_init(nn.Linear(self.body.out_dim, n_actions), std=1.0)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.head(self.body(obs))                         # Q(s, .)  [B, A]


# =============================================================================================
# Alg. 1 l.5-6 (selection) and l.10 (target) as functions, so that tests can check them directly
# =============================================================================================

def exploration_logits(q: np.ndarray, hp: np.ndarray | None, beta: float, temperature: float) -> np.ndarray:
    """Logits of Alg. 1 l.5's exploratory draw, Q/tau + beta_t HP (tau: the Boltzmann temperature), as a
    float64 numpy array ``[B, A]`` (float64, so that the audit of Sec. III-D holds to 1e-6 even where
    Q/tau is large; numpy, because on one state's handful of numbers a numpy call is several times
    cheaper than a torch op)."""
    logits = np.asarray(q, dtype=np.float64) / temperature
    return logits if hp is None or beta == 0.0 else logits + beta * np.asarray(hp, dtype=np.float64)


def select_actions(q: np.ndarray, hp: np.ndarray | None, beta: float, eps: float, temperature: float,
                   rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Alg. 1 l.5-6 for a batch of states (``q``, ``hp``: ``[B, A]`` arrays on the CPU): with prob. eps
    a ~ softmax(Q/tau + beta HP), else argmax(Q + beta HP).  Returns (actions ``[B]``, explored ``[B]``:
    True where l.5's draw chose).  Two uniforms per state are drawn every call, whatever the branch,
    so the random stream does not depend on Q or on HP."""
    explore = rng.random(len(q)) < eps
    u = rng.random(len(q))
    # l.6: argmax_a [Q(s,a) + beta HP(s,a)]
    actions = exploration_logits(q, hp, beta, 1.0).argmax(axis=1)
    if explore.any():                   # (skipped when no state explores: most steps late in training)
        # l.5: a ~ softmax(z), z = Q/tau + beta HP: the first a whose cumulative weight exp(z) exceeds
        # u times the total (weights shifted by max z, which cancels in the softmax)
        z = exploration_logits(q, hp, beta, temperature)
        cdf = np.exp(z - z.max(axis=1, keepdims=True)).cumsum(axis=1)
        sampled = (cdf < u[:, None] * cdf[:, -1:]).sum(axis=1)
        actions = np.where(explore, sampled, actions)
    return actions, explore


def td_target(rewards: torch.Tensor, terminated: torch.Tensor, next_q: torch.Tensor, gamma: float) -> torch.Tensor:
    """Alg. 1 l.10: y = r' + gamma (1 - terminated) max_a' Qbar(s', a'); ``next_q`` is Qbar at the
    real s' (the final observation where the episode was truncated)."""
    return rewards + gamma * (1.0 - terminated) * next_q.max(dim=1).values



def validate(args: Args, task) -> None:
    """Bad arguments -> UsageError (run.py prints one line and exits 2)."""
    if task.action != "discrete":
        raise UsageError(f"--algo {args.algo}: needs discrete actions, but {task.name} has continuous ones; use sac/h-sac")
    for name in ("buffer_size", "batch_size", "target_update", "train_freq", "num_envs", "log_every"):
        if getattr(args, name) < 1:
            raise UsageError(f"--{name.replace('_', '-')}: must be >= 1, got {getattr(args, name)}")
    if args.buffer_size < 2 * args.num_envs:
        raise UsageError(f"--buffer-size: must hold at least two transitions per env, got {args.buffer_size}")
    if args.learning_starts < 0 or args.epsilon_steps < 0:
        raise UsageError("--learning-starts/--epsilon-steps: must be >= 0")
    if not (0 <= args.end_e <= 1 and 0 <= args.start_e <= 1):
        raise UsageError(f"--start-e/--end-e: epsilon must lie in [0, 1], got {args.start_e}, {args.end_e}")
    if args.tau_start <= 0 or args.tau_end <= 0:
        raise UsageError(f"--tau-start/--tau-end: the Boltzmann temperature must be > 0, got {args.tau_start}, {args.tau_end}")


# =============================================================================================
# Training
# =============================================================================================

def train(args: Args, task, inspect: dict | None = None) -> dict:
    """Train one run (or continue an interrupted one); returns the run's summary (with ``run_dir``).
    ``inspect``, when given (tests), receives the replay buffer, the network and the hook at the end."""
    rng = seed_everything(args.seed)                             # action-selection draws
    rng_replay = np.random.default_rng(args.seed + 1)            # replay sampling draws
    device = torch.device(args.device)
    envs = make_vector_env(task, args.num_envs, args.seed, train=True, alpha=args.alpha_v)
    if not isinstance(envs.single_action_space, spaces.Discrete):
        raise UsageError(f"--algo {args.algo}: {task.name} has no discrete action space")
    n_act = int(envs.single_action_space.n)
    N = args.num_envs

    # ---- Alg. 1 input: Q_theta, target Qbar, replay D ---------------------------------------
    q_net = QNetwork(envs.single_observation_space, n_act, task.network).to(device)
    target = QNetwork(envs.single_observation_space, n_act, task.network).to(device)
    target.load_state_dict(q_net.state_dict())
    optimizer = torch.optim.Adam(q_net.parameters(), lr=args.learning_rate,
                                 betas=(args.adam_beta1, args.adam_beta2), weight_decay=args.weight_decay,
                                 fused=True)             # fused: the update in one kernel (the same rule)
    use_hp = args.beta0 > 0
    # HP on the CPU, beside Q's numpy copy; not constructed with beta0 = 0 (docs/design.md §1)
    hook = PriorHook(args, envs.single_observation_space, envs.single_action_space) if use_hp else None
    rb = ReplayBuffer(args.buffer_size, N, envs.single_observation_space, envs.single_action_space,
                      extras=("reward", "phi_s", "phi_next", "violation") if use_hp else ())

    def to_t(x: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(x, device=device)

    def greedy_policy(o: np.ndarray) -> np.ndarray:            # evaluation: greedy Q, no prior
        with torch.no_grad():
            return q_net(to_t(o)).argmax(dim=1).cpu().numpy()

    # not in Alg. 1: run folder, evaluation, checkpoints, the non-finite guard, the audit trail
    keeper = Keeper(args, task, envs, {"q_net": q_net, "target": target, "optimizer": optimizer, "hook": hook,
                                       "replay": rb},
                    metrics=("td_loss", "q_mean", "epsilon", "tau", "beta", "kl_prior", "audit_err"),
                    rngs={"act": rng, "replay": rng_replay}, hook=hook)
    global_step, loss_v, q_mean, next_log = 0, float("nan"), float("nan"), args.log_every
    keeper.run.start()
    try:
        if keeper.resuming:                                      # not in Alg. 1: continue from checkpoint.pt
            state = keeper.resume()
            obs, info, phi_s, global_step, loss_v, q_mean, next_log = (
                state[k] for k in ("obs", "info", "phi_s", "step", "loss_v", "q_mean", "next_log"))
        else:
            # Alg. 1 l.3: s <- env.reset()  (vector env: later resets happen inside step, SAME_STEP mode)
            obs, info = envs.reset(seed=args.seed)
            phi_s = vector_phi(info, N)                          # Phi(s) of the current observation
        # Alg. 1 l.2/l.4: episodes run inside the vector env; the loop counts agent steps
        while global_step < args.total_steps and not keeper.should_stop:
            # not in Alg. 1: evaluation, then a checkpoint when due (every log row up to this step precedes it)
            keeper.maybe_evaluate(global_step, greedy_policy, beta_schedule(args.beta0, global_step, args.total_steps,
                                                                            args.beta_anneal))
            keeper.maybe_save(global_step, obs=obs, info=info, phi_s=phi_s, loss_v=loss_v, q_mean=q_mean,
                              next_log=next_log)
            # beta_t of the decision that takes the run to agent step global_step + N (0 at the budget's end)
            beta_t = beta_schedule(args.beta0, global_step + N, args.total_steps, args.beta_anneal)
            eps = epsilon_schedule(global_step, args.start_e, args.end_e, args.epsilon_steps)
            temperature = tau_schedule(global_step, args.total_steps, args.tau_start, args.tau_end)   # Boltzmann tau
            with torch.no_grad():
                q = q_net(to_t(obs)).cpu().numpy()               # Q_theta(s, .)  [N, A]
            hp = h_hat = None
            if use_hp:
                # HP(s, .) from the sub-scores of Sec. III-A; danda's A_hat = Q - mean_a Q (centre=True)
                hp, h_hat = hook.scores(obs, q, info, phi_s, numpy=True, centre=True)
            # Alg. 1 l.5-6: heuristic-biased selection (exploratory Boltzmann branch / greedy branch)
            actions, explored = select_actions(q, hp, beta_t, eps, temperature, rng)
            if keeper.audit.decision_due(global_step):           # not in Alg. 1: audit the branch that chose
                if explored[0]:                                  # l.5: pi = softmax(Q/tau) against pi'
                    keeper.audit.decision(global_step, obs, actions, exploration_logits(q, None, 0.0, temperature), h_hat,
                                          beta_t, branch="explore")
                else:                                            # l.6: the margin over the runner-up
                    keeper.audit.greedy(global_step, obs, actions, q, h_hat, beta_t)
            psi_s = info.get("psi")                              # (audit) the predicates of s

            # Alg. 1 l.7: s', r, done <- env.step(a)
            next_obs, reward, terminated, truncated, info = envs.step(actions)
            global_step += N
            keeper.check(global_step, reward_from_the_env=reward, observation_from_the_env=next_obs)   # the guard
            keeper.track(reward, terminated, truncated, global_step, info)
            done = np.logical_or(terminated, truncated)

            # Alg. 1 l.8: potential-based shaping; Phi(s') = 0 at termination, real final obs at truncation
            phi_next = next_potential(info, terminated, truncated)
            r_shaped = shaped_reward(reward, phi_s, phi_next, args.gamma, args.lam)
            keeper.audit.reward(global_step - N, reward, r_shaped, psi_s, info, terminated, truncated)   # Sec. III-D

            # Alg. 1 l.9: the replay D receives (s, a, r', s', terminated); then s <- s'
            extras = {}
            if use_hp:
                extras = dict(reward=reward, phi_s=phi_s, phi_next=phi_next,
                              violation=final_info_field(info, "violation", done))
            rb.add(obs, actions, r_shaped, terminated, truncated, real_next_obs(next_obs, info, done), **extras)
            obs, phi_s = next_obs, vector_phi(info, N)           # next episode's first obs where done

            # Alg. 1 l.10-11: TD update (not in Alg. 1: warm-start, one update every train_freq steps)
            steps = range(global_step - N + 1, global_step + 1)   # the agent steps this vector step took
            n_updates = sum(s % args.train_freq == 0 for s in steps)
            if global_step >= args.learning_starts and len(rb) > N:
                for _ in range(n_updates):
                    b = rb.sample(args.batch_size, rng_replay)
                    # Alg. 1 l.10: y <- r' + gamma (1 - terminated) max_a' Qbar(s', a')
                    with torch.no_grad():
                        next_q = target(to_t(b.next_obs))
                        y = td_target(to_t(b.rewards), to_t(b.terminated), next_q, args.gamma)
                    q_sa = q_net(to_t(b.obs)).gather(1, to_t(b.actions).long()[:, None]).squeeze(1)
                    # Alg. 1 l.11: gradient step (Huber loss and grad-norm clip 10, Sec. IV-D)
                    loss = F.smooth_l1_loss(q_sa, y)
                    optimizer.zero_grad()
                    loss.backward()
                    grad_norm = nn.utils.clip_grad_norm_(q_net.parameters(), args.max_grad_norm)
                    keeper.check(global_step, TD_loss=loss, gradient_norm=grad_norm)   # not in Alg. 1: the guard
                    optimizer.step()
                    loss_v, q_mean = float(loss.detach()), float(q_sa.detach().mean())
                    if use_hp:
                        # HP memory: the TD errors of this batch, and bheda's Var_a' Qbar(s', a') (0 if absorbing)
                        delta = (y - q_sa.detach()).cpu().numpy()
                        next_qvar = next_q.var(dim=1, unbiased=False).cpu().numpy()
                        hook.observe(b.obs, b.actions, delta, b.extras["reward"], b.extras["phi_s"],
                                     b.extras["phi_next"], b.extras["violation"] > 0.5, next_qvar,
                                     absorbing=b.terminated)

            # Alg. 1 l.12: periodically Qbar <- Q_theta (every target_update agent steps)
            if any(s % args.target_update == 0 for s in steps):
                target.load_state_dict(q_net.state_dict())

            # not in Alg. 1: training metrics, with the audit identity of Sec. III-D at this acting step
            if global_step >= next_log:
                next_log += args.log_every
                kl = audit_err = 0.0
                if use_hp and beta_t > 0:
                    base = torch.from_numpy(exploration_logits(q, None, 0.0, temperature))      # pi = softmax(Q/tau)
                    biased = torch.from_numpy(exploration_logits(q, hp, beta_t, temperature))   # pi' as sampled
                    kl = float(kl_biased_vs_base(base, biased))
                    dec = hook.prior.decompose(base, torch.from_numpy(h_hat), beta_t)
                    log_odds = torch.log_softmax(biased, -1) - torch.log_softmax(base, -1)
                    audit_err = float((dec.contrib.sum(-1) - dec.log_z[:, None] - log_odds).abs().max())
                keeper.log(global_step, td_loss=loss_v, q_mean=q_mean, epsilon=eps, tau=temperature, beta=beta_t,
                           kl_prior=kl, audit_err=audit_err)
        summary = keeper.finish(global_step, greedy_policy, beta_schedule(args.beta0, global_step, args.total_steps,
                                                                          args.beta_anneal),
                                replay_mb=round(rb.nbytes / 2 ** 20, 1))
    except RUN_FAILURES as exc:                             # not in Alg. 1: stop, mark the run failed
        summary = keeper.fail(exc, global_step, replay_mb=round(rb.nbytes / 2 ** 20, 1))
    finally:
        keeper.close()
        envs.close()
    if inspect is not None:
        inspect.update(replay=rb, q_net=q_net, hook=hook)
    return summary
