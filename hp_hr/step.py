"""Alg. 2 l.4 for the actor-critics (A2C, PPO): sample a ~ pi'(.|s), keep log pi_theta(a|s), audit it.

pi'(.|s) is pi_theta(.|s) tilted by e^(beta_t HP(s, .)) and renormalised (Sec. III-A).  For a
discrete policy that is a draw from the logits ``logits + beta_t HP``; for a continuous one, the SIR
pick among K candidates drawn from pi_theta (``hp_hr/sir.py``, docs/design.md §3).  The loss does
not change (the note under Alg. 2): the log-probability returned for the update is pi_theta's own.

``sample_action`` is what both algorithm files call on their l.4 line.  Its collaborators are
passed in, so that this module imports nothing outside ``hp_hr``: ``agent`` is the learner's
actor-critic (``.discrete`` and ``.dist(logits)``), ``hook`` its ``PriorHook`` or None (the prior is
off: beta0 = 0), and ``audit`` the run's audit trail (``.decision(step, obs, action, logits, h_hat,
beta, branch=...)``, Sec. III-D).  The function draws exactly the random numbers the base algorithm
draws when the prior is off, so a base run and its H-variant with beta0 = 0 stay the same run.
"""
from __future__ import annotations

import torch

from hp_hr.prior import kl_biased_vs_base
from hp_hr.sir import sir_select
from hp_hr.subscores import soft_advantage


def sample_action(agent, head: torch.Tensor, hook, beta: float, obs, info: dict, phi_s, audit, step: int, args,
                  keep_logp: bool = True):
    """Alg. 2 l.4 on a batch of states: returns (a ``[B]`` or ``[B, D]``, log pi_theta(a|s) ``[B]``
    (None with ``keep_logp=False``: A2C recomputes it in its update), KL(pi' || pi_theta) of this
    draw: a tensor, or 0.0 where the prior did not act).

    ``head`` is pi_theta's output on ``obs`` (logits, or the Gaussian's mean); ``info`` and ``phi_s``
    are the envs' info and Phi(s) for the sub-scores' lookahead; ``step`` is the agent step the audit
    records.  From the learner's ``args``: ``danda``, danda's A_hat ("td": the memory's mean TD error
    of (s, a); "soft": pi_theta's own soft advantage), and ``hp_candidates``, K of the continuous
    resampling.  Call it under ``torch.no_grad()``.
    """
    dist = agent.dist(head)
    if hook is None or (not agent.discrete and beta == 0.0):
        action, kl = dist.sample(), 0.0              # the prior is off: the base algorithm's draw
    elif agent.discrete:
        # danda's A_hat: the memory's E[delta | s, a] (None), or pi's own soft advantage
        adv = soft_advantage(head).cpu().numpy() if args.danda == "soft" else None
        hp, h_hat = hook.scores(obs, adv, info, phi_s)
        biased = hook.prior.bias_logits(head, hp, beta)          # the logits of pi': logits + beta_t HP
        action = agent.dist(biased).sample()
        kl = kl_biased_vs_base(head, biased)
        audit.decision(step, obs, action, head, h_hat, beta)    # Sec. III-D
    else:                                            # continuous: K candidates from pi_theta, one picked ∝ exp(beta_t HP)
        cand = dist.sample((args.hp_candidates,)).transpose(0, 1)                        # [B, K, D]
        adv = None if args.danda == "td" else \
            (dist.log_prob(cand.transpose(0, 1)).transpose(0, 1) + dist.entropy()[:, None]).cpu().numpy()
        hp, h_hat = hook.scores(obs, adv, info, phi_s, candidates=cand.cpu().numpy())
        action, pick, kl = sir_select(cand, hp, beta)
        audit.decision(step, obs, pick, None, h_hat, beta, branch="sir")
    # the loss is unchanged (Alg. 2 comment): keep log pi_theta(a|s), not log pi'(a|s)
    logp = dist.log_prob(action) if keep_logp else None
    return action, logp, kl
