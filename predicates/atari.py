"""Atari-RAM tasks: Pong, Breakout, SpaceInvaders, MsPacman, Montezuma's Revenge (Sec. V-A, Sec. III-B).

Observation: the console's 128 RAM bytes (uint8), the "RAM" setting of Sec. V-A, with the ALE v5
defaults written out: frame-skip 4 and sticky actions with p = 0.25.  Training clips the native
reward to [-1, 1] (Sec. V-A "Reward normalization"; docs/design.md §2 shapes the *clipped* reward);
evaluation envs are built without the clip.  Games with FIRE in their action set get FIRE pressed on
reset and after a lost life (``FireOnReset``), in training and evaluation.

Budgets (Sec. IV-E / V-C): 10 M emulator frames = 2.5 M agent steps at frame-skip 4; evaluation
every 100 k frames = 25 k agent steps, 20 deterministic episodes.

Predicates (the Atari examples of Sec. III-B): a score margin for Pong, bricks cleared for Breakout,
aliens destroyed for SpaceInvaders, pellets eaten for MsPacman, the key and door flags and the rooms
reached for Montezuma, the lives left in every game, and the loop predicate below.  Every psi_j below reads RAM; each docstring names its bytes.
Addresses were checked by driving the games (``tests/test_tasks.py`` repeats the check):

==============  =========================================================================
Pong            13 = opponent score, 14 = player score, 51 = player paddle position
Breakout        76/77 = score (BCD), 57 = lives, 0..35 = brick bitmap, 72 = paddle x
SpaceInvaders   102/104 = score (BCD), 17 = invaders left, 73 = lives, 28 = cannon x
MsPacman        120/121 = score (BCD), 119 = dots eaten, 123 = lives (low 3 bits + 1),
                10/16 = player x/y
Montezuma       3 = room, 42/43 = player x/y, 58 = lives (+1), 65 = inventory bits,
                19/20/21 = score (BCD)
==============  =========================================================================

Safety predicate (all five games): a life was lost on the last transition (for Pong, which has
no lives, the opponent scored a point).
"""
from __future__ import annotations

from collections import deque

import gymnasium as gym
import numpy as np

from hp_hr.potential import PredicateSet
from predicates.task import DISCRETE_ALGOS, Task

#: window of the "no useless action loop" predicate, in agent steps
LOOP_WINDOW = 32


def ram_of(env: gym.Env) -> np.ndarray:
    """The 128 RAM bytes of the emulator under ``env`` (as int64, so differences cannot wrap)."""
    return env.unwrapped.ale.getRAM().astype(np.int64)


def lives_of(env: gym.Env) -> int:
    """ALE's life counter (it decodes the game's lives byte: see each game's table row above)."""
    return int(env.unwrapped.ale.lives())


class AtariPredicates(PredicateSet):
    """Shared machinery of the five games: lives, life-loss safety and the loop predicate.

    ``no_loop`` (the "no useless action loop" predicate of Sec. III-B), defined precisely:
    a step's *key* is (the game's position bytes after the step, the action chosen).  We keep the
    keys of the last ``LOOP_WINDOW`` = 32 steps since the last *progress* (a change of the game's
    score bytes).  A step is a *repeat* when its key is already in that window: the agent did the
    same thing in the same place again and nothing was scored.  Then

        no_loop = 1 - (number of repeats among the last 32 steps) / 32,

    and any score change clears the window (progress breaks a loop).  It is 1 at reset, 0 when the
    agent has, for 32 steps, only re-done action/position pairs it had already tried.  It is a
    function of the recent history, which we count as part of the state (as the frame stack is).
    """

    has_lookahead = False
    score_bytes: tuple[int, ...] = ()
    pos_bytes: tuple[int, ...] = ()

    def reset(self, env, obs, info):
        ram = self._ram = ram_of(env)
        self._lives0 = max(lives_of(env), 1)
        self._lives = lives_of(env)
        self._life_lost = False
        self._score = ram[list(self.score_bytes)].copy()
        self._keys: deque = deque()
        self._repeat: deque = deque()
        self._episode_reset(ram)

    def _episode_reset(self, ram: np.ndarray) -> None:
        """Per-game per-episode state (overridden where needed)."""

    def observe_step(self, env, obs, info, action):
        ram = self._ram = ram_of(env)            # read once per step; psi() reuses it
        lives = lives_of(env)
        self._life_lost = self._lost_life(ram, lives)
        self._lives = lives
        score = ram[list(self.score_bytes)]
        if not np.array_equal(score, self._score):
            self._keys.clear()
            self._repeat.clear()
        self._score = score
        key = (tuple(ram[list(self.pos_bytes)].tolist()), int(action))
        self._repeat.append(key in self._keys)
        self._keys.append(key)
        if len(self._keys) > LOOP_WINDOW:
            self._keys.popleft()
            self._repeat.popleft()
        self._game_step(ram)

    def _game_step(self, ram: np.ndarray) -> None:
        """Per-game stateful update after a step (overridden where needed)."""

    def _lost_life(self, ram: np.ndarray, lives: int) -> bool:
        return lives < self._lives

    def no_loop(self) -> float:
        return 1.0 - sum(self._repeat) / LOOP_WINDOW

    def survival(self) -> float:
        """lives / lives at reset, from ALE's life counter (which reads the game's lives byte)."""
        return min(1.0, self._lives / self._lives0)

    def violation(self, env, obs, info, action):
        return bool(self._life_lost)

    def psi(self, env, obs, info):
        values = self.game_psi(self._ram) + [self.no_loop()]
        return np.array([min(1.0, max(0.0, float(v))) for v in values])

    def game_psi(self, ram: np.ndarray) -> list[float]:
        raise NotImplementedError


class PongPredicates(AtariPredicates):
    """Pong.  score_margin = (player - opponent + 21) / 42 from bytes 14 (player) and 13 (opponent);
    survival = 1 - opponent / 21 (Pong has no lives: a conceded point stands for a lost life);
    no_loop with position byte 51 (player paddle).  Safety: byte 13 grew (the opponent scored)."""

    names = ("score_margin", "survival", "no_loop")
    score_bytes = (13, 14)
    pos_bytes = (51,)

    def _episode_reset(self, ram):
        self._opp = int(ram[13])

    def _lost_life(self, ram, lives):
        lost = int(ram[13]) > self._opp
        self._opp = int(ram[13])
        return lost

    def game_psi(self, ram):
        player, opp = float(ram[14]), float(ram[13])
        return [(player - opp + 21.0) / 42.0, 1.0 - opp / 21.0]


#: bits set in Breakout's brick bitmap (bytes 0..35) for a full wall; each brick hit clears two.
#: (Bytes 30..35 belong to the bitmap too: some hits clear their bits, found by driving the game.)
BREAKOUT_FULL_WALL_BITS = 240


class BreakoutPredicates(AtariPredicates):
    """Breakout.  bricks_cleared = 1 - popcount(bytes 0..35) / 240 (a full wall sets 240 bits of
    the brick bitmap, a hit clears 2; when the second wall is drawn it falls back towards 0);
    lives = byte 57 / its value at reset (via ALE's counter); no_loop with byte 72 (paddle x).
    Score bytes for progress: 77 (low BCD) and 76 (high BCD).  Safety: byte 57 fell (a life was lost)."""

    names = ("bricks_cleared", "lives", "no_loop")
    score_bytes = (76, 77)
    pos_bytes = (72,)

    def game_psi(self, ram):
        bits = int(np.unpackbits(ram[0:36].astype(np.uint8)).sum())
        return [1.0 - bits / BREAKOUT_FULL_WALL_BITS, self.survival()]


class SpaceInvadersPredicates(AtariPredicates):
    """SpaceInvaders.  aliens_destroyed = (36 - byte 17) / 36 (byte 17 counts the invaders left of
    the 36 of a wave; a new wave starts again at 0); lives = byte 73 / its value at reset;
    no_loop with byte 28 (cannon x).  Score bytes: 104 (low BCD), 102 (high BCD byte).  Safety: byte 73 fell."""

    names = ("aliens_destroyed", "lives", "no_loop")
    score_bytes = (102, 104)
    pos_bytes = (28,)

    def game_psi(self, ram):
        return [(36.0 - float(ram[17])) / 36.0, self.survival()]


#: pellets of the first maze: 150 dots + 4 power pellets (counted as 4x2-pixel blobs on the
#: reset frame); byte 119 counts both kinds (+1 on a 10-point and on a 50-point reward)
MSPACMAN_DOTS = 154


class MsPacmanPredicates(AtariPredicates):
    """MsPacman.  pellets_eaten = byte 119 / 154 (byte 119 counts the pellets eaten in the current
    maze; the first maze has 150 dots and 4 power pellets; clipped to 1 for later mazes);
    lives = ALE's counter, i.e. (byte 123 & 7) + 1, over its reset value;
    no_loop with bytes 10/16 (player x/y).
    Score bytes: 120 (low BCD), 121 (next BCD byte).  Safety: the life counter fell."""

    names = ("pellets_eaten", "lives", "no_loop")
    score_bytes = (120, 121)
    pos_bytes = (10, 16)

    def game_psi(self, ram):
        return [min(1.0, float(ram[119]) / MSPACMAN_DOTS), self.survival()]


#: inventory bits of Montezuma's byte 65 that are keys (community RAM annotation; see note)
MONTEZUMA_KEY_BITS = 0x02 | 0x04 | 0x08
#: rooms of the first level (the pyramid has 24)
MONTEZUMA_ROOMS = 24


class MontezumaPredicates(AtariPredicates):
    """Montezuma's Revenge.
    has_key: 1 when any key bit (0x02|0x04|0x08) of the inventory byte 65 is set;
    doors_opened: min(1, doors opened this episode / 2), where a door opening is read as a key bit
    of byte 65 clearing (a key is spent only on a door); the two doors of the first room;
    rooms_visited: distinct values of byte 3 (room) seen this episode / 24;
    lives: (byte 58 + 1) / its reset value (via ALE's counter);
    no_loop with bytes 42/43 (player x/y).  Score bytes 19/20/21 (BCD).  Safety: the life counter
    fell.  The key bits were taken from a published RAM annotation (Go-Explore) and checked only
    by writing byte 65 (no scripted key pick-up under sticky actions): a reading, see README."""

    names = ("has_key", "doors_opened", "rooms_visited", "lives", "no_loop")
    score_bytes = (19, 20, 21)
    pos_bytes = (42, 43)

    def _episode_reset(self, ram):
        self._rooms = {int(ram[3])}
        self._keys_held = bin(int(ram[65]) & MONTEZUMA_KEY_BITS).count("1")
        self._doors = 0

    def _game_step(self, ram):
        self._rooms.add(int(ram[3]))
        keys = bin(int(ram[65]) & MONTEZUMA_KEY_BITS).count("1")
        if keys < self._keys_held:
            self._doors += self._keys_held - keys
        self._keys_held = keys

    def game_psi(self, ram):
        has_key = 1.0 if int(ram[65]) & MONTEZUMA_KEY_BITS else 0.0
        return [has_key, min(1.0, self._doors / 2.0), len(self._rooms) / MONTEZUMA_ROOMS, self.survival()]


# --------------------------------------------------------------------------------------------
# Tasks
# --------------------------------------------------------------------------------------------

#: games whose ball waits for FIRE, with the RAM test "still waiting" (Breakout: the ball's y byte
#: 101 reads 0 until the ball is served, found by driving the game); a FIRE that sticky actions
#: swallowed (about 1 in 300) is then pressed again
FIRE_WAITING = {"ALE/Breakout-v5": lambda ram: int(ram[101]) == 0}
#: at most this many FIRE presses per reset or lost life
MAX_FIRE = 8


class FireOnReset(gym.Wrapper):
    """Press FIRE at the start of an episode and after every lost life, for games whose action set
    has FIRE (the standard Atari wrappers do it on reset; here on a lost life too, as no
    episodic-life wrapper turns a life loss into a reset).  Without it a policy that never presses
    FIRE leaves Breakout's ball waiting until the 27,000-step time limit.  The presses are emulator
    steps inside one agent step: their rewards are added to that step's, and an episode that ends
    during them ends that step.  Applied to training and evaluation envs alike."""

    def __init__(self, env: gym.Env, gym_id: str = ""):
        super().__init__(env)
        self.fire = list(env.unwrapped.get_action_meanings()).index("FIRE")
        self.waiting = FIRE_WAITING.get(gym_id)
        self._lives = 0

    def _press(self):
        """FIRE until the game no longer waits (or once, for a game without a waiting test)."""
        reward, terminated, truncated = 0.0, False, False
        for _ in range(MAX_FIRE):
            obs, r, terminated, truncated, info = self.env.step(self.fire)
            reward += float(r)
            if terminated or truncated or self.waiting is None or not self.waiting(ram_of(self.env)):
                break
        return obs, reward, terminated, truncated, info

    def reset(self, **kwargs):
        self.env.reset(**kwargs)
        obs, _, terminated, truncated, info = self._press()
        if terminated or truncated:                  # cannot happen in these games; start afresh
            obs, info = self.env.reset()
        self._lives = lives_of(self.env)
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        lives = lives_of(self.env)
        if lives < self._lives and not (terminated or truncated):
            obs, extra, terminated, truncated, info = self._press()
            reward = float(reward) + extra
        self._lives = lives_of(self.env)
        return obs, reward, terminated, truncated, info


def make_atari(gym_id: str, train: bool) -> gym.Env:
    """``ALE/<Game>-v5`` on RAM with frame-skip 4 and sticky actions 0.25 (Sec. V-A), FIRE pressed on
    reset and after a lost life where the game has FIRE.  The reward clip of training envs is added
    by ``Task.make_env`` (``reward_clip``), after the episode statistics, so that those count the
    native score."""
    import ale_py  # imported here so that importing the registry stays fast

    gym.register_envs(ale_py)
    env = gym.make(gym_id, obs_type="ram", frameskip=4, repeat_action_probability=0.25,
                   full_action_space=False)
    if "FIRE" in env.unwrapped.get_action_meanings():
        env = FireOnReset(env, gym_id)
    return env


def _atari_task(name: str, gym_id: str, preds) -> Task:
    return Task(name=name, gym_id=gym_id, build=lambda train: make_atari(gym_id, train),
                domain="atari", action="discrete", network="mlp",
                budget=2_500_000, eval_every=25_000, eval_episodes=20,
                algos=DISCRETE_ALGOS, predicates=preds, reward_clip=True,
                max_episode_steps=27_000,  # ALE v5: 108 000 frames per episode at most
                note="10M frames = 2.5M agent steps at frame-skip 4; sticky actions 0.25",
                paper_pairs=(("dqn", "h-dqn"), ("ppo", "h-ppo")))


TASKS = [
    _atari_task("Pong-RAM", "ALE/Pong-v5", PongPredicates),
    _atari_task("Breakout-RAM", "ALE/Breakout-v5", BreakoutPredicates),
    _atari_task("SpaceInvaders-RAM", "ALE/SpaceInvaders-v5", SpaceInvadersPredicates),
    _atari_task("MsPacman-RAM", "ALE/MsPacman-v5", MsPacmanPredicates),
    _atari_task("Montezuma-RAM", "ALE/MontezumaRevenge-v5", MontezumaPredicates),
]
