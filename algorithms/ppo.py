"""PPO and its HP/HR variants: ``ppo``, ``h-ppo`` (HP + HR) and ``pbrs-ppo`` (HR only).

Alg. 2 of the paper is written for A2C; its closing note extends the hooks "analogously to PPO".
This file is Alg. 2 with PPO's update in place of A2C's (Schulman et al. 2017):

    for update = 1 .. U:                                    (U = budget / (num_envs * T))
        lr <- lr0 * (1 - (update - 1) / U)                  learning-rate annealing
        collect a T-step rollout from num_envs envs:
            Alg. 2 l.4   sample a ~ pi'(.|s) ∝ pi_theta(a|s) exp(beta_t HP(s, a))   (logits + beta_t HP)
                         store log pi_theta(a|s) (not log pi': the loss is unchanged) and V(s)
            Alg. 2 l.5   s', r, terminated, truncated <- env.step(a)
            Alg. 2 l.6   r' <- r + lambda (gamma Phi(s') - Phi(s)); store (s, a, r', s', terminated)
        Alg. 2 l.7   advantages A' and returns G on r' by GAE(gamma, lambda_GAE); at a time limit the
                     episode is *not* terminal: bootstrap from V(real final observation)
        HP memory    feed the TD errors delta_t = r'_t + gamma V(s_{t+1})(1 - terminated_t) - V(s_t)
        for epoch = 1 .. 4, for each minibatch of 64:
            Alg. 2 l.8   clipped surrogate on the normalised A', ratio pi_theta / pi_theta_old
            Alg. 2 l.9   clipped value loss (V - G)^2; entropy bonus
            Alg. 2 l.10  one Adam step on the sum, global grad-norm clipped to 0.5

Line numbers of Alg. 2 count its Input line as l.1 and skip its comment line (as hp_hr does).

Reading of "2048 steps per update" with 16 envs (README, deviations): 2048 transitions per update
in total, i.e. T = 128 steps per env (the usual PPO horizon for Atari-like tasks).  The batch of
2048 then splits into 32 minibatches of 64, 128 gradient steps per update.

Sampling from pi' while the ratio uses pi_theta makes the data slightly off-policy while beta_t > 0;
the mean KL(pi' || pi_theta) of each rollout is logged (``kl_biased_vs_base``) and vanishes as
beta_t -> 0 (Lemma 2's annealing).

Continuous actions: a diagonal Gaussian with a state-independent log-std.  There HP uses K
candidates and resampling (docs/design.md §3, as SAC): draw K actions from pi_theta, pick one with
probabilities softmax(beta_t HP(s, a_k)).  The logged KL is then that of the resampling choice
against a uniform pick, sum_k q_k log(K q_k), an estimate of KL(pi' || pi_theta).

Not in Alg. 2 but in the loop, marked so: the output-folder check, checkpoints (every
``--checkpoint-every`` steps and on SIGTERM/SIGINT, at the end of an update), resumption of an
interrupted run, the non-finite guard on observations, rewards, losses, gradient norms and
parameters, and the audit trail of Sec. III-D (``audit.jsonl``, read by ``run.py --explain``).

This module also holds the pieces A2C and RND-PPO reuse: ``ActorCritic``, ``gae``, ``soft_advantage``,
``policy_loss``, ``value_loss``, ``hp_resample`` and the run-keeping helpers ``check_room``, ``Keeper``
and ``Audit``.
"""
from __future__ import annotations

import dataclasses
import math
import signal
import sys
from dataclasses import dataclass
from typing import NoReturn

import numpy as np
import torch
import torch.nn as nn
from gymnasium import spaces

from runkeeper.audit import AuditLog
from runkeeper.checkpoint import (NonFiniteError, SignalFlag, check_finite, check_output_dir, check_parameters,
                              env_state, load_checkpoint, rng_state, save_checkpoint, set_env_state, set_rng_state)
from runkeeper.cli import CommonArgs, UsageError, arg
from runkeeper.envs import action_names, final_info_field, make_vector_env, real_next_obs
from runkeeper.networks import encoder, layer_init
from hp_hr.potential import next_potential, shaped_reward, vector_phi
from hp_hr.prior import kl_biased_vs_base
from runkeeper.runlog import Run
from hp_hr.schedules import beta_schedule
from runkeeper.seeding import seed_everything


@dataclass
class Args(CommonArgs):
    num_envs: int = arg(16, "parallel envs (Sec. IV-D)")
    steps_per_update: int = arg(2048, "transitions per update over all envs (T = this / num_envs = 128)")
    update_epochs: int = arg(4, "PPO epochs per update")
    minibatch_size: int = arg(64, "minibatch size")
    learning_rate: float = arg(3e-4, "Adam learning rate, annealed linearly to 0")
    anneal_lr: bool = arg(True, "anneal the learning rate linearly to 0 over the updates")
    adam_eps: float = arg(1e-5, "Adam epsilon")
    gamma: float = arg(0.99, "discount factor (also the gamma of the shaping term)")
    gae_lambda: float = arg(0.95, "GAE lambda")
    clip_coef: float = arg(0.2, "PPO clip range of the ratio (and of the value change)")
    clip_vloss: bool = arg(True, "clip the value loss around the old values")
    norm_adv: bool = arg(True, "normalise the advantages within each minibatch")
    ent_coef: float = arg(0.01, "entropy bonus coefficient")
    vf_coef: float = arg(0.5, "value-loss coefficient")
    max_grad_norm: float = arg(0.5, "global gradient-norm clip")
    hp_candidates: int = arg(16, "continuous actions only: K candidates for the HP resampling")
    danda: str = arg("td", "danda's A_hat: 'td' (the memory's mean TD error of (s, a)) or 'soft' (log pi + H(pi))")


# ---------------------------------------------------------------------------------------------
# Networks (Sec. IV-D): the shared backbone with linear heads for pi and V
# ---------------------------------------------------------------------------------------------

class ActorCritic(nn.Module):
    """Backbone (MLP [256, 256] or the paper CNN) -> policy head and ``value_heads`` value heads.

    Discrete: the policy head gives logits.  Continuous: it gives the Gaussian mean, and a
    state-independent ``log_std`` parameter gives the spread.  Orthogonal init with the usual gains
    (sqrt 2 in the body, 0.01 for the policy head, 1 for the value head).
    """

    def __init__(self, obs_space: spaces.Box, action_space: spaces.Space, network: str, value_heads: int = 1):
        super().__init__()
        self.body = encoder(obs_space, network)
        self.discrete = isinstance(action_space, spaces.Discrete)
        n_out = int(action_space.n) if self.discrete else int(np.prod(action_space.shape))
        self.actor = layer_init(nn.Linear(self.body.out_dim, n_out), std=0.01)
        self.critic = layer_init(nn.Linear(self.body.out_dim, value_heads), std=1.0)
        self.value_heads = value_heads
        if not self.discrete:
            self.log_std = nn.Parameter(torch.zeros(n_out))

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(logits or Gaussian mean ``[B, A]``, value ``[B]`` or ``[B, value_heads]``)."""
        h = self.body(obs)
        v = self.critic(h)
        return self.actor(h), (v.squeeze(-1) if self.value_heads == 1 else v)

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.forward(obs)[1]

    def dist(self, head: torch.Tensor) -> torch.distributions.Distribution:
        """pi_theta(.|s) from the policy head's output.

        Without torch's argument validation (``validate_args=False``): a NaN weight then shows up as
        a non-finite loss, which the non-finite guard names, instead of a ValueError deep in torch.
        """
        if self.discrete:
            return torch.distributions.Categorical(logits=head, validate_args=False)
        std = self.log_std.expand_as(head).exp()
        return torch.distributions.Independent(torch.distributions.Normal(head, std, validate_args=False), 1,
                                               validate_args=False)


def soft_advantage(logits: torch.Tensor) -> torch.Tensor:
    """danda's A_hat for a policy without a Q head: log pi(a|s) + H(pi(.|s)) (README, sub-scores).

    For a softmax policy log pi(a|s) is the soft advantage (Q(s,a) - V_soft(s)) / temperature;
    adding the entropy centres it, so that E_{a~pi}[A_hat(s, a)] = 0 like a true advantage.
    """
    logp = torch.log_softmax(logits, dim=-1)
    entropy = -(logp.exp() * logp).sum(-1, keepdim=True)
    return logp + entropy


# ---------------------------------------------------------------------------------------------
# Returns and advantages (Alg. 2 l.7) -- with the time-limit bootstrap
# ---------------------------------------------------------------------------------------------

def gae(rewards: torch.Tensor, values: torch.Tensor, next_values: torch.Tensor, terminated: torch.Tensor,
        truncated: torch.Tensor, gamma: float, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimation over a ``[T, N]`` rollout; returns (advantages, returns).

    ``next_values[t]`` is V of the *real* s_{t+1}: the next observation in the same episode, or the
    final observation where the episode ended (``info["final_obs"]``).  Then

        delta_t = r_t + gamma * V(s_{t+1}) * (1 - terminated_t) - V(s_t)
        A_t     = delta_t + gamma * lam * (1 - done_t) * A_{t+1},     done = terminated or truncated

    A time limit (truncated) is not a terminal state: the bootstrap V(s_{t+1}) stays in delta_t,
    only the trace stops at the episode boundary.  Returns G_t = A_t + V(s_t).
    """
    not_term = 1.0 - terminated.float()
    not_done = 1.0 - torch.logical_or(terminated.bool(), truncated.bool()).float()
    deltas = rewards + gamma * next_values * not_term - values
    advantages = torch.zeros_like(rewards)
    last = torch.zeros_like(rewards[0])
    for t in reversed(range(rewards.shape[0])):
        last = deltas[t] + gamma * lam * not_done[t] * last
        advantages[t] = last
    return advantages, advantages + values


# ---------------------------------------------------------------------------------------------
# The loss (Alg. 2 l.8-9, PPO form): unchanged by HP -- log-probabilities are pi_theta's own
# ---------------------------------------------------------------------------------------------

def policy_loss(new_logp: torch.Tensor, old_logp: torch.Tensor, adv: torch.Tensor, clip: float,
                norm_adv: bool = True) -> tuple[torch.Tensor, dict]:
    """PPO's clipped surrogate, -E[min(rho A, clip(rho, 1 -+ clip) A)], rho = pi_theta / pi_theta_old.

    Also returns the approximate KL(old || new) (the low-variance estimator E[(rho - 1) - log rho])
    and the fraction of samples whose ratio was clipped.
    """
    if norm_adv and adv.numel() > 1:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    log_ratio = new_logp - old_logp
    ratio = log_ratio.exp()
    loss = torch.max(-adv * ratio, -adv * torch.clamp(ratio, 1.0 - clip, 1.0 + clip)).mean()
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
# Plumbing shared with A2C / RND-PPO: validation, tensors, the evaluation policy
# ---------------------------------------------------------------------------------------------

def validate(args: Args, task) -> None:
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
    if task.action == "continuous" and args.beta0 > 0 and args.hp_candidates < 2:
        raise UsageError(f"--hp-candidates: the HP resampling needs K >= 2 candidates, got {args.hp_candidates}")
    if args.danda not in ("td", "soft"):
        raise UsageError(f"--danda: expected 'td' or 'soft', got {args.danda!r}")


def obs_tensor(obs: np.ndarray, device) -> torch.Tensor:
    """Observations as a tensor: uint8 stays uint8 (the encoder scales it), the rest float32."""
    obs = np.asarray(obs)
    return torch.as_tensor(obs if obs.dtype == np.uint8 else obs.astype(np.float32), device=device)


def env_action(action: torch.Tensor, action_space: spaces.Space) -> np.ndarray:
    """What the env receives: discrete indices, or Gaussian samples clipped to the action bounds."""
    a = action.cpu().numpy()
    if isinstance(action_space, spaces.Box):
        return np.clip(a, action_space.low, action_space.high).astype(action_space.dtype)
    return a


def greedy_policy(agent: ActorCritic, action_space: spaces.Space, device):
    """The evaluation policy: argmax of the logits / the Gaussian mean; no prior (Sec. V-C)."""
    def act(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            head, _ = agent(obs_tensor(obs, device))
        if agent.discrete:
            return head.argmax(-1).cpu().numpy()
        return env_action(head, action_space)
    return act


def hp_resample(dist, obs_np, hook, info, phi_s, beta_t: float, k: int, danda: str = "td"):
    """Continuous HP (docs/design.md §3): K candidates from pi_theta, one picked ∝ exp(beta_t HP).

    danda's A_hat per candidate: the memory's mean TD error at the binned (s, a_k) (``danda='td'``), or
    the candidate's log-density plus the entropy (``'soft'``).

    Returns (actions ``[B, D]``, the resampling KL estimate sum_k q_k log(K q_k) averaged, and for
    the audit the picked index ``[B]`` and h_hat ``[B, K, 4]``).
    """
    cand = dist.sample((k,)).transpose(0, 1)                              # [B, K, D]
    adv = None
    if danda == "soft":
        adv = (dist.log_prob(cand.transpose(0, 1)).transpose(0, 1) + dist.entropy()[:, None]).cpu().numpy()
    hp, h_hat = hook.scores(obs_np, adv, info, phi_s, candidates=cand.cpu().numpy())
    pick_logits = beta_t * hp
    pick = torch.distributions.Categorical(logits=pick_logits).sample()
    q = torch.softmax(pick_logits, -1)
    kl = (q * (torch.log(q + 1e-12) + math.log(k))).sum(-1).mean()
    return cand[torch.arange(cand.shape[0], device=cand.device), pick], kl, pick, h_hat


# ---------------------------------------------------------------------------------------------
# Not in Alg. 2 -- keeping a long run safe and auditable (shared with a2c.py and rnd_ppo.py):
# the output-folder check, checkpoints and resumption, the non-finite guard, the audit trail
# ---------------------------------------------------------------------------------------------

CHECKPOINT_FORMAT = 1
# arguments that may differ between the interrupted run and its continuation
RESUME_FREE = ("resume", "fresh", "quiet", "device", "threads", "checkpoint_every", "audit", "audit_records")


def usage_exit(message: str) -> NoReturn:
    """Bad input found inside ``train``: one line, exit status 2 (as run.py's own usage errors)."""
    print(f"run.py: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def checkpoint_bytes(*parts) -> int:
    """What ``--out`` must hold, generously: two checkpoints (the old one stays until the new one is
    complete) of the networks with Adam's two moments and the HP memory, plus 64 MiB for the logs."""
    one = 0
    for part in parts:
        if isinstance(part, nn.Module):
            one += 3 * sum(p.numel() * p.element_size() for p in part.parameters())
        elif part is not None and hasattr(part, "memory"):
            one += part.memory.nbytes
    return 2 * one + 64 * 2 ** 20


def check_room(args, *parts) -> None:
    """Fail now, not hours later, when ``--out`` is not writable or lacks room."""
    try:
        check_output_dir(args.out, checkpoint_bytes(*parts))
    except OSError as exc:                          # PermissionError included
        usage_exit(str(exc))


class Keeper:
    """Checkpoints on a schedule and on SIGTERM/SIGINT, resumption, and the non-finite guard.

    ``parts`` names everything whose ``state_dict``/``load_state_dict`` a checkpoint carries:
    networks, optimisers, the HP hook (normaliser and hashed memory), running normalisers.  The
    training loop calls ``resume()`` instead of its first reset when ``run.resuming``,
    ``check(step, loss=..., ...)`` on each step's and update's quantities, ``after_update(step, **loop)``
    after each update with what the loop needs to continue (obs, info, Phi(s), counters), ``fail``
    when ``NonFiniteError`` stopped it, and ``close()`` at the very end.
    """

    def __init__(self, args, run: Run, envs, parts: dict, audit: Audit | None = None):
        self.args, self.run, self.envs, self.audit = args, run, envs, audit
        self.parts = {k: v for k, v in parts.items() if v is not None}
        self.every = int(args.checkpoint_every)
        self.next_save = self.every if self.every > 0 else math.inf
        self.saved_step: int | None = None
        self.flag = SignalFlag()

    # ---- the non-finite guard --------------------------------------------------------------
    def check(self, step: int, **quantities) -> None:
        """Raise ``NonFiniteError`` naming the first quantity (loss, gradient norm, ...) that holds
        a NaN or inf; integer data (uint8 images, discrete observations) cannot and is skipped."""
        for name, value in quantities.items():
            if isinstance(value, torch.Tensor) and value.is_floating_point():
                check_finite(name.replace("_", " "), value, step)
            elif not isinstance(value, torch.Tensor) and np.asarray(value).dtype.kind == "f":
                check_finite(name.replace("_", " "), value, step)

    def check_parameters(self, step: int) -> None:
        for part in self.parts.values():
            if isinstance(part, nn.Module):
                check_parameters(part, step)

    def fail(self, exc: NonFiniteError, step: int) -> dict:
        """Mark the run folder failed (summary.json names the quantity and step); the last good
        checkpoint stays."""
        kept = (f"the last good checkpoint (step {self.saved_step}) stays in {self.run.dir}"
                if self.saved_step is not None else "no checkpoint was written before it")
        print(f"run.py: error: {exc}; the run stopped and summary.json marks it failed; {kept}", file=sys.stderr)
        return self.run.finish(step, status="failed", reason=str(exc))

    # ---- checkpoints -----------------------------------------------------------------------
    def after_update(self, step: int, **loop) -> None:
        """Check the parameters (a NaN weight would break the next rollout's sampling before any
        loss showed it, and must never replace a good checkpoint); then write checkpoint.pt when
        ``--checkpoint-every`` says so or a signal arrived.  After a signal, stop the process with
        status 128 + signum and no summary.json: the run is unfinished, not failed."""
        self.check_parameters(step)
        if step < self.next_save and not self.flag.requested:
            return
        while self.next_save <= step:
            self.next_save += self.every
        audit = None if self.audit is None else self.audit.state_dict()
        save_checkpoint(self.run.dir, {
            "format": CHECKPOINT_FORMAT, "args": self._fingerprint(self.args), "step": step,
            "parts": {k: v.state_dict() for k, v in self.parts.items()}, "rng": rng_state(),
            "envs": env_state(self.envs), "run": self.run.state_dict(), "loop": loop,
            "next_save": self.next_save, "audit": audit})
        self.saved_step = step
        if self.flag.requested:
            name = signal.Signals(self.flag.signum).name
            print(f"run.py: {name} at step {step}: checkpoint saved in {self.run.dir}; run the same command "
                  "again to resume (--fresh starts over)", file=sys.stderr)
            self.close()
            raise SystemExit(128 + self.flag.signum)

    def resume(self) -> dict:
        """Load checkpoint.pt into every part, the RNGs, the envs and the run log; return the loop's
        saved state (``step``, ``update``, ``obs``, ``info``, ``phi_s`` and the algorithm's extras)."""
        try:      # to the CPU, where RNG states must be; each part's load_state_dict moves it to its device
            ckpt = load_checkpoint(self.run.dir, "cpu")
        except Exception as exc:                      # noqa: BLE001 -- a truncated or foreign file
            usage_exit(f"--resume: {self.run.dir / 'checkpoint.pt'} cannot be read ({type(exc).__name__}); "
                       "start over with --fresh")
        if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
            usage_exit(f"--resume: {self.run.dir / 'checkpoint.pt'} was written by another version of this "
                       "code (checkpoint format differs); start over with --fresh")
        mine, saved = self._fingerprint(self.args), ckpt["args"]
        defaults = {f.name: f.default for f in dataclasses.fields(self.args)}
        # an argument the checkpoint does not know (added to the code since) must be at its default
        diff = sorted(k for k in mine if mine[k] != saved.get(k, defaults.get(k)))
        if diff:
            k = diff[0]
            usage_exit(f"--resume: the checkpoint in {self.run.dir} was made with --{k.replace('_', '-')} "
                       f"{saved.get(k)!r}, this command has {mine[k]!r}; use the same arguments or --fresh")
        for k, part in self.parts.items():
            part.load_state_dict(ckpt["parts"][k])
        loop, step = ckpt["loop"], ckpt["step"]
        if not set_env_state(self.envs, ckpt["envs"]):
            # an emulator that cannot be pickled (ALE, Box2D, procgen): fresh episodes, not bit-exact
            print(f"note: the envs of {self.run.task.name} cannot be saved; resuming at step {step} with "
                  "freshly reset episodes (not bit-exact)", file=sys.stderr)
            loop["obs"], loop["info"] = self.envs.reset(seed=self.args.seed + step)
            loop["phi_s"] = vector_phi(loop["info"], self.envs.num_envs)
            ckpt["run"]["ep_ret"] = ckpt["run"]["ep_len"] = None
        self.run.load_state_dict(ckpt["run"], step)
        self.next_save, self.saved_step = ckpt["next_save"], step
        if self.audit is not None:
            self.audit.load_state_dict(ckpt["audit"])
        set_rng_state(ckpt["rng"])                   # last: nothing above may draw after it
        return {**loop, "step": step}

    @staticmethod
    def _fingerprint(args) -> dict:
        return {k: v for k, v in dataclasses.asdict(args).items() if k not in RESUME_FREE}

    def close(self) -> None:
        self.flag.restore()
        if self.audit is not None:
            self.audit.close()


class Audit:
    """Sec. III-D: the bounded audit trail (``audit.jsonl``) of sub-env 0's decisions and shaped rewards.

    A thin layer over ``runkeeper.audit.AuditLog`` that knows this family's inputs: the state id is the
    SimHash code of the observation, the base logits are pi_theta's (discrete) or uniform over the K
    candidates (continuous resampling: pi_theta drew them, the prior picks one).  It reads what the
    loop computed anyway and draws no random numbers.  On when the prior or the shaping is.
    """

    def __init__(self, args, run: Run, task, envs, hook, candidates: int = 0):
        self.hook = hook
        self.candidates = candidates
        self.names = tuple(task.predicate_names)
        actions = [f"candidate {k}" for k in range(candidates)] if candidates else action_names(envs.envs[0])
        on = args.audit and (hook is not None or args.lam != 0)
        # a resumed run appends to its audit.jsonl; ``load_state_dict`` cuts what followed the checkpoint
        self.log = AuditLog(run.dir, args.total_steps, hook.prior if hook is not None else None, actions,
                            self.names, getattr(envs.envs[0], "alpha", ()), args.gamma, args.lam,
                            max_records=args.audit_records, enabled=on, resume=run.resuming)

    def decision(self, step: int, obs: np.ndarray, action: torch.Tensor, logits: torch.Tensor | None,
                 h_hat: torch.Tensor, beta: float) -> None:
        """Record sub-env 0's decision when one is due; ``logits None``: uniform over the candidates."""
        if self.log.decision_due(step):
            state_id = int(self.hook.memory.codes(obs[:1])[0])
            logits = torch.zeros(h_hat.shape[:2], device=h_hat.device) if logits is None else logits
            self.log.decision(step, state_id, int(action[0]), logits[0], h_hat[0], beta,
                              branch="sir" if self.candidates else "sample")

    def reward(self, step: int, reward, shaped, psi_s, info: dict, terminated, truncated) -> None:
        if self.log.reward_due(step):
            ended = bool(terminated[0] or truncated[0])
            psi_next = (info["final_info"] if ended else info)["psi"][0]     # the real s' of sub-env 0
            self.log.reward(step, reward[0], shaped[0], psi_s[0], psi_next, bool(terminated[0]), self.names)

    def state_dict(self) -> dict:
        return self.log.state_dict()

    def load_state_dict(self, state: dict | None) -> None:
        if state is not None:
            self.log.load_state_dict(state)

    def close(self) -> None:
        self.log.close()


METRICS = ("policy_loss", "value_loss", "entropy", "approx_kl", "clip_frac", "explained_variance",
           "kl_biased_vs_base", "beta", "learning_rate")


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
    hook = None
    if args.beta0 > 0:
        from hp_hr.hooks import PriorHook
        hook = PriorHook(args, obs_space, act_space, device=str(device))

    # rollout storage [T, N, ...]
    obs_dtype = torch.uint8 if obs_space.dtype == np.uint8 else torch.float32
    b_obs = torch.zeros((T, n) + obs_space.shape, dtype=obs_dtype, device=device)
    b_act = torch.zeros((T, n) + act_space.shape, dtype=torch.long if agent.discrete else torch.float32, device=device)
    b_logp, b_val, b_rew, b_nextv = (torch.zeros((T, n), device=device) for _ in range(4))
    b_term, b_trunc = (torch.zeros((T, n), dtype=torch.bool, device=device) for _ in range(2))
    # what the HP memory needs besides (s, a, delta): native r, Phi(s), Phi(s'), violations
    m_obs, m_act, m_rew, m_phi, m_phin, m_viol = [], [], [], [], [], []

    # not in Alg. 2: the run folder, the audit trail, checkpoints and the non-finite guard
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
            first += 1
        else:
            obs, info = envs.reset(seed=args.seed)
            phi_s = vector_phi(info, n)               # Phi of the current observations
            run.maybe_evaluate(0, policy, beta_schedule(args.beta0, 0, budget, args.beta_anneal))
            first = 1
        psi_s = info.get("psi")                       # the predicates of the current observations (audit)

        # Alg. 2 l.2: repeat, one PPO update per rollout, until the budget is spent
        for update in range(first, num_updates + 1):
            # not in Alg. 2: PPO's learning-rate annealing
            lr = args.learning_rate * (1.0 - (update - 1) / num_updates) if args.anneal_lr else args.learning_rate
            optimizer.param_groups[0]["lr"] = lr
            kl_sum, beta_t = 0.0, 0.0
            m_obs.clear(); m_act.clear(); m_rew.clear(); m_phi.clear(); m_phin.clear(); m_viol.clear()

            # ---- collect a T-step rollout -----------------------------------------------------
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
                    # the loss is unchanged (Alg. 2 comment): keep log pi_theta(a|s), not log pi'(a|s)
                    logp = dist.log_prob(action)
                b_obs[t], b_act[t], b_logp[t], b_val[t] = obs_t, action, logp, value

                # Alg. 2 l.5: step the envs
                next_obs, reward, terminated, truncated, info = envs.step(env_action(action, act_space))
                done = np.logical_or(terminated, truncated)
                keeper.check(global_step, observation=next_obs, reward=reward)   # not in Alg. 2: the guard
                run.track(reward, terminated, truncated, global_step)

                # Alg. 2 l.6: potential-based shaping r' = r + lambda (gamma Phi(s') - Phi(s))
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

            # ---- the PPO update (Alg. 2 l.8-10), unchanged by HP -------------------------------
            f_obs = b_obs.reshape((batch,) + obs_space.shape)
            f_act = b_act.reshape((batch,) + act_space.shape)
            f_logp, f_adv, f_ret, f_val = (x.reshape(-1) for x in (b_logp, advantages, returns, b_val))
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

            var_ret = f_ret.var()
            explained = float(1 - (f_ret - f_val).var() / var_ret) if var_ret > 0 else float("nan")
            run.log(global_step, **{k: float(np.mean(v)) for k, v in stats.items()},
                    explained_variance=explained, kl_biased_vs_base=float(kl_sum) / T, beta=beta_t, learning_rate=lr)
            if run.should_stop:
                break
            # not in Alg. 2: finite parameters?  checkpoint when due or on SIGTERM/SIGINT (then stop)
            keeper.after_update(global_step, update=update, obs=obs, info=info, phi_s=phi_s)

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
