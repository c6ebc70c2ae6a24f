"""Compiled (numba) versions of the prior's per-decision path, beside the numpy reference.

The numpy code in ``memory.py``, ``subscores.py`` and ``prior.py`` is the readable definition of
what HP computes.  It runs some fifty small numpy calls per decision, each on a few dozen numbers,
and at one env and a cheap decision (DQN, A2C) those calls' fixed cost is most of the prior's
price.  The functions here do the same arithmetic in loops that numba compiles, one call per
stage:

* ``scaled_f32``      the cast to float32 and the 1/255 scale of a batch before its projection,
                      written into a buffer the caller keeps;
* ``codes_of``        the SimHash code of each row from its projection ``x @ proj`` (the projection
                      itself stays numpy's BLAS call, so the rounding of the float32 dot products,
                      and therefore every sign bit, is the reference's);
* ``centred``         DQN's A_hat = Q - mean_a Q, with numpy's own summation order;
* ``frame_step``      image frames: each env's projection carried from its last frame to the new
                      one by the changed pixels alone (see ``hp_hr/speed/fast.py``);
* ``raw_discrete`` / ``raw_per_state``   slot hash, table gather, variance and the four raw
                      sub-scores (``HashedMemory.query`` + ``raw_subscores``);
* ``normalise``       the running z-score update, the z-score and the clip
                      (``RunningNorm.update`` + ``HeuristicPrior.normalise``);
* ``update_table``    the memory's Chan/Welford merge of a batch (``HashedMemory.update``);
* ``continuous_mix``  a continuous action's bin pattern and its half of the slot hash.

Every operation is the reference's IEEE operation in the reference's order (sums run over the
rows in input order, as numpy's axis-0 reductions, ``np.bincount`` and this ``einsum`` do; no
fast-math, no fused multiply-add), so the results are bit for bit the same:
``tests/test_kernels.py`` checks that on random streams and on real runs.  A row sum
(``np.add.reduce``) is not a plain left-to-right loop in numpy but its pairwise summation, which
``pairwise_sum`` copies; the tests compare it with numpy's own results, so a numpy that changed its
order would fail them, not drift.  The weighted sum ``h_hat @ w`` stays numpy's: it goes to BLAS,
whose order depends on the shapes (a gemv adds the four products in pairs, a dot product in a row).

A run takes these kernels with ``--fast-prior`` (``hp_hr/speed/__init__.py`` says how the path is
chosen).  numba is optional: without it ``--fast-prior`` warns and runs the numpy reference.
Compiled code is cached beside this file (``__pycache__``), so a new process pays the compilation
once per machine, not once per run.
"""
from __future__ import annotations

import numpy as np

try:                                           # optional dependency (requirements.txt pins it)
    import numba
except ImportError:                            # pragma: no cover - exercised where numba is absent
    numba = None

AVAILABLE = numba is not None

_MIX = np.uint64(0x9E3779B97F4A7C15)           # the constants of hp_hr/memory.py
_MIX2 = np.uint64(0xBF58476D1CE4E5B9)
_ONE = np.uint64(1)
_SHIFT = np.uint64(31)


def _jit(fn):
    return numba.njit(cache=True, nogil=True)(fn) if AVAILABLE else fn


@_jit
def scaled_f32(x, scale, out):
    """``out[b, i] = float32(x[b, i]) * scale`` (``scale`` a float32; 1 skips the product): the
    reference's ``np.asarray(obs, float32) * float32(obs_scale)``, one IEEE product per element,
    into ``out`` ``[B, d]``, which is returned."""
    n, d = x.shape
    for b in range(n):
        for i in range(d):
            v = np.float32(x[b, i])
            out[b, i] = v * scale if scale != 1.0 else v
    return out


#: the longest row ``pairwise_sum`` adds; numpy splits longer ones in halves recursively, which a
#: cached numba function cannot do (a cached caller of a recursive function crashes on loading)
PAIRWISE_MAX = 128


@_jit
def pairwise_sum(a, lo, n):
    """``a[lo:lo + n]`` (n <= ``PAIRWISE_MAX``) summed in numpy's order (its ``pairwise_sum``: a
    plain loop below 8 terms, else eight interleaved partial sums), in ``a``'s own precision."""
    res = a[lo] - a[lo]                            # 0 in a's dtype
    if n < 8:
        for i in range(n):
            res += a[lo + i]
        return res
    r = a[lo:lo + 8].copy()
    i = 8
    while i < n - n % 8:
        for j in range(8):
            r[j] += a[lo + i + j]
        i += 8
    res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@_jit
def centred(q):
    """``q - np.add.reduce(q, axis=1, keepdims=True) / A`` in ``q``'s precision, as float64 ``[B, A]``
    (DQN's danda input A_hat = Q - mean_a Q, ``subscores.centred_q``), for A <= ``PAIRWISE_MAX``."""
    n, n_act = q.shape
    out = np.empty((n, n_act))
    for b in range(n):
        row = q[b].copy()                          # contiguous, whatever q's strides
        den = np.empty(1, row.dtype)
        den[0] = n_act                             # the count in q's dtype, as numpy divides by it
        m = pairwise_sum(row, 0, n_act) / den[0]
        for a in range(n_act):
            out[b, a] = row[a] - m
    return out


@_jit
def codes_of(y):
    """SimHash codes ``[B]`` (uint64) from the projections ``y = x @ proj`` ``[B, bits]``: bit i is y_i > 0."""
    n, bits = y.shape
    out = np.empty(n, np.uint64)
    for b in range(n):
        c = np.uint64(0)
        for i in range(bits):
            if y[b, i] > 0:
                c |= _ONE << np.uint64(i)
        out[b] = c
    return out


@_jit
def frame_step(x, proj, prev, y, age, refresh):
    """Bring each row's kept projection ``y[b]`` (float64) from its last frame ``prev[b]`` to the
    frame ``x[b]`` (uint8, ``[B, d]``) by adding the changed pixels' terms (x_i - prev_i) proj_i.

    From one step to the next an env's frame changes in a few pixels, so this costs a fraction of a
    full projection.  Rows with no frame yet (``age[b] < 0``), with more than an eighth of the frame
    changed (a new episode; a turn of MiniGrid's egocentric view), or ``refresh`` steps old are left
    for a full projection: the returned mask marks them.  ``prev``, ``y`` and ``age`` of the other
    rows are updated in place.  (An eighth, not more: inside an h-a2c DoorKey-8x8 run a call's full
    projections cost about the same for one row as for several, since streaming the 1.5 MB
    projection dominates, while the changed pixels' loop grows with their number: in one run each a
    quarter cost 286 us per call of 8 envs, an eighth 231 us, a gap within the runs' noise.)"""
    n, d = x.shape
    bits = proj.shape[1]
    full = np.zeros(n, np.bool_)
    changed = np.empty(d // 8 + 1, np.intp)
    for b in range(n):
        if age[b] < 0 or age[b] >= refresh:
            full[b] = True
            continue
        k = 0
        for i in range(d):
            if x[b, i] != prev[b, i]:
                if k == changed.shape[0]:
                    full[b] = True
                    break
                changed[k] = i
                k += 1
        if full[b]:
            continue
        for r in range(k):
            i = changed[r]
            dv = float(x[b, i]) - float(prev[b, i])
            prev[b, i] = x[b, i]
            for j in range(bits):
                y[b, j] += dv * proj[i, j]
        age[b] += 1
    return full


@_jit
def _slot(code_mix, action_mix, size):
    h = code_mix ^ action_mix
    h ^= h >> _SHIFT
    return np.intp(h % size)


@_jit
def _fill(raw, b, a, table, s, a_hat, has_adv, prog, viol, has_la, eta, kappa):
    """The four raw sub-scores of (b, a) from table slot ``s`` (subscores.raw_subscores, term by term)."""
    count = table[0, s]
    var = table[2, s] / (count if not count < 1.0 else 1.0)      # np.maximum(count, 1.0)
    if not has_la:
        viol = table[4, s]
        prog = table[3, s]
    raw[b, a, 0] = -var - eta * viol                                # sama
    raw[b, a, 1] = prog                                             # dana
    raw[b, a, 2] = 1.0 / np.sqrt(count + 1.0) + table[5, s]         # bheda
    if not has_adv:
        a_hat = table[1, s]
    raw[b, a, 3] = a_hat - kappa * var                              # danda


@_jit
def raw_discrete(codes, cand_mix, table, size, adv, has_adv, la_r, la_phi, la_v, phi_s, has_la, eta, kappa):
    """Raw sub-scores ``[B, A, 4]`` for the fixed discrete candidates (``cand_mix`` ``[1, A]``).

    ``adv`` ``[B, A]`` float64 (read when ``has_adv``); ``la_*`` ``[B, A]`` and ``phi_s`` ``[B]``
    (read when ``has_la``)."""
    n = codes.shape[0]
    n_act = cand_mix.shape[1]
    raw = np.empty((n, n_act, 4))
    for b in range(n):
        hc = codes[b] * _MIX
        for a in range(n_act):
            s = _slot(hc, cand_mix[0, a], size)
            prog = 0.0
            viol = 0.0
            if has_la:
                d = la_phi[b, a] - phi_s[b]
                prog = la_r[b, a] + (d if (d >= 0.0 or d != d) else 0.0)     # np.maximum(d, 0.0)
                viol = 1.0 if la_v[b, a] else 0.0
            _fill(raw, b, a, table, s, adv[b, a] if has_adv else 0.0, has_adv, prog, viol, has_la, eta, kappa)
    return raw


@_jit
def raw_per_state(codes, mix, table, size, adv, has_adv, eta, kappa):
    """Raw sub-scores ``[B, K, 4]`` for per-state candidates whose action halves of the hash are
    ``mix`` ``[B, K]`` (continuous control; no lookahead)."""
    n, k = mix.shape
    raw = np.empty((n, k, 4))
    for b in range(n):
        hc = codes[b] * _MIX
        for a in range(k):
            s = _slot(hc, mix[b, a], size)
            _fill(raw, b, a, table, s, adv[b, a] if has_adv else 0.0, has_adv, 0.0, 0.0, False, eta, kappa)
    return raw


@_jit
def decide_discrete(y, cand_mix, table, size, adv, has_adv, centre, la_r, la_phi, la_v, phi_s, has_la, eta, kappa,
                    mean, var, std, count, eps, clip, update):
    """One decision, discrete actions: codes from the projections ``y``, raw sub-scores, z-score.
    ``adv`` is danda's A_hat, or with ``centre`` the Q-values it is centred from (``centred``).
    Returns (codes ``[B]``, h_hat ``[B, A, 4]``, the running count)."""
    codes = codes_of(y)
    a_hat = centred(adv) if centre else adv.astype(np.float64)
    raw = raw_discrete(codes, cand_mix, table, size, a_hat, has_adv, la_r, la_phi, la_v, phi_s, has_la, eta, kappa)
    h, count = normalise(raw.reshape(-1, 4), mean, var, std, count, eps, clip, update)
    return codes, h.reshape(raw.shape), count


@_jit
def decide_per_state(y, actions, low, high, nbins, table, size, adv, has_adv, eta, kappa,
                     mean, var, std, count, eps, clip, update):
    """One decision over per-state continuous candidates ``actions`` ``[B, K, D]``.
    Returns (codes ``[B]``, h_hat ``[B, K, 4]``, the running count)."""
    codes = codes_of(y)
    n, k, dim = actions.shape
    mix = continuous_mix(actions.reshape(n * k, dim), low, high, nbins).reshape(n, k)
    raw = raw_per_state(codes, mix, table, size, adv, has_adv, eta, kappa)
    h, count = normalise(raw.reshape(-1, 4), mean, var, std, count, eps, clip, update)
    return codes, h.reshape(raw.shape), count


@_jit
def continuous_mix(actions, low, high, nbins):
    """The action half of the slot hash of continuous actions ``[N, D]``: per-dimension bins on
    [low, high] (``nbins`` of them), the bin pattern as a base-``nbins`` number, then mixed."""
    n, dim = actions.shape
    out = np.empty(n, np.uint64)
    for i in range(n):
        key = np.int64(0)
        radix = np.int64(1)
        for d in range(dim):
            unit = (actions[i, d] - low[d]) / (high[d] - low[d])
            j = np.int64(unit * nbins)                  # truncation toward 0, as ndarray.astype(int64)
            if j < 0:
                j = 0
            elif j > nbins - 1:
                j = nbins - 1
            key += j * radix
            radix *= nbins
        out[i] = (np.uint64(key) + _ONE) * _MIX2
    return out


@_jit
def normalise(x, mean, var, std, count, eps, clip, update):
    """z-score ``x`` ``[N, K]`` against the running statistics, after absorbing it when ``update``.

    ``mean``, ``var`` and ``std`` are updated in place (RunningNorm.update); returns
    (h_hat ``[N, K]``, the new count)."""
    n, k = x.shape
    if update and n > 0:
        b_mean = x[0].copy()                            # np.add.reduce over axis 0: row after row
        for i in range(1, n):
            for j in range(k):
                b_mean[j] += x[i, j]
        for j in range(k):
            b_mean[j] /= n
        b_m2 = np.zeros(k)                              # einsum("ij,ij->j"): row after row, from 0
        for i in range(n):
            for j in range(k):
                d = x[i, j] - b_mean[j]
                b_m2[j] += d * d
        tot = count + n
        w_old = count * n / tot
        w_new = n / tot
        for j in range(k):
            delta = b_mean[j] - mean[j]
            v = var[j] * count
            v += b_m2[j] + delta * delta * w_old
            var[j] = v / tot
            mean[j] += delta * w_new
            std[j] = np.sqrt(var[j] + eps)
        count = tot
    h = np.empty((n, k))
    for i in range(n):
        for j in range(k):
            z = (x[i, j] - mean[j]) / std[j]
            if z < -clip:                               # np.maximum / np.minimum: NaN stays NaN
                z = -clip
            if z > clip:
                z = clip
            h[i, j] = z
    return h, count


@_jit
def update_table(table, size, codes, actions, discrete, delta, reward, phi_s, phi_next, violation, next_qvar,
                 has_qvar, absorbing, has_absorbing):
    """Absorb a batch of transitions into the table (PriorHook.observe -> HashedMemory.update, exactly).

    ``codes`` ``[N]`` are the states' SimHash codes; ``actions`` ``[N]`` the discrete actions
    (``discrete``) or the continuous actions' halves of the hash (``continuous_mix``).  The progress
    r + max(Phi(s') - Phi(s), 0) is formed here as ``progress_signal`` forms it (the difference in the
    inputs' own precision).  Per slot, the batch's sums run over the rows in input order (as
    ``np.bincount``); the merge with the slot's old statistics is Chan's.  ``next_qvar`` is read when
    ``has_qvar`` (else 0), times 1 - ``absorbing`` in its own precision when ``has_absorbing``
    (``PriorHook.observe``)."""
    n = codes.shape[0]
    if n == 0:
        return
    idx = np.empty(n, np.intp)
    progress = np.empty(n)
    for i in range(n):
        mix = np.uint64(actions[i])
        if discrete:
            mix = (mix + _ONE) * _MIX2
        idx[i] = _slot(codes[i] * _MIX, mix, size)
        d = phi_next[i] - phi_s[i]
        progress[i] = float(reward[i]) + (d if (d >= 0.0 or d != d) else 0.0)
    one = np.ones(1, absorbing.dtype)[0]
    order = np.argsort(idx, kind="mergesort")           # stable: each slot's rows stay in input order
    start = 0
    while start < n:
        s = idx[order[start]]
        stop = start
        while stop < n and idx[order[stop]] == s:
            stop += 1
        n_b = float(stop - start)
        sd = 0.0
        sp = 0.0
        sv = 0.0
        sq = 0.0
        for r in range(start, stop):
            i = order[r]
            sd += float(delta[i])
            sp += progress[i]
            sv += 1.0 * violation[i]                    # bool or float
            if has_qvar:
                if has_absorbing:                               # (1 - absorbing) in absorbing's dtype
                    sq += float(next_qvar[i] * (one - absorbing[i]))
                else:
                    sq += float(next_qvar[i])
        mean_d = sd / n_b
        m2_b = 0.0
        for r in range(start, stop):
            e = float(delta[order[r]]) - mean_d
            m2_b += e * e
        n_a = table[0, s]
        tot = n_a + n_b
        diff = mean_d - table[1, s]
        table[0, s] = tot
        table[1, s] = table[1, s] + diff * n_b / tot
        table[2, s] = table[2, s] + m2_b + diff * diff * n_a * n_b / tot
        means = (sp / n_b, sv / n_b, sq / n_b if has_qvar else 0.0)
        for row in range(3):
            old = table[3 + row, s]
            table[3 + row, s] = old + (means[row] - old) * n_b / tot
        start = stop
