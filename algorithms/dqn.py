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
    l.8       r' <- r + lambda (gamma Phi(s') - Phi(s))              # potential-based shaping
    l.9       store (s, a, r', s', done) in D;  s <- s'
              # TD update
    l.10      sample B from D;  y <- r' + gamma (1 - done) max_a' Qbar(s', a')
    l.11      theta <- theta - alpha grad (Q(s,a) - y)^2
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

Replay memory (the paper's 5e5 transitions): observations are stored once, in their own dtype
(uint8 for Atari RAM and images), in one array per env stream; the successor of row i is row i+1
of the same stream, so no next-observation array is kept.  Where an episode ended the successor row
holds the next episode's first observation: a terminated transition never reads it (1 - done = 0),
and a truncated one reads its real final observation from a small side table that only holds the
truncated transitions still in the buffer.  On Pong-RAM that is about 70 MB for 5e5 transitions
(bench/dqn_replay_memory.py prints the measured peak).

Not in Alg. 1, but needed for runs of hours (docs/dqn.md, "Reliability"):

* a checkpoint every ``--checkpoint-every`` agent steps and on SIGTERM/SIGINT, taken at the top of
  the loop (after that step's evaluation): networks, Adam, the replay's filled part, the hook's
  normaliser and memory, every random generator, the pickled envs with the current observation,
  the log state and the audit trail's length.  The same command continues the run bit for bit
  where the envs can be restored (classic control, MiniGrid, Sokoban); ALE, Box2D and procgen envs
  cannot (runkeeper/checkpoint.py), so they start new episodes on resume and the run goes on;
* the non-finite guard: the loss and the gradient norm of every update, the parameters at every
  evaluation and checkpoint; a failure stops the run with summary.json status "failed";
* the audit trail of Sec. III-D (``audit.jsonl``): sampled decisions of sub-env 0 (the exploratory
  branch's softmax(Q/tau) against softmax(Q/tau + beta_t HP)) and shaped rewards, no random draws.
"""
from __future__ import annotations

import math
import signal
import sys
from dataclasses import asdict, dataclass
from typing import NamedTuple

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from gymnasium import spaces

from runkeeper.audit import AuditLog
from runkeeper.checkpoint import (NonFiniteError, SignalFlag, check_finite, check_output_dir, check_parameters,
                              env_state, load_checkpoint, rng_state, save_checkpoint, set_env_state,
                              set_rng_state)
from runkeeper.cli import CommonArgs, UsageError, arg
from runkeeper.envs import action_names, make_vector_env, real_next_obs
from hp_hr.hooks import PriorHook
from runkeeper.networks import encoder, layer_init
from hp_hr.potential import PredicateWrapper, final_info_field, next_potential, shaped_reward, vector_phi
from hp_hr.prior import kl_biased_vs_base
from runkeeper.runlog import Run
from hp_hr.schedules import beta_schedule, epsilon_schedule, tau_schedule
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
# Replay memory D: compact, with terminated flags and real final observations at time limits
# =============================================================================================

class Batch(NamedTuple):
    obs: np.ndarray          # s                                [B, *obs]
    actions: np.ndarray      # a                                [B]
    rewards: np.ndarray      # r' (shaped)                      [B]
    next_obs: np.ndarray     # real s' (final obs at truncation) [B, *obs]
    terminated: np.ndarray   # 1 where s' is absorbing          [B]
    extras: dict             # raw reward, Phi(s), Phi(s'), violation (only when the HP hook is on)


class ReplayBuffer:
    """Ring buffer of ``rows`` x ``num_envs`` transitions (see the module docstring for the layout).

    ``extras`` names per-transition float fields kept only for the HP hook's memory updates.
    """

    FIELDS = ("obs", "actions", "rewards", "terminated", "truncated")

    def __init__(self, capacity: int, num_envs: int, obs_space: spaces.Box, extras: tuple[str, ...] = ()):
        self.rows = max(2, math.ceil(capacity / num_envs))
        self.n = num_envs
        self.obs = np.zeros((self.rows, num_envs) + obs_space.shape, dtype=obs_space.dtype)
        self.actions = np.zeros((self.rows, num_envs), dtype=np.int32)
        self.rewards = np.zeros((self.rows, num_envs), dtype=np.float32)
        self.terminated = np.zeros((self.rows, num_envs), dtype=bool)
        self.truncated = np.zeros((self.rows, num_envs), dtype=bool)
        self.extras = {k: np.zeros((self.rows, num_envs), dtype=np.float32) for k in extras}
        self.final_obs: dict[tuple[int, int], np.ndarray] = {}   # (row, env) -> real s' at truncation
        self.pos = 0
        self.full = False

    def __len__(self) -> int:
        return (self.rows if self.full else self.pos) * self.n

    @property
    def nbytes(self) -> int:
        arrays = [self.obs, self.actions, self.rewards, self.terminated, self.truncated, *self.extras.values()]
        return int(sum(a.nbytes for a in arrays) + sum(o.nbytes for o in self.final_obs.values()))

    def add(self, obs, actions, rewards, terminated, truncated, real_next, **extras) -> None:
        p = self.pos
        for e in range(self.n):                                  # forget overwritten final observations
            self.final_obs.pop((p, e), None)
        self.obs[p] = obs
        self.actions[p] = actions
        self.rewards[p] = rewards
        self.terminated[p] = terminated
        self.truncated[p] = truncated
        for k, v in extras.items():
            self.extras[k][p] = v
        for e in np.nonzero(np.asarray(truncated) & ~np.asarray(terminated))[0]:
            self.final_obs[(p, int(e))] = np.array(real_next[e], copy=True)
        self.pos = (p + 1) % self.rows
        self.full = self.full or self.pos == 0

    def sample(self, batch_size: int, rng: np.random.Generator) -> Batch:
        """Uniform over stored transitions whose successor is known: all but the newest row, whose
        s' (row pos) is not written yet."""
        filled = self.rows if self.full else self.pos
        start = self.pos if self.full else 0                     # the oldest row
        rows = (start + rng.integers(0, filled - 1, size=batch_size)) % self.rows
        envs = rng.integers(0, self.n, size=batch_size)
        next_obs = self.obs[(rows + 1) % self.rows, envs].copy()
        trunc = self.truncated[rows, envs] & ~self.terminated[rows, envs]
        for i in np.nonzero(trunc)[0]:                           # rare: time limits only
            next_obs[i] = self.final_obs[(int(rows[i]), int(envs[i]))]
        return Batch(obs=self.obs[rows, envs], actions=self.actions[rows, envs],
                     rewards=self.rewards[rows, envs], next_obs=next_obs,
                     terminated=self.terminated[rows, envs].astype(np.float32),
                     extras={k: v[rows, envs] for k, v in self.extras.items()})

    def state_dict(self) -> dict:
        """For a checkpoint: the filled rows only (a young run's checkpoint stays small)."""
        k = self.rows if self.full else self.pos
        return {"rows": self.rows, "n": self.n, "pos": self.pos, "full": self.full,
                "fields": {f: getattr(self, f)[:k] for f in self.FIELDS},
                "extras": {f: v[:k] for f, v in self.extras.items()}, "final_obs": dict(self.final_obs)}

    def load_state_dict(self, d: dict) -> None:
        if (d["rows"], d["n"], set(d["extras"])) != (self.rows, self.n, set(self.extras)):
            raise ValueError("the checkpoint's replay buffer has another shape; were --buffer-size or --num-envs changed?")
        for f, v in d["fields"].items():
            getattr(self, f)[:len(v)] = v
        for f, v in d["extras"].items():
            self.extras[f][:len(v)] = v
        self.final_obs, self.pos, self.full = dict(d["final_obs"]), d["pos"], d["full"]


# =============================================================================================
# Alg. 1 l.5-6 (selection) and l.10 (target) as functions, so that tests can check them directly
# =============================================================================================

def exploration_logits(q: np.ndarray, hp: np.ndarray | None, beta: float, tau: float) -> np.ndarray:
    """Logits of Alg. 1 l.5's exploratory draw, Q/tau + beta_t HP, as a float64 numpy array ``[B, A]``
    (float64, so that the audit of Sec. III-D holds to 1e-6 even where Q/tau is large; numpy, because
    on one state's handful of numbers a numpy call is several times cheaper than a torch op)."""
    logits = np.asarray(q, dtype=np.float64)
    if tau != 1.0:
        logits = logits / tau
    return logits if hp is None or beta == 0.0 else logits + beta * np.asarray(hp, dtype=np.float64)


def select_actions(q: np.ndarray, hp: np.ndarray | None, beta: float, eps: float, tau: float,
                   rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Alg. 1 l.5-6 for a batch of states (``q``, ``hp``: ``[B, A]`` arrays on the CPU): with prob. eps
    a ~ softmax(Q/tau + beta HP), else argmax(Q + beta HP).  Returns (actions ``[B]``, explored ``[B]``:
    True where l.5's draw chose).  Two uniforms per state are drawn every call, whatever the branch,
    so the random stream does not depend on Q or on HP."""
    explore = rng.random(len(q)) < eps
    u = rng.random(len(q))
    # l.6: argmax_a [Q(s,a) + beta HP(s,a)]
    actions = exploration_logits(q, hp, beta, 1.0).argmax(axis=1)
    if explore.any():
        # l.5: inverse-CDF draw from softmax(Q/tau + beta HP), vectorised over states (skipped when
        # no state explores: late in training, with epsilon at 0.05, that is most steps)
        z = exploration_logits(q, hp, beta, tau)
        cdf = np.add.accumulate(np.exp(z - np.maximum.reduce(z, axis=1, keepdims=True)), axis=1)   # unnormalised
        sampled = np.minimum(np.add.reduce(cdf < u[:, None] * cdf[:, -1:], axis=1), z.shape[1] - 1)
        actions = np.where(explore, sampled, actions)
    return actions, explore


def td_target(rewards: torch.Tensor, terminated: torch.Tensor, next_q: torch.Tensor, gamma: float) -> torch.Tensor:
    """Alg. 1 l.10: y = r' + gamma (1 - terminated) max_a' Qbar(s', a'); ``next_q`` is Qbar at the
    real s' (the final observation where the episode was truncated)."""
    return rewards + gamma * (1.0 - terminated) * next_q.max(dim=1).values


# =============================================================================================
# Plumbing: input checks
# =============================================================================================

def validate(args: Args, task) -> None:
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
    if not 0 <= args.gamma <= 1:
        raise UsageError(f"--gamma: expected a discount in [0, 1], got {args.gamma}")
    # fail now, not hours later, when --out cannot hold this configuration's checkpoints
    env = task.make_env(train=True, alpha=args.alpha_v)
    try:
        needed = disk_bytes_needed(args, env.observation_space, int(env.action_space.n), task.network)
    finally:
        env.close()
    try:
        check_output_dir(args.out, needed)
    except OSError as exc:
        raise UsageError(str(exc)) from None


def disk_bytes_needed(args: Args, obs_space: spaces.Box, n_actions: int, kind: str) -> int:
    """An upper estimate of what this run writes: two checkpoints at a time (the atomic replacement
    keeps the old one until the new one is complete), each holding the filled replay, Q, Qbar and
    Adam's two moments, and the hashed memory; plus the logs and the audit trail."""
    per_transition = int(np.prod(obs_space.shape)) * np.dtype(obs_space.dtype).itemsize + 4 + 4 + 1 + 1
    per_transition += 4 * 4 if args.beta0 > 0 else 0                # extras kept for the HP memory
    replay = per_transition * min(args.buffer_size + args.num_envs, args.total_steps + args.num_envs)
    n_params = sum(p.numel() for p in QNetwork(obs_space, n_actions, kind).parameters())
    memory = 6 * 2 ** 18 * 8 if args.beta0 > 0 else 0               # HashedMemory's table (hp_hr/memory.py)
    checkpoint = replay + 4 * 4 * n_params + memory
    logs = 8 * 2 ** 20 + 2 * 400 * args.audit_records
    return (2 * checkpoint if args.checkpoint_every > 0 else 0) + logs


# =============================================================================================
# Training
# =============================================================================================

# Arguments that may differ between an interrupted run and its continuation
RESUME_MAY_CHANGE = ("resume", "fresh", "quiet", "device", "threads", "checkpoint_every", "out", "audit_records")
CHECKPOINT_FORMAT = 1


def train(args: Args, task, inspect: dict | None = None) -> dict:
    """Train one run (or continue an interrupted one); returns the run's summary (with ``run_dir``).
    ``inspect``, when given (tests), receives the replay buffer, the network and the hook at the end."""
    # ---- not in Alg. 1: seeding, envs, run folder ------------------------------------------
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
    hook = None
    if use_hp:
        hook = PriorHook(args, envs.single_observation_space, envs.single_action_space)   # HP on the CPU, beside Q's numpy copy
    rb = ReplayBuffer(args.buffer_size, N, envs.single_observation_space,
                      extras=("reward", "phi_s", "phi_next", "violation") if use_hp else ())

    def to_t(x: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(x, device=device)

    def greedy_policy(o: np.ndarray) -> np.ndarray:            # evaluation: greedy Q, no prior
        with torch.no_grad():
            return q_net(to_t(o)).argmax(dim=1).cpu().numpy()

    run = Run(args, task, metrics=("td_loss", "q_mean", "epsilon", "tau", "beta", "kl_prior", "audit_err"))

    # ---- not in Alg. 1: the audit trail of Sec. III-D (decisions of sub-env 0, shaped rewards) ----
    first = envs.envs[0]
    audit = AuditLog(run.dir, args.total_steps, hook.prior if use_hp else None, action_names(first), task.predicate_names,
                     first.alpha if isinstance(first, PredicateWrapper) else (), args.gamma, args.lam,
                     max_records=args.audit_records, enabled=args.audit and (use_hp or args.lam != 0),
                     resume=run.resuming)
    global_step, loss_v, q_mean = 0, float("nan"), float("nan")
    next_log = args.log_every
    next_ckpt = args.checkpoint_every

    def checkpoint() -> None:                                    # everything the loop needs to go on exactly
        save_checkpoint(run.dir, {
            "format": CHECKPOINT_FORMAT, "args": asdict(args), "step": global_step,
            "q_net": q_net.state_dict(), "target": target.state_dict(), "optimizer": optimizer.state_dict(),
            "hook": hook.state_dict() if use_hp else None, "replay": rb.state_dict(),
            "rng": rng_state(), "rng_act": rng.bit_generator.state, "rng_replay": rng_replay.bit_generator.state,
            "envs": env_state(envs), "obs": obs, "info": info, "phi_s": phi_s,
            "loop": {"loss_v": loss_v, "q_mean": q_mean, "next_log": next_log, "next_ckpt": next_ckpt},
            "run": run.state_dict(), "audit": audit.state_dict()})

    run.start()
    if not run.resuming:
        # Alg. 1 l.3: s <- env.reset()  (vector env: later resets happen inside step, SAME_STEP mode)
        obs, info = envs.reset(seed=args.seed)
        phi_s = vector_phi(info, N)                              # Phi(s) of the current observation
    else:
        # not in Alg. 1: continue an interrupted run from its checkpoint (run.py, same command)
        try:
            ck = load_checkpoint(run.dir, str(device))
        except Exception as exc:  # noqa: BLE001 -- a truncated or foreign file
            raise UsageError(f"--resume: {run.dir}/checkpoint.pt cannot be read ({exc}); "
                             "use --fresh to start over") from None
        if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT:
            raise UsageError(f"--resume: {run.dir}/checkpoint.pt was written by another version of "
                             f"algorithms/dqn.py; use --fresh to start over")
        changed = [k for k, v in asdict(args).items() if k not in RESUME_MAY_CHANGE and ck["args"].get(k) != v]
        if changed:
            raise UsageError(f"--resume: {run.dir} was started with other settings ("
                             + ", ".join(f"--{k.replace('_', '-')} {ck['args'].get(k)}" for k in changed)
                             + "); repeat them, or use --fresh to start over")
        q_net.load_state_dict(ck["q_net"])
        target.load_state_dict(ck["target"])
        optimizer.load_state_dict(ck["optimizer"])
        if use_hp:
            hook.load_state_dict(ck["hook"])
        rb.load_state_dict(ck["replay"])
        set_rng_state(ck["rng"])
        rng.bit_generator.state, rng_replay.bit_generator.state = ck["rng_act"], ck["rng_replay"]
        global_step = ck["step"]
        loss_v, q_mean, next_log, next_ckpt = (ck["loop"][k] for k in ("loss_v", "q_mean", "next_log", "next_ckpt"))
        audit.load_state_dict(ck["audit"])
        if set_env_state(envs, ck["envs"]):
            obs, info, phi_s = ck["obs"], ck["info"], ck["phi_s"]
            run.load_state_dict(ck["run"], global_step)
        else:                                                    # ALE, Box2D, procgen: not restorable
            print(f"note: the envs of {task.name} cannot be restored; they start new episodes at step "
                  f"{global_step} (the continuation is not bit-identical)", file=sys.stderr)
            obs, info = envs.reset(seed=args.seed + global_step)
            phi_s = vector_phi(info, N)
            run.load_state_dict({**ck["run"], "ep_ret": None, "ep_len": None}, global_step)  # drop cut episodes

    stop = SignalFlag()                                          # SIGTERM/SIGINT: checkpoint, then exit
    failure = ""
    try:
        # Alg. 1 l.2/l.4: episodes run inside the vector env; the loop counts agent steps
        while global_step < args.total_steps and not run.should_stop:
            # ---- not in Alg. 1: evaluation, then the checkpoint (so every log row up to this step precedes it)
            if run.eval_due(global_step):
                check_parameters(q_net, global_step, "Q-network parameter")
            run.maybe_evaluate(global_step, greedy_policy, beta_schedule(args.beta0, global_step, args.total_steps,
                                                                         args.beta_anneal))
            if stop.requested or (args.checkpoint_every and global_step >= next_ckpt):
                check_parameters(q_net, global_step, "Q-network parameter")
                if args.checkpoint_every:
                    next_ckpt = (global_step // args.checkpoint_every + 1) * args.checkpoint_every
                    checkpoint()
                if stop.requested:
                    audit.close()
                    envs.close()
                    saved = ("checkpoint saved; run the same command again to resume" if args.checkpoint_every
                             else "no checkpoint (--checkpoint-every 0): the same command starts over")
                    print(f"run.py: {signal.Signals(stop.signum).name} at step {global_step}: {saved} "
                          f"({run.dir})", file=sys.stderr)
                    raise SystemExit(128 + stop.signum)
            # beta_t of the decision that takes the run to agent step global_step + N (0 at the budget's end)
            beta_t = beta_schedule(args.beta0, global_step + N, args.total_steps, args.beta_anneal)
            eps = epsilon_schedule(global_step, args.start_e, args.end_e, args.epsilon_steps)
            tau = tau_schedule(global_step, args.total_steps, args.tau_start, args.tau_end)
            with torch.no_grad():
                q = q_net(to_t(obs)).cpu().numpy()               # Q_theta(s, .)  [N, A]
            hp = h_hat = None
            if use_hp:
                # HP(s, .) from the sub-scores of Sec. III-A; danda's A_hat = Q - mean_a Q
                hp, h_hat = hook.scores(obs, q - np.add.reduce(q, axis=1, keepdims=True) / n_act, info, phi_s,
                                        numpy=True)
            # Alg. 1 l.5-6: heuristic-biased selection (exploratory Boltzmann branch / greedy branch)
            actions, explored = select_actions(q, hp, beta_t, eps, tau, rng)
            if audit.decision_due(global_step):                  # not in Alg. 1: audit the branch that chose
                state_id = int(hook.memory.codes(obs[:1])[0])
                if explored[0]:                                  # l.5: pi = softmax(Q/tau) against pi'
                    audit.decision(global_step, state_id, int(actions[0]), torch.from_numpy(
                        exploration_logits(q, None, 0.0, tau)[0]), torch.from_numpy(h_hat[0]), beta_t, branch="explore")
                else:                                            # l.6: the margin over the runner-up
                    audit.greedy_decision(global_step, state_id, int(actions[0]), q[0], h_hat[0], beta_t)
            audit_reward = audit.reward_due(global_step)
            psi_s0 = np.array(info["psi"][0]) if audit_reward else None

            # Alg. 1 l.7: s', r, done <- env.step(a)
            next_obs, reward, terminated, truncated, info = envs.step(actions)
            global_step += N
            check_finite("reward from the env", reward, global_step)                 # not in Alg. 1: guard
            if np.issubdtype(next_obs.dtype, np.floating):
                check_finite("observation from the env", next_obs, global_step)
            run.track(reward, terminated, truncated, global_step)
            done = np.logical_or(terminated, truncated)

            # Alg. 1 l.8: potential-based shaping; Phi(s') = 0 at termination, real final obs at truncation
            phi_next = next_potential(info, terminated, truncated)
            r_shaped = shaped_reward(reward, phi_s, phi_next, args.gamma, args.lam)
            if audit_reward:                                     # not in Alg. 1: audit, per-predicate increments
                audit.reward(global_step - N, float(reward[0]), float(r_shaped[0]), psi_s0,
                             final_info_field(info, "psi", done)[0], bool(terminated[0]), task.predicate_names)

            # Alg. 1 l.9: store (s, a, r', s', terminated) in D; s <- s'
            extras = {}
            if use_hp:
                extras = dict(reward=reward, phi_s=phi_s, phi_next=phi_next,
                              violation=final_info_field(info, "violation", done))
            rb.add(obs, actions, r_shaped, terminated, truncated, real_next_obs(next_obs, info, done), **extras)
            obs, phi_s = next_obs, vector_phi(info, N)           # next episode's first obs where done

            # Alg. 1 l.10-11: TD update (not in Alg. 1: warm-start, one update every train_freq steps)
            n_updates = global_step // args.train_freq - (global_step - N) // args.train_freq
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
                    check_finite("TD loss", loss, global_step)                     # not in Alg. 1: guard
                    optimizer.zero_grad()
                    loss.backward()
                    grad_norm = nn.utils.clip_grad_norm_(q_net.parameters(), args.max_grad_norm)
                    check_finite("gradient norm", grad_norm, global_step)          # not in Alg. 1: guard
                    optimizer.step()
                    loss_v, q_mean = float(loss.detach()), float(q_sa.detach().mean())
                    if use_hp:
                        # HP memory: the TD errors of this batch, and bheda's Var_a' Qbar(s', a') (0 if absorbing)
                        delta = (y - q_sa.detach()).cpu().numpy()
                        next_qvar = (next_q.var(dim=1, unbiased=False) * (1.0 - to_t(b.terminated))).cpu().numpy()
                        hook.observe(b.obs, b.actions, delta, b.extras["reward"], b.extras["phi_s"],
                                     b.extras["phi_next"], b.extras["violation"] > 0.5, next_qvar)

            # Alg. 1 l.12: periodically Qbar <- Q_theta (every target_update agent steps)
            if global_step // args.target_update > (global_step - N) // args.target_update:
                target.load_state_dict(q_net.state_dict())

            # ---- not in Alg. 1: training metrics, with the audit of Sec. III-D at this acting step ----
            if global_step >= next_log:
                next_log += args.log_every
                kl = audit_err = 0.0
                if use_hp and beta_t > 0:
                    base = torch.from_numpy(exploration_logits(q, None, 0.0, tau))      # pi = softmax(Q/tau)
                    biased = torch.from_numpy(exploration_logits(q, hp, beta_t, tau))   # pi' as sampled
                    kl = float(kl_biased_vs_base(base, biased))
                    dec = hook.prior.decompose(base, torch.from_numpy(h_hat), beta_t)
                    log_odds = torch.log_softmax(biased, -1) - torch.log_softmax(base, -1)
                    audit_err = float((dec.contrib.sum(-1) - dec.log_z[:, None] - log_odds).abs().max())
                run.log(global_step, td_loss=loss_v, q_mean=q_mean, epsilon=eps, tau=tau, beta=beta_t,
                        kl_prior=kl, audit_err=audit_err)
        check_parameters(q_net, global_step, "Q-network parameter")
    except NonFiniteError as exc:                                # not in Alg. 1: the non-finite guard
        failure = str(exc)
    finally:
        stop.restore()

    # ---- not in Alg. 1: a last evaluation of the final policy, then the summary ----------------
    if failure:
        print(f"run.py: error: {failure}; the run stopped and {run.dir} is marked failed "
              f"(its last good checkpoint is kept)", file=sys.stderr)
    else:
        run.final_evaluate(global_step, greedy_policy,
                           beta_schedule(args.beta0, global_step, args.total_steps, args.beta_anneal))
    envs.close()
    audit.close()
    summary = run.finish(global_step, status="failed" if failure else "finished", reason=failure,
                         replay_mb=round(rb.nbytes / 2 ** 20, 1))
    summary["run_dir"] = str(run.dir)
    if inspect is not None:
        inspect.update(replay=rb, q_net=q_net, hook=hook)
    return summary
