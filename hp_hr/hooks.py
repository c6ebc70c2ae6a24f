"""The HP hook an algorithm calls at its sampling line: sub-scores -> HP(s, .) (Sec. III-A).

One object bundles the prior (normaliser and weights), the hashed memory and the task's lookahead,
so an algorithm file reads

    hp, h_hat = hook.scores(obs, advantage, info, phi_s)          # [B, A] and [B, A, 4]
    action    = sample(hook.prior.bias_logits(logits, hp, beta_t))
    ...
    hook.observe(obs, action, delta, reward, phi_s, phi_next, violation)   # after the TD errors

When the prior is off (beta0 = 0) the algorithm does not call the hook at all, so a base run and an
H-variant with beta0 = lambda = 0 execute the same operations and draw the same random numbers.

Two implementations of the same numbers: ``raw`` + ``HeuristicPrior.__call__`` (and
``HashedMemory.update``) are the numpy reference, written stage by stage as the paper states them,
and what a run executes by default; with ``--fast-prior`` (``args.fast_prior``) ``scores`` and
``observe`` run the compiled path of ``hp_hr/speed/`` instead (about five calls per decision
instead of fifty; the same numbers, tests/test_kernels.py).
"""
from __future__ import annotations

import numpy as np
from gymnasium import spaces

from hp_hr.memory import HashedMemory
from hp_hr.prior import HeuristicPrior
from hp_hr.subscores import centred_q, lookahead_from_info, progress_signal, raw_subscores



class PriorHook:
    def __init__(self, args, obs_space: spaces.Space, action_space: spaces.Space, device: str = "cpu",
                 memory_size: int = 2 ** 18, memory_bits: int = 32, compiled: bool | None = None):
        self.prior = HeuristicPrior(args.weights_v)
        self.eta, self.kappa = args.eta, args.kappa
        self.device = device
        self.last_candidates = None
        obs_dim = int(np.prod(obs_space.shape))
        scale = 1.0 / 255.0 if obs_space.dtype == np.uint8 else 1.0
        unseen = getattr(args, "unseen", "zero")     # --unseen: how unvisited slots read (memory.py)
        if isinstance(action_space, spaces.Discrete):
            self.n_actions = int(action_space.n)
            self.candidates = np.arange(self.n_actions)
            self.memory = HashedMemory(obs_dim, bits=memory_bits, size=memory_size, seed=args.seed + 1,
                                       obs_scale=scale, unseen=unseen)
            # the candidates' half of the slot hash, computed once (scores runs at every decision)
            self._cand_mix = self.memory.action_mix(self.memory.action_keys(self.candidates)[None, :])
        else:
            self.n_actions = None
            self.candidates = None
            self.memory = HashedMemory(obs_dim, bits=memory_bits, size=memory_size, seed=args.seed + 1,
                                       obs_scale=scale, action_low=action_space.low, action_high=action_space.high,
                                       unseen=unseen)
        #: the compiled stages (hp_hr/speed/) under --fast-prior (``compiled`` overrides it), else None:
        #: the numpy reference of this file, memory.py, subscores.py and prior.py runs
        self.fast = None
        # the compiled path reads unseen slots as zero only: --unseen shrink runs the reference
        if (getattr(args, "fast_prior", False) if compiled is None else compiled) and unseen == "zero":
            from hp_hr.speed import available
            if available():
                from hp_hr.speed.fast import CompiledPath
                self.fast = CompiledPath(self, frames=obs_space.dtype == np.uint8 and obs_dim >= 1024)

    def raw(self, obs: np.ndarray, advantage: np.ndarray | None, info: dict | None = None,
            phi_s: np.ndarray | None = None, candidates: np.ndarray | None = None) -> np.ndarray:
        """Raw sub-scores ``[B, A, 4]`` for the candidate actions (all discrete actions by default,
        or per-state ``candidates [B, K, D]`` for continuous control).  ``advantage`` is danda's A_hat
        ``[B, A]``, or None for the memory's mean TD error of each (s, a)."""
        if candidates is None:
            stats = self.memory.query(obs, self.candidates, action_mix=self._cand_mix)
        else:
            stats = self.memory.query(obs, candidates)
        la = (None, None, None)
        if info is not None and candidates is None and "la_reward" in info:
            la = lookahead_from_info(info, self.n_actions, len(obs))
        return raw_subscores(stats, advantage, self.eta, self.kappa, la[0], la[1], la[2], phi_s)

    def scores(self, obs: np.ndarray, advantage: np.ndarray | None, info: dict | None = None,
               phi_s: np.ndarray | None = None, candidates: np.ndarray | None = None,
               update: bool = True, numpy: bool = False, centre: bool = False):
        """(HP ``[B, A]``, h_hat ``[B, A, 4]``) as float32 tensors on the learner's device, or with
        ``numpy`` as float64 arrays.  ``centre``: ``advantage`` is Q(s, .) ``[B, A]``, and danda's A_hat
        is Q minus its mean over the actions (``subscores.centred_q``; DQN)."""
        self.last_candidates = candidates        # what the audit's visit count reads (runkeeper/audit.py)
        if self.fast is None or (candidates is not None and self.memory.action_low is None):
            if centre:
                advantage = centred_q(advantage)
            return self.prior(self.raw(obs, advantage, info, phi_s, candidates), update=update,
                              device=self.device, numpy=numpy)
        return self.fast.scores(obs, advantage, info, phi_s, candidates, update, numpy, centre)

    def observe(self, obs: np.ndarray, actions: np.ndarray, delta: np.ndarray, reward: np.ndarray,
                phi_s: np.ndarray, phi_next: np.ndarray, violation: np.ndarray,
                next_qvar: np.ndarray | None = None, absorbing: np.ndarray | None = None) -> None:
        """Feed the memory with transitions and the TD errors the learner computed for them.
        ``absorbing`` (1.0 where s' is absorbing, as a float array) zeroes bheda's next-state spread
        ``next_qvar`` there: next_qvar * (1 - absorbing)."""
        if self.fast is not None:
            return self.fast.observe(obs, actions, delta, reward, phi_s, phi_next, violation, next_qvar, absorbing)
        if next_qvar is not None and absorbing is not None:
            next_qvar = np.asarray(next_qvar) * (1.0 - np.asarray(absorbing))
        self.memory.update(obs, actions, delta, progress_signal(reward, phi_s, phi_next),
                           np.asarray(violation, dtype=np.float64), next_qvar)

    def checkpoint_bytes(self, total_steps: int = 0) -> int:
        """What the hook takes in a checkpoint: the hashed memory's table and projection."""
        return self.memory.nbytes

    def state_dict(self) -> dict:
        return {"prior": self.prior.state_dict(), "memory": self.memory.state_dict()}

    def load_state_dict(self, d: dict) -> None:
        self.prior.load_state_dict(d["prior"])
        self.memory.load_state_dict(d["memory"])
