"""Test-wide settings: one torch thread (steady on small machines) and Box2D's SWIG warnings
silenced (turning them into errors crashes Box2D)."""
import os
import sys
import warnings

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch  # noqa: E402

torch.set_num_threads(1)
warnings.filterwarnings("ignore", message=r".*(SwigPy|swigvarlink|builtin type).*", category=DeprecationWarning)


# ---------------------------------------------------------------------------------------------
# The probe task: a tiny env whose numbers are known in advance, for tests that drive the real
# training loops and check the lines that carry the method (Alg. 1 l.5-6/l.8, Alg. 2 l.4/l.6).
# ---------------------------------------------------------------------------------------------

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
from gymnasium import spaces  # noqa: E402

from runkeeper.cli import resolve  # noqa: E402
from hp_hr.potential import PredicateSet  # noqa: E402
from predicates.task import Task  # noqa: E402

CORRIDOR_LENGTH = 5
N_ACTIONS = 3
#: (step count k after the step, action) of every training step, in the order the envs took them
TAKEN: list[tuple[int, object]] = []


class Corridor(gym.Env):
    """Episodes of ``CORRIDOR_LENGTH`` steps.  While an episode runs the observation is all zeros, so
    every network built from ``runkeeper.networks.layer_init`` outputs its (zero) biases: pi_theta is
    exactly uniform and Q and V are exactly 0 until the first update.  The final observation is all
    ones (a marker, so that V(real final obs) differs from V(next first obs)).  The reward of the step
    that brings the count to k is 0.1 k.  Even-numbered episodes (0, 2, ...) end *terminated*, odd
    ones *truncated*."""

    metadata = {"render_modes": []}

    def __init__(self, continuous: bool = False, train: bool = True):
        self.observation_space = spaces.Box(-2.0, 2.0, shape=(4,), dtype=np.float32)
        self.action_space = (spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32) if continuous
                             else spaces.Discrete(N_ACTIONS))
        self.train, self.k, self.episode = train, 0, -1

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.k, self.episode = 0, self.episode + 1
        return np.zeros(4, dtype=np.float32), {}

    def step(self, action):
        self.k += 1
        end = self.k >= CORRIDOR_LENGTH
        terminated = end and self.episode % 2 == 0
        obs = np.ones(4, dtype=np.float32) if end else np.zeros(4, dtype=np.float32)
        return obs, 0.1 * self.k, terminated, end and not terminated, {}


class CorridorPredicates(PredicateSet):
    """One predicate, progress = k / L (so Phi(s_k) = k / L); a lookahead that promises reward 1 for
    the last action and 0 for the others (dana then favours the last action: after the z-score and
    the clip its h_hat is +1 there and -1/sqrt(2) elsewhere); training steps are recorded in TAKEN."""

    names = ("progress",)
    has_lookahead = True

    def psi(self, env, obs, info):
        return np.array([env.unwrapped.k / CORRIDOR_LENGTH])

    def observe_step(self, env, obs, info, action):
        if env.unwrapped.train:
            TAKEN.append((env.unwrapped.k, np.array(action).copy()))

    def lookahead(self, env):
        if not isinstance(env.unwrapped.action_space, spaces.Discrete):
            return None
        nxt = min(env.unwrapped.k + 1, CORRIDOR_LENGTH) / CORRIDOR_LENGTH
        return {"reward": np.eye(N_ACTIONS)[-1], "psi_next": np.full((N_ACTIONS, 1), nxt),
                "violation": np.zeros(N_ACTIONS, dtype=bool)}


#: h_hat of dana on the Corridor (exact from the first decision: every batch has the same values)
DANA_HAT = np.array([-1.0 / np.sqrt(2.0)] * (N_ACTIONS - 1) + [1.0])


def corridor_task(continuous: bool = False) -> Task:
    algos = ("sac", "h-sac", "ppo", "h-ppo", "a2c", "h-a2c", "pbrs-ppo", "rnd-ppo") if continuous else \
        ("dqn", "h-dqn", "a2c", "h-a2c", "ppo", "h-ppo", "pbrs-ppo", "rnd-ppo")
    return Task(name="Corridor" + ("-cont" if continuous else ""), gym_id="test/Corridor",
                build=lambda train: Corridor(continuous, train), domain="classic",
                action="continuous" if continuous else "discrete", network="mlp", budget=2048,
                eval_every=10 ** 9, eval_episodes=1, algos=algos, predicates=CorridorPredicates)


def corridor_args(module, algo: str, tmp_path, continuous: bool = False, **kw):
    """(args, task) for ``module.train`` on the Corridor, built as run.py builds them."""
    TAKEN.clear()
    task = corridor_task(continuous)
    base = dict(algo=algo, env=task.name, out=str(tmp_path), quiet=True, audit=False, checkpoint_every=0,
                eval_episodes=1)
    base.update(kw)
    args = resolve(module.Args(**base), task)
    module.validate(args, task)
    return args, task


def corridor_shaped_reward(k: int, terminated: bool, gamma: float, lam: float) -> float:
    """r' of the Corridor step that brings the count to k (Alg. 1 l.8, Alg. 2 l.6): Phi(s') = 0 when
    the episode terminates, k / L otherwise (at a truncation: the real final observation's)."""
    phi_s, phi_next = (k - 1) / CORRIDOR_LENGTH, 0.0 if terminated else k / CORRIDOR_LENGTH
    return 0.1 * k + lam * (gamma * phi_next - phi_s)


def binomial_ok(count: float, expected: float, variance: float, z: float = 4.5) -> bool:
    """|count - expected| within z standard deviations (a sum of independent Bernoulli draws)."""
    return abs(count - expected) <= z * np.sqrt(max(variance, 1e-12))


def p_last(beta: float) -> float:
    """pi'(last action) on the Corridor where pi_theta is uniform and HP = dana's h_hat
    (``--weights 0,1,0,0``): softmax(beta * DANA_HAT)[-1]."""
    z = np.exp(beta * DANA_HAT)
    return float(z[-1] / z.sum())


def spy_on(monkeypatch, module, name):
    """Replace ``module.name`` by a wrapper that records (arguments, result) of every call; tensor
    arguments are copied at call time."""
    import torch
    calls, real = [], getattr(module, name)

    def spy(*args, **kw):
        out = real(*args, **kw)
        calls.append(([a.detach().clone() if isinstance(a, torch.Tensor) else a for a in args], out))
        return out

    monkeypatch.setattr(module, name, spy)
    return calls


# ---------------------------------------------------------------------------------------------
# Helpers the algorithm tests share
# ---------------------------------------------------------------------------------------------

def train_cli(tmp_path, algo, env, *extra, seed=0):
    """One run through run.py's main, as a user types it; returns the run folder."""
    import run as entry
    from runkeeper.runlog import run_dir
    argv = ["--algo", algo, "--env", env, "--seed", str(seed), "--out", str(tmp_path), "--quiet", *extra]
    assert entry.main(argv) == 0
    return run_dir(tmp_path, env, algo, seed)


#: the columns that hold seconds or rates, which no two runs repeat (tests/golden/record.py drops the same)
TIME_COLUMNS = ("wall_s", "sps", "eval_s")


def read_csv(path, drop=()):
    """The rows of a run's CSV as dicts, without the columns in ``drop`` (e.g. the time columns)."""
    import csv
    with open(path) as fh:
        return [{k: v for k, v in r.items() if k not in drop} for r in csv.DictReader(fh)]


def metric(rows, key):
    """The non-empty values of one column, as floats."""
    return [float(r[key]) for r in rows if r.get(key, "") != ""]


def short_evaluate(self, policy, step=0):
    """Smoke tests only (patched over ``Run.evaluate``): one evaluation episode cut at 20 steps
    (Atari episodes run for minutes); returns ([its return], the env steps taken)."""
    env = self.task.make_env(train=False, with_predicates=False)
    obs, _ = env.reset(seed=0)
    total, n = 0.0, 0
    for n in range(1, 21):
        action = policy(obs[None])[0]
        assert env.action_space.contains(action)
        obs, r, term, trunc, _ = env.step(action)
        total += float(r)
        if term or trunc:
            break
    env.close()
    return [total], n
