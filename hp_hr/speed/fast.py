"""The prior's compiled path: what ``PriorHook.scores`` and ``observe`` run under ``--fast-prior``.

It computes what the numpy reference computes (``PriorHook.raw``, ``HeuristicPrior.__call__``,
``HashedMemory.update``), with the stages of ``hp_hr/speed/kernels.py``, and hashes each state once:

* **Decisions.**  The cast and scale of the observations into a kept buffer (compiled), one BLAS
  projection for the SimHash bits into another (the reference's own product), then one compiled
  call -- DQN's centring of Q where asked, slot hash + table gather + raw sub-scores, the running
  z-score and the clip -- and the reference's ``h_hat @ w``: four calls where the reference makes
  about fifty.  Same bits as the reference.
* **Updates.**  The decisions' codes are kept; when the batch the learner then absorbs is exactly
  the observations it acted on since the last update (A2C's and PPO's rollouts), they are reused
  instead of hashing the batch again.  Replay batches (DQN, SAC) are hashed afresh.
* **Image frames** (uint8 observations of >= 1,024 bytes: Sokoban, MiniGrid, CoinRun).  There the
  projection is most of a decision's cost, so at decisions each env's projection is kept (float64)
  and carried to the next frame by the pixels that changed (``kernels.frame_step``); a new episode,
  and every ``FRAME_REFRESH`` steps, gets a float32 projection as in the reference (by torch's BLAS).  The increments are exact
  to float64 rounding, so the projection differs from a fresh float32 one by float32 rounding, as
  the reference's own projections of one state do from one batch size to another (BLAS's last bits
  depend on the batch: a state can get different float32 projections at a decision of 8 envs and in
  an update of 40 rows).  The codes are the signs, so the two paths give the same codes except where
  a projection lies within float32 rounding of 0, about 1e-6 of its spread; tests/test_kernels.py
  checks the codes on real frames.
"""
from __future__ import annotations

import numpy as np
import torch

from hp_hr.speed import kernels
from hp_hr.subscores import centred_q, lookahead_from_info

_NO_F = np.zeros((1, 1))                  # stand-ins for absent arrays (the kernels take fixed types)
_NO_B = np.zeros((1, 1), dtype=bool)
_NO_1 = np.zeros(1)
PENDING_MAX = 4096                        # decisions whose codes are kept for the next update
FRAME_REFRESH = 256                       # a frame's projection is recomputed in full this often


class CompiledPath:
    """Per-hook state of the compiled path (kept codes, per-env frames) and its two entry points."""

    def __init__(self, hook, frames: bool):
        self.hook = hook
        self.frames = frames
        self.pending: list[tuple[np.ndarray, np.ndarray]] = []     # (obs, codes) of recent decisions
        self._frame_state = None          # (prev frames [B, d], projections [B, bits] float64, ages [B])
        self._buffers: dict = {}          # rows -> (scaled obs [B, d], projections [B, bits], the proj used)
        self._scale = np.float32(hook.memory.obs_scale)

    # ---- hashing ----------------------------------------------------------------------------
    def projections(self, obs: np.ndarray, decision: bool) -> np.ndarray:
        """The SimHash projections ``[B, bits]`` whose signs are the codes: for frames at decisions
        each env's carried projection, otherwise ``HashedMemory.codes``'s own float32 product."""
        if self.frames and decision:
            return self._frame_projections(np.ascontiguousarray(obs).reshape(len(obs), -1))
        proj = self.hook.memory.proj
        obs = (obs if isinstance(obs, np.ndarray) else np.asarray(obs)).reshape(len(obs), -1)
        buf = self._buffers.get(len(obs))
        if buf is None or buf[2] is not proj:                      # a new batch size, or a loaded memory
            buf = self._buffers[len(obs)] = (np.empty(obs.shape, np.float32),
                                             np.empty((len(obs), proj.shape[1]), np.float32), proj)
        # the reference's float32 cast and scale (compiled; float32 observations at scale 1 need
        # neither), then its BLAS product, into kept buffers (read at once, before the next call)
        x = obs if obs.dtype == np.float32 and self._scale == 1.0 else kernels.scaled_f32(obs, self._scale, buf[0])
        return np.matmul(x, proj, out=buf[1])

    def _frame_projections(self, x: np.ndarray) -> np.ndarray:
        """Each env's projection of its frame ``x[b]``: carried forward by the changed pixels
        (``kernels.frame_step``), or, for new episodes and every ``FRAME_REFRESH`` steps, a float32
        projection of the frame as the reference's (unscaled: the 1/255 changes no sign)."""
        proj = self.hook.memory.proj
        st = self._frame_state
        if st is None or st[0].shape != x.shape or st[3] is not proj:   # new shape, or a loaded memory
            st = self._frame_state = (np.empty_like(x), np.empty((len(x), proj.shape[1])),
                                      np.full(len(x), -1, dtype=np.int64), proj, torch.from_numpy(proj))
        prev, y, age = st[:3]
        full = kernels.frame_step(x, proj, prev, y, age, FRAME_REFRESH)
        if full.any():
            rows = np.flatnonzero(full)
            fresh = x[rows]
            # float32 product by torch's BLAS: at these shapes twice as fast as numpy's (which packs
            # the whole projection at every call); its last bits differ, its signs are the same
            y[rows] = (torch.from_numpy(fresh).float() @ st[4]).numpy()
            prev[rows] = fresh
            age[rows] = 0
        return y

    def remember(self, obs: np.ndarray, codes: np.ndarray) -> None:
        if len(self.pending) >= PENDING_MAX:               # a learner that never feeds its decisions back
            self.pending.clear()
        self.pending.append((obs, codes))

    def codes_for_update(self, obs: np.ndarray) -> np.ndarray:
        """The decisions' codes where ``obs`` is exactly the observations of the decisions since the
        last update, in order (a rollout); otherwise the batch's own."""
        pending, self.pending = self.pending, []
        if pending and sum(len(o) for o, _ in pending) == len(obs):
            start = 0
            for o, _ in pending:
                if not np.array_equal(obs[start:start + len(o)], o):
                    break
                start += len(o)
            else:
                return pending[0][1] if len(pending) == 1 else np.concatenate([c for _, c in pending])
        return kernels.codes_of(self.projections(obs, decision=False))

    # ---- the two entry points ---------------------------------------------------------------
    def scores(self, obs, advantage, info, phi_s, candidates, update: bool, numpy: bool, centre: bool = False):
        hook = self.hook
        mem, prior, norm = hook.memory, hook.prior, hook.prior.norm
        y = self.projections(obs, decision=True)
        has_adv = advantage is not None
        if centre and not (isinstance(advantage, np.ndarray) and advantage.shape[1] <= kernels.PAIRWISE_MAX):
            advantage, centre = centred_q(advantage), False        # the reference's centring
        if centre:
            adv = advantage                                        # Q itself: the kernel centres it
        else:
            adv = np.ascontiguousarray(advantage, dtype=np.float64) if has_adv else _NO_F
        upd = update and not norm.frozen
        if candidates is None:
            la = (None, None, None)
            if info is not None and "la_reward" in info:
                la = lookahead_from_info(info, hook.n_actions, len(obs))
            if la[0] is None:
                codes, h_hat, norm.count = kernels.decide_discrete(
                    y, hook._cand_mix, mem.table, mem._size_u64, adv, has_adv, centre, _NO_F, _NO_F, _NO_B, _NO_1,
                    False, hook.eta, hook.kappa, norm.mean, norm.var, norm._std, norm.count, norm.eps, prior.clip, upd)
            else:
                codes, h_hat, norm.count = kernels.decide_discrete(
                    y, hook._cand_mix, mem.table, mem._size_u64, adv, has_adv, centre, np.ascontiguousarray(la[0]),
                    np.ascontiguousarray(la[1]), np.ascontiguousarray(la[2]),
                    np.ascontiguousarray(phi_s, dtype=np.float64), True,
                    hook.eta, hook.kappa, norm.mean, norm.var, norm._std, norm.count, norm.eps, prior.clip, upd)
        else:
            codes, h_hat, norm.count = kernels.decide_per_state(
                y, np.ascontiguousarray(candidates), mem.action_low, mem.action_high, mem.action_bins, mem.table,
                mem._size_u64, adv, has_adv, hook.eta, hook.kappa, norm.mean, norm.var, norm._std, norm.count,
                norm.eps, prior.clip, upd)
        self.remember(obs, codes)
        hp = prior.score(h_hat)                            # h_hat @ w: the reference's own call
        if numpy:
            return hp, h_hat
        return (torch.from_numpy(hp.astype(np.float32)).to(hook.device),
                torch.from_numpy(h_hat.astype(np.float32)).to(hook.device))

    def observe(self, obs, actions, delta, reward, phi_s, phi_next, violation, next_qvar, absorbing=None) -> None:
        mem = self.hook.memory
        codes = self.codes_for_update(obs)
        acts = np.asarray(actions)
        discrete = mem.action_low is None
        if not discrete:
            acts = kernels.continuous_mix(np.ascontiguousarray(acts.reshape(len(acts), -1)), mem.action_low,
                                          mem.action_high, mem.action_bins)
        has_q, has_abs = next_qvar is not None, next_qvar is not None and absorbing is not None
        arrays = [a if isinstance(a, np.ndarray) else np.asarray(a)
                  for a in (delta, reward, phi_s, phi_next, violation)]
        kernels.update_table(mem.table, mem._size_u64, codes, acts, discrete, *arrays,
                             np.asarray(next_qvar) if has_q else _NO_1, has_q,
                             np.asarray(absorbing) if has_abs else _NO_1, has_abs)
