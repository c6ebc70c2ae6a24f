"""HR: the potential Phi(s) and potential-based shaping (paper Sec. III-B, Lemma 1 of Sec. III-C).

    Phi(s)  = sum_j alpha_j * psi_j(s),     psi_j(s) in [0, 1],  alpha on the simplex
    r'_t    = r_t + lambda * dPhi_t    with the potential's change  dPhi_t = gamma * Phi(next) - Phi(now)

Three pieces live here:

* ``PredicateSet`` -- the contract every task's named predicates follow (``predicates/*.py``).
* ``PredicateWrapper`` -- a gymnasium wrapper that evaluates the predicates on every reset and step
  inside the env (so it also runs inside vector-env workers) and reports them through ``info``:
  ``info["psi"]`` (J values), ``info["phi"]``, ``info["violation"]`` and, where the task has a cheap
  exact model, the per-action lookahead ``info["la_reward"]``, ``info["la_phi"]``,
  ``info["la_violation"]`` (docs/design.md §3, source 1).
* ``shaped_reward`` / ``next_potential`` / ``phi_increments`` -- the shaping term of Sec. III-B with the
  episodic reading of docs/design.md §2: a *terminated* episode's absorbing state has Phi = 0, a
  *truncated* one keeps the potential of its real final observation.
"""
from __future__ import annotations

from typing import Any, Sequence

import gymnasium as gym
import numpy as np


class PredicateError(ValueError):
    """A task's (or a user's) predicate set broke its contract: wrong shape, or a value outside [0, 1]."""


def check_simplex(values: Sequence[float], length: int, name: str) -> np.ndarray:
    """Return ``values`` as a float64 array after checking it lies on the simplex.

    Raises ``ValueError`` with a message that names the argument, what was expected and what to do.
    """
    arr = np.asarray(list(values), dtype=np.float64)
    if arr.ndim != 1 or arr.shape[0] != length:
        raise ValueError(f"{name}: expected {length} comma-separated numbers, got {arr.shape[0] if arr.ndim == 1 else arr.shape}"
                         f" ({list(values)}); give one weight per component")
    if not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise ValueError(f"{name}: weights must be finite and >= 0, got {arr.tolist()}")
    if abs(arr.sum() - 1.0) > 1e-6:
        raise ValueError(f"{name}: weights must sum to 1 (the simplex of Sec. III-A/B), got sum {arr.sum():.6g}"
                         f" for {arr.tolist()}; rescale them")
    return arr


class PredicateSet:
    """Named predicates psi_j(s) in [0, 1] of one task, plus its safety predicates and lookahead.

    A task module subclasses this.  One instance belongs to one env instance, so it may keep state
    across steps (e.g. a window of recent actions for a "no useless loop" predicate).  Every method
    receives the *wrapped* env; use ``env.unwrapped`` to read emulator RAM or grid state.
    """

    #: names of psi_1..psi_J, in the order ``psi`` returns them
    names: tuple[str, ...] = ()
    #: True where ``lookahead`` returns per-action predictions (an exact, cheap model exists)
    has_lookahead: bool = False

    def reset(self, env: gym.Env, obs: Any, info: dict) -> None:
        """Called after every ``env.reset``; clear per-episode state here."""

    def psi(self, env: gym.Env, obs: Any, info: dict) -> np.ndarray:
        """The J predicate values of the current state, each in [0, 1] (float64 array)."""
        return np.zeros(0, dtype=np.float64)

    def violation(self, env: gym.Env, obs: Any, info: dict, action: Any) -> bool:
        """True when the transition that led to ``obs`` violated a safety predicate."""
        return False

    def observe_step(self, env: gym.Env, obs: Any, info: dict, action: Any) -> None:
        """Called after every step *before* ``psi``/``violation``; update stateful predicates here."""

    def lookahead(self, env: gym.Env) -> dict[str, np.ndarray] | None:
        """Per-action predictions for the current state, or None.

        Returns ``{"reward": [A], "psi_next": [A, J], "violation": [A] (bool)}``; must not change
        the env's state or draw from its random generator.
        """
        return None


class NoPredicates(PredicateSet):
    """Any task without predicates: Phi = 0, no safety predicates (docs/design.md §4)."""


class PredicateWrapper(gym.Wrapper):
    """Evaluates a task's predicates on every reset/step and reports them in ``info`` (see module doc)."""

    def __init__(self, env: gym.Env, predicates: PredicateSet, alpha: Sequence[float] | None = None):
        super().__init__(env)
        self.predicates = predicates
        n = len(predicates.names)
        self.alpha = check_simplex(alpha, n, "alpha") if alpha is not None else (
            np.full(n, 1.0 / n) if n else np.zeros(0))
        self._psi_shape = (n,)

    def _annotate(self, obs: Any, info: dict, action: Any = None, stepped: bool = False) -> dict:
        try:
            return self._annotated(obs, info, action, stepped)
        except PredicateError:
            raise
        except Exception as exc:         # a user's predicate that raises, or returns text: one clear error
            raise PredicateError(f"predicates {type(self.predicates).__name__}: evaluating them raised "
                                 f"{type(exc).__name__}: {exc}") from exc

    def _annotated(self, obs: Any, info: dict, action: Any, stepped: bool) -> dict:
        info = dict(info)
        psi = np.asarray(self.predicates.psi(self.env, obs, info), dtype=np.float64)
        # the range check on a Python list: a few J values, where numpy's per-call cost dominates
        # (this runs on every env step of every run; bench/overhead.py). NaN fails it as it should.
        if psi.shape != self._psi_shape or not all(0.0 <= v <= 1.0 for v in psi.tolist()):
            self._bad_psi(psi)
        info["psi"] = psi
        info["phi"] = float(psi.dot(self.alpha)) if psi.size else 0.0
        info["violation"] = bool(self.predicates.violation(self.env, obs, info, action)) if stepped else False
        if self.predicates.has_lookahead:
            la = self.predicates.lookahead(self.env)
            if la is not None:
                info["la_reward"] = np.asarray(la["reward"], dtype=np.float64)
                info["la_phi"] = np.asarray(la["psi_next"], dtype=np.float64) @ self.alpha if psi.size else \
                    np.zeros(len(la["reward"]))
                info["la_violation"] = np.asarray(la["violation"], dtype=bool)
        return info

    def _bad_psi(self, psi: np.ndarray) -> None:
        names = self.predicates.names
        if psi.shape != (len(names),):
            raise PredicateError(f"predicates {type(self.predicates).__name__}: psi returned shape {psi.shape},"
                             f" expected ({len(names)},) for {names}")
        bad = [f"{n}={v!r}" for n, v in zip(names, psi.tolist()) if not 0.0 <= v <= 1.0]
        raise PredicateError(f"predicates {type(self.predicates).__name__}: every psi_j must lie in [0, 1]"
                         f" (Sec. III-B); got {', '.join(bad)}")

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._call(self.predicates.reset, obs, info)
        return obs, self._annotate(obs, info)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._call(self.predicates.observe_step, obs, info, action)
        return obs, reward, terminated, truncated, self._annotate(obs, info, action, stepped=True)

    def _call(self, method, *args) -> None:
        try:
            method(self.env, *args)
        except Exception as exc:         # noqa: BLE001 -- a user's predicate code: name it, one line
            raise PredicateError(f"predicates {type(self.predicates).__name__}: {method.__name__} raised "
                                 f"{type(exc).__name__}: {exc}") from exc


# --------------------------------------------------------------------------------------------
# Shaping (Sec. III-B) with the episodic reading of docs/design.md §2
# --------------------------------------------------------------------------------------------

def final_info_field(info: dict, key: str, done: np.ndarray, default: float = 0.0) -> np.ndarray:
    """``info[key]`` per sub-env of a vector env, taking the final step's value where an episode ended.

    With gymnasium's SAME_STEP autoreset the observation (and ``info``) returned for an ended
    sub-env already belong to the next episode; the real final ones sit in ``info["final_info"]``.
    """
    done = np.asarray(done, dtype=bool)
    out = np.array(info[key], copy=True) if key in info else np.full(done.shape, default)
    final = info.get("final_info")
    if final is not None and key in final and done.any():
        sel = done & np.asarray(final.get("_" + key, done), dtype=bool)
        out[sel] = np.asarray(final[key])[sel]
    return out


def vector_phi(info: dict, num_envs: int) -> np.ndarray:
    """Phi of the observations a vector env just returned (zeros when the task has no predicates)."""
    if "phi" not in info:
        return np.zeros(num_envs)
    return np.asarray(info["phi"], dtype=np.float64)


def next_potential(info: dict, terminated: np.ndarray, truncated: np.ndarray) -> np.ndarray:
    """Phi(s') for the transition a vector env just made, per sub-env.

    * ongoing episode: Phi of the returned observation;
    * truncated (time limit): Phi of the real final observation (from ``final_info``);
    * terminated: 0 -- the absorbing state's potential, without which Lemma 1 fails for episodic
      tasks (tests/test_potential.py shows the counter-example).
    """
    terminated = np.asarray(terminated, dtype=bool)
    truncated = np.asarray(truncated, dtype=bool)
    phi = final_info_field(info, "phi", terminated | truncated).astype(np.float64)
    phi[terminated] = 0.0
    return phi


def shaped_reward(reward: np.ndarray, phi_s: np.ndarray, phi_next: np.ndarray, gamma: float,
                  lam: float) -> np.ndarray:
    """r' = r + lambda * dPhi,  dPhi = gamma * Phi(s') - Phi(s)   (Sec. III-B; Alg. 1 l.8, Alg. 2 l.6).

    ``phi_next`` must already be 0 where the episode terminated (see ``next_potential``).
    With ``lam == 0`` the reward is returned unchanged, bit for bit.
    """
    reward = np.asarray(reward, dtype=np.float64)
    if lam == 0.0:
        return reward
    return reward + lam * (gamma * np.asarray(phi_next) - np.asarray(phi_s))


def phi_increments(psi_s: np.ndarray, psi_next: np.ndarray, alpha: np.ndarray, gamma: float,
                   lam: float, terminated: np.ndarray | bool = False) -> np.ndarray:
    """Split the shaping term into named per-predicate increments (Sec. III-D, Fig. 1b).

    Returns ``lam * alpha_j * (gamma * psi_j(s') - psi_j(s))`` with shape ``[..., J]``; summed over
    j it equals ``shaped_reward(...) - r`` exactly.  ``psi_next`` is taken as 0 where terminated.
    """
    psi_s = np.asarray(psi_s, dtype=np.float64)
    psi_next = np.asarray(psi_next, dtype=np.float64)
    term = np.asarray(terminated, dtype=bool)
    psi_next = np.where(term[..., None] if term.ndim else term, 0.0, psi_next)
    return lam * np.asarray(alpha) * (gamma * psi_next - psi_s)


def load_predicates(spec: str) -> type[PredicateSet]:
    """A user's own predicate set (Sec. VIII-B: other heuristic corpora swap in), from
    ``path/to/file.py:ClassName`` or ``package.module:ClassName``.

    The class must subclass ``PredicateSet``; a clear ``ValueError`` names what is wrong otherwise.
    """
    import importlib
    import importlib.util
    from pathlib import Path

    if ":" not in spec:
        raise ValueError(f"--predicates: expected FILE.py:CLASS or MODULE:CLASS, got {spec!r}")
    where, name = spec.rsplit(":", 1)
    try:
        if where.endswith(".py"):
            path = Path(where)
            if not path.is_file():
                raise ValueError(f"--predicates: no such file {where!r}")
            mspec = importlib.util.spec_from_file_location(f"user_predicates_{path.stem}", path)
            module = importlib.util.module_from_spec(mspec)
            mspec.loader.exec_module(module)
        else:
            module = importlib.import_module(where)
    except ValueError as exc:
        if str(exc).startswith("--predicates"):
            raise
        raise ValueError(f"--predicates: {where} cannot be loaded: ValueError: {exc}") from None
    except SyntaxError as exc:
        raise ValueError(f"--predicates: {where} has a syntax error at line {exc.lineno}: {exc.msg}") from None
    except ModuleNotFoundError as exc:
        raise ValueError(f"--predicates: cannot import module {where!r} ({exc})") from None
    except Exception as exc:             # noqa: BLE001 -- whatever the user's file raises on import
        raise ValueError(f"--predicates: {where} cannot be loaded: {type(exc).__name__}: {exc}") from None
    cls = getattr(module, name, None)
    if not (isinstance(cls, type) and issubclass(cls, PredicateSet)):
        raise ValueError(f"--predicates: {name!r} in {where!r} is not a PredicateSet subclass")
    if not cls.names:
        raise ValueError(f"--predicates: {name} defines no predicate names (set the class attribute 'names')")
    if not all(isinstance(n, str) for n in cls.names):
        raise ValueError(f"--predicates: {name}.names must be strings, got {cls.names!r}")
    try:
        cls()
    except Exception as exc:             # noqa: BLE001 -- the user's constructor
        raise ValueError(f"--predicates: {name}() in {where!r} raised {type(exc).__name__}: {exc}") from None
    return cls
