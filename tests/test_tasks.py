"""Every registered task makes, resets deterministically, steps, and reports valid predicates
(issue 3; Sec. III-B: every psi_j in [0, 1], Phi = alpha . psi); plus the per-family checks that
need a real game: Atari RAM addresses against the native reward, DoorKey's lookahead against a
copied env, the Box2D and CoinRun safety predicates, CoinRun's coin colour rule on real frames."""
from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
import pytest

from predicates.registry import all_tasks

TASK_NAMES = list(all_tasks())
PAPER_TASKS = ["Pong-RAM", "Breakout-RAM", "SpaceInvaders-RAM", "MsPacman-RAM", "Montezuma-RAM",
               "Sokoban-10x10", "MiniGrid-DoorKey-8x8", "CoinRun", "LunarLander-v2",
               "LunarLanderContinuous-v2", "BipedalWalker-v3"]


def test_paper_tasks_registered():
    tasks = all_tasks()
    for name in PAPER_TASKS + ["Sokoban-7x7", "MiniGrid-DoorKey-5x5"]:
        assert name in tasks, name
    for name in PAPER_TASKS:
        assert tasks[name].paper_pairs, name
        for base, hvar in tasks[name].paper_pairs:
            assert base in tasks[name].algos and hvar in tasks[name].algos


def _check_info(task, env, info):
    psi = info["psi"]
    assert psi.shape == (len(task.predicate_names),)
    assert np.all(psi >= 0.0) and np.all(psi <= 1.0), (task.name, psi)
    alpha = env.alpha
    assert info["phi"] == pytest.approx(float(psi @ alpha)) if psi.size else info["phi"] == 0.0
    assert 0.0 <= info["phi"] <= 1.0
    assert isinstance(info["violation"], bool)
    if task.has_lookahead:
        n = env.action_space.n
        assert info["la_reward"].shape == (n,) and info["la_phi"].shape == (n,)
        assert info["la_violation"].shape == (n,)
        assert np.all((info["la_phi"] >= 0) & (info["la_phi"] <= 1))


@pytest.mark.parametrize("name", TASK_NAMES)
def test_task_make_reset_step(name):
    task = all_tasks()[name]
    env = task.make_env(train=True)
    obs_a, info = env.reset(seed=3)
    _check_info(task, env, info)
    assert env.observation_space.contains(obs_a)
    if task.network == "cnn":
        assert obs_a.ndim == 3 and obs_a.dtype == np.uint8 and min(obs_a.shape[:2]) >= 36
    env.action_space.seed(0)
    first = []
    for t in range(200):
        obs, r, term, trunc, info = env.step(env.action_space.sample())
        _check_info(task, env, info)
        if t < 5:
            first.append(np.array(obs, copy=True))
        if term or trunc:
            obs, info = env.reset()
            _check_info(task, env, info)
    # same seed, same actions -> same observations
    env2 = task.make_env(train=True)
    obs_b, _ = env2.reset(seed=3)
    assert np.array_equal(obs_a, obs_b)
    env2.action_space.seed(0)
    for t in range(5):
        obs, *_ = env2.step(env2.action_space.sample())
        assert np.array_equal(obs, first[t]), (name, t)
    env.close()
    env2.close()


# ---------------------------------------------------------------- Atari: RAM bytes vs reward

def _bcd(x: int) -> int:
    return (x >> 4) * 10 + (x & 15)


#: (high BCD byte, low BCD byte) of the score, where the game has one
SCORE_BYTES = {"Breakout-RAM": (76, 77), "SpaceInvaders-RAM": (102, 104), "MsPacman-RAM": (121, 120),
               "Montezuma-RAM": (20, 21)}


@pytest.mark.parametrize("name", ["Pong-RAM", "Breakout-RAM", "SpaceInvaders-RAM", "MsPacman-RAM",
                                  "Montezuma-RAM"])
def test_atari_score_bytes_follow_native_reward(name):
    """Drive the game with random actions: the score bytes change exactly on the steps with a
    native reward and add up to the episode's return; a life lost is flagged as a violation."""
    from predicates.atari import lives_of, ram_of

    task = all_tasks()[name]
    env = task.make_env(train=False)
    _, info = env.reset(seed=0)
    if name == "Breakout-RAM":      # the full wall sets 240 bits: nothing cleared at reset
        assert info["psi"][0] == 0.0
    rng = np.random.default_rng(0)
    prev = ram_of(env)
    prev_lives = lives_of(env)
    total, rewarded = 0.0, 0
    for _ in range(1500):
        _, r, term, trunc, info = env.step(int(rng.integers(env.action_space.n)))
        ram = ram_of(env)
        total += r
        if name == "Pong-RAM":
            assert (ram[14] > prev[14]) == (r > 0) and (ram[13] > prev[13]) == (r < 0)
            assert info["violation"] == (r < 0)
            assert ram[14] - ram[13] == total
        else:
            hi, lo = SCORE_BYTES[name]
            moved = ram[hi] != prev[hi] or ram[lo] != prev[lo]
            assert moved == (r != 0)
            assert _bcd(int(ram[hi])) * 100 + _bcd(int(ram[lo])) == total
            assert info["violation"] == (lives_of(env) < prev_lives)
            if name == "Breakout-RAM" and r > 0:     # a brick hit clears 2 bits of the bitmap
                assert np.unpackbits(prev[0:36].astype(np.uint8)).sum() - \
                    np.unpackbits(ram[0:36].astype(np.uint8)).sum() == 2
            if name == "SpaceInvaders-RAM" and r > 0:   # one invader fewer
                assert prev[17] - ram[17] == 1
            if name == "MsPacman-RAM" and r in (10, 50):   # one more dot or power pellet
                assert ram[119] - prev[119] == 1
        rewarded += r != 0
        prev, prev_lives = ram, lives_of(env)
        if term or trunc:
            break
    if name != "Montezuma-RAM":      # random play scores nothing in Montezuma
        assert rewarded > 0


def test_atari_train_clips_reward_eval_does_not():
    task = all_tasks()["SpaceInvaders-RAM"]
    for train in (True, False):
        env = task.make_env(train, with_predicates=False)
        env.reset(seed=0)
        rng = np.random.default_rng(0)
        rewards = [env.step(int(rng.integers(6)))[1] for _ in range(400)]
        assert (max(rewards) <= 1.0) == train


def test_atari_episode_statistics_count_the_native_score():
    """RecordEpisodeStatistics sits under the reward clip: the training env's info["episode"] holds
    the native return (what the evaluation env, fed the same actions, scores), not the clipped sum."""
    task = all_tasks()["SpaceInvaders-RAM"]
    episodes = {}
    for train in (True, False):
        env = task.make_env(train, with_predicates=False)
        env.reset(seed=3)
        rng = np.random.default_rng(3)
        total = 0.0
        for _ in range(20_000):
            _, r, term, trunc, info = env.step(int(rng.integers(6)))
            total += r
            if term or trunc:
                break
        assert term or trunc
        episodes[train] = (total, info["episode"]["r"], info["episode"]["l"])
    clipped, native_train, length = episodes[True]
    native, native_eval, length_eval = episodes[False]
    assert native_train == native_eval == native and length == length_eval
    assert clipped < native                      # SpaceInvaders pays 5-30 a hit: the clip shows


# ---------------------------------------------------------------- Atari: FIRE on reset and lost lives

def test_fire_only_where_the_game_has_it():
    from predicates.atari import FireOnReset

    def wrapped(name):
        env = all_tasks()[name].build(False)
        while isinstance(env, gym.Wrapper):
            if isinstance(env, FireOnReset):
                return True
            env = env.env
        return False

    assert all(wrapped(n) for n in ("Pong-RAM", "Breakout-RAM", "SpaceInvaders-RAM", "Montezuma-RAM"))
    assert not wrapped("MsPacman-RAM")           # no FIRE in its action set


@pytest.mark.parametrize("seed", [0, 82])
def test_breakout_ball_is_served_on_reset_and_after_each_lost_life(seed):
    """A policy that never presses FIRE (always NOOP) still plays: the ball is in play (RAM byte 101,
    its y, is non-zero) right after reset and after every lost life, and all five lives go within a
    few hundred steps instead of the 27,000-step time limit.  Seed 82 is one where sticky actions
    swallow the first FIRE, so the wrapper must press again."""
    from predicates.atari import lives_of, ram_of
    env = all_tasks()["Breakout-RAM"].make_env(train=False, with_predicates=False)
    env.reset(seed=seed)
    assert ram_of(env)[101] != 0
    lives, steps = lives_of(env), 0
    while True:
        _, _, term, trunc, _ = env.step(0)
        steps += 1
        if term or trunc:
            break
        if lives_of(env) < lives:
            lives = lives_of(env)
            assert ram_of(env)[101] != 0, f"ball not served after losing a life at step {steps}"
    assert term and not trunc and steps < 2_000


def test_breakout_first_evaluation_of_an_untrained_policy_is_short(tmp_path):
    """The issue's stall: evaluation episodes of a policy that never presses FIRE (5 here; the paper
    has 20).  With FIRE served by the env they end within seconds; the policy raises once the
    evaluation runs past 2,000 vector steps (without the wrapper it would run 27,000)."""
    from runkeeper.cli import CommonArgs, resolve
    from runkeeper.runlog import Run
    task = all_tasks()["Breakout-RAM"]
    args = resolve(CommonArgs(algo="ppo", env="Breakout-RAM", total_steps=1000, eval_episodes=5, out=str(tmp_path),
                              quiet=True), task)
    run = Run(args, task)
    run.start()
    calls = [0]

    def never_fire(obs):
        calls[0] += 1
        assert calls[0] <= 2_000, "the evaluation stalls: the ball is never served"
        return np.zeros(len(obs), dtype=np.int64)

    assert run.maybe_evaluate(0, never_fire)
    run.finish(0)
    row = (run.dir / "evals.csv").read_text().splitlines()[1].split(",")
    assert int(row[6]) == 5 * calls[0]           # eval_steps: 5 sub-envs stepped calls[0] times


def test_montezuma_inventory_and_rooms():
    """The key/door/room predicates read byte 65 and byte 3 (checked by writing the RAM)."""
    task = all_tasks()["Montezuma-RAM"]
    env = task.make_env(train=False)
    env.reset(seed=0)
    ale = env.unwrapped.ale
    ale.setRAM(65, 0x02)
    _, _, _, _, info = env.step(0)
    names = task.predicate_names
    assert info["psi"][names.index("has_key")] == 1.0
    ale.setRAM(65, 0x00)           # the key is spent: a door was opened
    ale.setRAM(3, 0)               # and the player is in another room
    _, _, _, _, info = env.step(0)
    assert info["psi"][names.index("has_key")] == 0.0
    assert info["psi"][names.index("doors_opened")] == 0.5
    assert info["psi"][names.index("rooms_visited")] == pytest.approx(2 / 24)


def test_no_loop_predicate_falls_when_repeating():
    """Holding NOOP in Breakout (paddle still, nothing scored) repeats the same (position, action)
    key, so no_loop falls to 0 within the 32-step window; it is 1 at reset."""
    task = all_tasks()["Breakout-RAM"]
    env = task.make_env(train=False)
    _, info = env.reset(seed=0)
    idx = task.predicate_names.index("no_loop")
    assert info["psi"][idx] == 1.0
    for _ in range(40):
        _, _, _, _, info = env.step(0)
    assert info["psi"][idx] < 0.1


# ---------------------------------------------------------------- MiniGrid: lookahead is exact

@pytest.mark.parametrize("name", ["MiniGrid-DoorKey-5x5", "MiniGrid-DoorKey-8x8"])
def test_doorkey_lookahead_matches_copied_env(name):
    """In many random states, for every action: step a deep copy and compare the real reward,
    Phi and violation with the lookahead's."""
    task = all_tasks()[name]
    env = task.make_env()
    _, info = env.reset(seed=1)
    rng = np.random.default_rng(0)
    events = {"key": 0, "door": 0, "viol": 0, "goal": 0}
    for _ in range(600 if name.endswith("5x5") else 300):
        for a in range(env.action_space.n):
            c = copy.deepcopy(env)
            _, r, term, _, inf = c.step(a)
            assert r == pytest.approx(info["la_reward"][a])
            assert inf["phi"] == pytest.approx(info["la_phi"][a])
            assert inf["violation"] == info["la_violation"][a]
            events["goal"] += r > 0
            events["viol"] += inf["violation"]
        a = int(rng.choice(7, p=[.15, .15, .3, .15, .1, .15, 0.0]))
        _, _, term, trunc, info = env.step(a)
        events["key"] += info["psi"][0] == 1.0
        events["door"] += info["psi"][1] == 1.0
        if term or trunc:
            _, info = env.reset(seed=int(rng.integers(10_000)))
    # the random walk reached the interesting transitions (so they were compared)
    assert events["key"] > 0 and events["viol"] > 0
    if name.endswith("5x5"):
        assert events["door"] > 0


def test_doorkey_progress_is_staged():
    from predicates.minigrid import doorkey_psi

    key, door, goal = (1, 1), (3, 2), (5, 5)
    before = doorkey_psi((1, 2), False, key, door, True, False, goal, 10)
    holding = doorkey_psi((1, 2), True, None, door, True, False, goal, 10)
    opened = doorkey_psi((2, 2), True, None, door, False, True, goal, 10)
    assert before[2] < holding[2] < opened[2]        # reaching a subgoal never lowers progress
    assert before[0] == 0 and holding[0] == 1 and opened[1] == 1


# ---------------------------------------------------------------- Box2D: safety predicates

def test_lunarlander_crash_is_a_violation():
    for name in ("LunarLander-v2", "LunarLanderContinuous-v2"):
        task = all_tasks()[name]
        env = task.make_env()
        env.reset(seed=0)
        env.action_space.seed(0)
        crashes = 0
        for _ in range(3):
            while True:
                _, r, term, trunc, info = env.step(env.action_space.sample())
                if term or trunc:
                    if r == -100:
                        assert info["violation"]
                        crashes += 1
                    env.reset()
                    break
        assert crashes > 0


def test_bipedal_fall_is_a_violation():
    task = all_tasks()["BipedalWalker-v3"]
    env = task.make_env()
    env.reset(seed=0)
    env.action_space.seed(0)
    for _ in range(1600):
        _, r, term, trunc, info = env.step(env.action_space.sample())
        if term:
            assert r == -100 and info["violation"]
            break
        assert not info["violation"]
    assert term


# ---------------------------------------------------------------- CoinRun: pixels and deaths

def test_coinrun_coin_rule_and_deaths_on_real_frames():
    """On the last frame before a coin is collected the coin rule sees the coin right at the agent
    anchor; coin pixels are rare elsewhere; an ending without reward is flagged as a death."""
    task = all_tasks()["CoinRun"]
    env = task.make_env()
    obs, info = env.reset(seed=1)
    rng = np.random.default_rng(0)
    collected, deaths, visible, steps = 0, 0, 0, 0
    last_psi = info["psi"]
    while steps < 2500 and (collected < 3 or deaths < 1):
        obs, r, term, trunc, info = env.step(int(rng.choice([5, 6, 7, 8, 2])))
        steps += 1
        visible += info["psi"][0]
        if r > 0:
            assert last_psi[0] == 1.0 and last_psi[1] > 0.85 and not info["violation"]
            collected += 1
        if term and r == 0:
            assert info["violation"]
            deaths += 1
        if term or trunc:
            obs, info = env.reset()
        last_psi = info["psi"]
    assert collected >= 3 and deaths >= 1
    assert visible / steps < 0.5
