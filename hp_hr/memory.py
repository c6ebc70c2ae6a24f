"""The experience-statistics memory behind the sub-scores (docs/design.md §3, source 2).

The sub-scores of Sec. III-A need, for every *candidate* action, quantities about an outcome that
has not happened yet: the variance of the TD error, the near-term progress, the visit count, the
rate of safety violations.  Where no exact model exists we estimate them from experience in a
fixed-size table keyed by (SimHash(s), a):

* SimHash (Tang et al., 2017): the k-bit sign pattern of a fixed random projection of the flattened
  observation, so that similar states share a row;
* continuous actions are binned per dimension (``bins`` bins on [-1, 1] after rescaling), and the
  bin pattern is the action key;
* the key (code, action) is hashed into ``size`` slots.  Collisions merge statistics; memory stays
  bounded at ``size * 6 * 8`` bytes (12.6 MB at the default 2**18 slots).

Each slot keeps, with exact Welford/Chan updates:
``count``, the mean and M2 of the TD error delta, the mean progress ``r + max(Phi(s') - Phi(s), 0)``,
the violation rate, and the mean spread ``Var_a' Q(s', a')`` of the next state's values (when the
learner has a Q function; 0 otherwise).  The projection uses its own generator: the memory never
touches the global random streams, so turning HP on or off changes no other random draw.

How a slot the memory has seen little of is read (``unseen``, ``--unseen``): ``zero`` reads the
table as it is, so a slot never visited reads count 0 and every statistic 0; ``shrink`` keeps the
count but reads each statistic as ``(n x + k x_bar) / (n + k)``, pulled towards ``x_bar``, the
count-weighted mean of that statistic over every transition absorbed so far (running sums kept
exactly in ``update``), with the prior strength ``k = SHRINK_K``.  An unseen slot then reads the
visited slots' mean instead of pretending to know that its outcomes are 0.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_MIX = np.uint64(0x9E3779B97F4A7C15)  # an odd 64-bit constant (golden ratio) for multiplicative hashing
_MIX2 = np.uint64(0xBF58476D1CE4E5B9)  # a second one (splitmix64's) for the action key
_ONE, _SHIFT = np.uint64(1), np.uint64(31)

#: the readings of ``--unseen`` (module docstring); ``zero`` is the default
UNSEEN = ("zero", "shrink")
#: shrink's prior strength: the global mean counts as one transition, so an unseen slot reads it
#: exactly while a slot's own statistic already outweighs it after one visit (weight n / (n + 1))
SHRINK_K = 1.0


@dataclass
class SlotStats:
    """Statistics of a batch of (state, action) keys, arrays of shape ``[B, A]``."""

    count: np.ndarray
    delta_mean: np.ndarray
    delta_var: np.ndarray
    progress: np.ndarray
    violation: np.ndarray
    next_qvar: np.ndarray


class HashedMemory:
    """Fixed-size table of per-(SimHash(s), a) statistics; vectorised over the batch."""

    FIELDS = ("count", "delta_mean", "delta_m2", "progress", "violation", "next_qvar")

    def __init__(self, obs_dim: int, bits: int = 32, size: int = 2 ** 18, seed: int = 12345,
                 obs_scale: float = 1.0, action_bins: int = 5, action_low=None, action_high=None,
                 unseen: str = "zero"):
        if not 1 <= bits <= 62:
            raise ValueError(f"memory bits: expected 1..62, got {bits}")
        if unseen not in UNSEEN:
            raise ValueError(f"memory unseen: expected one of {', '.join(UNSEEN)}, got {unseen!r}")
        self.unseen = unseen
        #: shrink's running sums over all absorbed transitions, one per table row: the number of
        #: transitions, then the sums of delta, of M2 (the slots' M2 summed), progress, violation, next_qvar
        self.sums = np.zeros(len(self.FIELDS), dtype=np.float64) if unseen == "shrink" else None
        rng = np.random.default_rng(seed)
        self.proj = rng.standard_normal((obs_dim, bits)).astype(np.float32)
        self._powers = np.int64(1) << np.arange(bits, dtype=np.int64)
        self.size = int(size)
        self._size_u64 = np.uint64(self.size)
        self.obs_scale = float(obs_scale)
        self.table = np.zeros((len(self.FIELDS), self.size), dtype=np.float64)
        self.action_bins = action_bins
        self.action_low = None if action_low is None else np.asarray(action_low, dtype=np.float64)
        self.action_high = None if action_high is None else np.asarray(action_high, dtype=np.float64)

    @property
    def nbytes(self) -> int:
        return int(self.table.nbytes + self.proj.nbytes)

    # ---- keys ------------------------------------------------------------------------------
    def codes(self, obs: np.ndarray) -> np.ndarray:
        """SimHash codes ``[B]`` (uint64) of a batch of observations: bit i is sign(x . proj[:, i])."""
        x = np.asarray(obs, dtype=np.float32).reshape(len(obs), -1)
        if self.obs_scale != 1.0:
            x = x * np.float32(self.obs_scale)
        bits = (x @ self.proj) > 0
        return np.dot(bits, self._powers).astype(np.uint64)  # sum_i bit_i 2^i (int64: bits <= 62)

    def action_keys(self, actions: np.ndarray) -> np.ndarray:
        """Integer action keys: a discrete action is its own key; a continuous one its bin pattern."""
        a = np.asarray(actions)
        if self.action_low is None:
            return a.astype(np.uint64)
        unit = (a - self.action_low) / (self.action_high - self.action_low)          # [..., D] in [0, 1]
        bins = np.clip((unit * self.action_bins).astype(np.int64), 0, self.action_bins - 1)
        radix = self.action_bins ** np.arange(bins.shape[-1], dtype=np.int64)
        return (bins * radix).sum(-1).astype(np.uint64)

    @staticmethod
    def action_mix(action_keys: np.ndarray) -> np.ndarray:
        """The action's half of the slot hash (a caller with fixed candidates may compute it once)."""
        return (np.asarray(action_keys, dtype=np.uint64) + _ONE) * _MIX2

    def slots(self, codes: np.ndarray, action_keys: np.ndarray | None = None,
              action_mix: np.ndarray | None = None) -> np.ndarray:
        """Slot index of each (code, action key); shapes broadcast (pass arrays: uint64 array
        arithmetic wraps around silently, which is what the multiplicative hash wants).
        ``action_mix`` (from ``action_mix``) may replace ``action_keys``."""
        if action_mix is None:
            action_mix = self.action_mix(action_keys)
        h = (np.asarray(codes, dtype=np.uint64) * _MIX) ^ action_mix
        h ^= h >> _SHIFT
        return (h % self._size_u64).astype(np.intp)

    # ---- update ----------------------------------------------------------------------------
    def update(self, obs: np.ndarray, actions: np.ndarray, delta: np.ndarray, progress: np.ndarray,
               violation: np.ndarray, next_qvar: np.ndarray | None = None) -> None:
        """Absorb a batch of transitions.  Repeated keys in one batch are merged exactly (Chan)."""
        idx = self.slots(self.codes(obs), self.action_keys(actions))
        uniq, inv, n_b = np.unique(idx, return_inverse=True, return_counts=True)
        k = len(uniq)
        n_b = n_b.astype(np.float64)

        def batch_mean(values):                       # per-key mean over this batch
            return np.bincount(inv, weights=np.asarray(values, np.float64), minlength=k) / n_b

        d = np.asarray(delta, np.float64)
        mean_d = batch_mean(d)
        m2_b = np.bincount(inv, weights=(d - mean_d[inv]) ** 2, minlength=k)

        t = self.table
        old = t[:, uniq]                              # [6, k]: one gather here, one scatter below
        n_a = old[0]
        n = n_a + n_b
        diff = mean_d - old[1]
        new = np.empty_like(old)
        new[0] = n
        new[1] = old[1] + diff * n_b / n
        new[2] = old[2] + m2_b + diff ** 2 * n_a * n_b / n
        for row, values in ((3, progress), (4, violation), (5, next_qvar)):
            mean_v = 0.0 if values is None else batch_mean(values)
            new[row] = old[row] + (mean_v - old[row]) * n_b / n
        t[:, uniq] = new
        if self.sums is not None:
            self.sums[0] += len(idx)
            self.sums[1] += d.sum()
            self.sums[2] += (new[2] - old[2]).sum()
            for row, values in ((3, progress), (4, violation), (5, next_qvar)):
                if values is not None:
                    self.sums[row] += np.asarray(values, np.float64).sum()

    # ---- query -----------------------------------------------------------------------------
    def query(self, obs: np.ndarray, actions: np.ndarray | None,
              action_mix: np.ndarray | None = None) -> SlotStats:
        """Statistics for every candidate action of every state.

        ``actions``: ``[A]`` (the same discrete candidates for all states, e.g. ``arange(n)``) or
        ``[B, A, ...]`` per-state candidates (continuous: ``[B, K, D]``).  A caller whose candidates
        never change may pass ``action_mix = action_mix(action_keys(actions)[None])`` instead.
        """
        codes = self.codes(obs)[:, None]                                     # [B, 1]
        if action_mix is None:
            keys = self.action_keys(actions)
            action_mix = self.action_mix(keys[None, :] if keys.ndim == 1 else keys)   # [B or 1, A]
        idx = self.slots(codes, action_mix=action_mix)                       # [B, A]
        rows = self.table[:, idx]                                            # [6, B, A]
        count = rows[0]
        var = rows[2] / np.maximum(count, 1.0)        # M2 is exactly 0 while count <= 1: variance 0 there
        stats = [rows[1], var, rows[3], rows[4], rows[5]]
        if self.sums is not None:                     # shrink: (n x + k x_bar) / (n + k)
            x_bar = self.sums[1:] / max(self.sums[0], 1.0)   # the M2 sum over N is the slots' mean variance
            stats = [(count * x + SHRINK_K * xb) / (count + SHRINK_K) for x, xb in zip(stats, x_bar)]
        return SlotStats(count, *stats)

    def state_dict(self) -> dict:
        d = {"table": self.table.copy(), "proj": self.proj.copy()}
        if self.sums is not None:
            d["sums"] = self.sums.copy()
        return d

    def load_state_dict(self, d: dict) -> None:
        self.table = np.array(d["table"], dtype=np.float64)
        self.proj = np.array(d["proj"], dtype=np.float32)
        if self.sums is not None:
            if "sums" in d:
                self.sums = np.array(d["sums"], dtype=np.float64)
            else:                                     # a checkpoint written without shrink: rebuild from the table
                t, n = self.table, self.table[0]
                self.sums = np.array([n.sum(), (n * t[1]).sum(), t[2].sum(), (n * t[3]).sum(),
                                      (n * t[4]).sum(), (n * t[5]).sum()])
