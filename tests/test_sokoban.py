"""Our Sokoban environment (envs/sokoban.py) and its predicates (predicates/sokoban.py), Sec. V-A /
Sec. III-B: the env passes gymnasium's checker, every generated level is solvable (recorded
solution replayed forward, and an independent BFS on the small size), the level set is fixed by
its seeds, rewards follow the gym-sokoban convention, dead corners are detected, and the
lookahead equals what stepping a copy of the env gives."""
from __future__ import annotations

import copy
from collections import deque

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs  # noqa: F401
from envs.sokoban import SokobanEnv, generate_level, is_dead_corner, move, parse_board
from predicates.registry import all_tasks


def test_check_env():
    check_env(gym.make("Sokoban-7x7-v0").unwrapped, skip_render_check=False)
    check_env(gym.make("Sokoban-10x10-v0").unwrapped)


def test_observation_shape_and_truncation():
    env = gym.make("Sokoban-10x10-v0")
    obs, _ = env.reset(seed=0)
    assert obs.shape == (40, 40, 4) and obs.dtype == np.uint8
    for t in range(120):
        _, _, term, trunc, _ = env.step(0)      # no-op never solves
        assert not term
    assert trunc and t == 119


@pytest.mark.parametrize("size,boxes", [(7, 2), (10, 3)])
def test_recorded_solution_solves_every_level(size, boxes):
    for i in range(60):
        lvl = generate_level(i, size, boxes)
        assert all(not lvl.goals[b] for b in lvl.boxes) and len(lvl.boxes) == boxes
        b, p, solved = lvl.boxes, lvl.player, False
        for a in lvl.solution:
            out = move(lvl.walls, lvl.goals, b, p, a)
            b, p = out.boxes, out.player
            if out.terminated:
                solved = True
                break
        assert solved, i


def _bfs_solvable(lvl, limit=200_000) -> bool:
    start = (lvl.boxes, lvl.player)
    seen, queue = {start}, deque([start])
    while queue and len(seen) < limit:
        boxes, player = queue.popleft()
        for a in range(1, 5):
            out = move(lvl.walls, lvl.goals, boxes, player, a)
            if out.terminated:
                return True
            key = (out.boxes, out.player)
            if key not in seen:
                seen.add(key)
                queue.append(key)
    return False


def test_bfs_confirms_small_levels_solvable():
    for i in range(15):
        assert _bfs_solvable(generate_level(1000 + i, 7, 2)), i


def test_level_set_is_fixed_by_seed():
    a, b = generate_level(5, 10, 3), generate_level.__wrapped__(5, 10, 3)
    assert np.array_equal(a.walls, b.walls) and a.boxes == b.boxes and a.player == b.player
    test = generate_level(5, 10, 3, "test")
    assert not (np.array_equal(a.walls, test.walls) and a.boxes == test.boxes)
    e1, e2 = SokobanEnv(10, 3, num_levels=8), SokobanEnv(10, 3, num_levels=8)
    ids1 = [e1.reset(seed=s)[1]["level_id"] for s in range(20)]
    ids2 = [e2.reset(seed=s)[1]["level_id"] for s in range(20)]
    assert ids1 == ids2 and set(ids1) <= set(range(8))


def test_rewards_follow_gym_sokoban_convention():
    env = SokobanEnv(7, 2)
    env.reset(options={"board": ["#######",
                                 "#     #",
                                 "# @$. #",
                                 "#     #",
                                 "#   * #",
                                 "#     #",
                                 "#######"]})
    _, r, term, _, _ = env.step(0)         # no-op: the step penalty only
    assert r == pytest.approx(-0.1) and not term
    _, r, term, _, _ = env.step(4)         # the last box onto its goal: solved
    assert r == pytest.approx(-0.1 + 1.0 + 10.0) and term
    env.reset(options={"board": ["#######",
                                 "#     #",
                                 "# @*  #",
                                 "#     #",
                                 "#   $.#",
                                 "#     #",
                                 "#######"]})
    _, r, term, _, _ = env.step(4)         # a box pushed off its goal
    assert r == pytest.approx(-0.1 - 1.0) and not term
    _, r, _, _, _ = env.step(4)            # floor to floor
    assert r == pytest.approx(-0.1)
    _, r, _, _, _ = env.step(4)            # blocked by the wall: nothing moves
    assert r == pytest.approx(-0.1) and env.player == (2, 4)


def test_dead_corner_detection_and_violation():
    board = ["#######",
             "#.    #",
             "#    $#",
             "#    @#",
             "#  $  #",
             "#    .#",
             "#######"]
    lvl = parse_board(board)
    assert is_dead_corner(lvl.walls, lvl.goals, (1, 5))      # top-right corner, no goal
    assert not is_dead_corner(lvl.walls, lvl.goals, (1, 1))  # a goal corner is fine
    assert not is_dead_corner(lvl.walls, lvl.goals, (5, 5))
    assert not is_dead_corner(lvl.walls, lvl.goals, (2, 5))  # one wall only
    assert not is_dead_corner(lvl.walls, lvl.goals, (3, 3))  # open floor
    task = all_tasks()["Sokoban-7x7"]
    env = task.make_env()
    _, info = env.reset(options={"board": board})
    assert list(info["la_violation"]) == [False, True, False, False, False]   # only "up" traps
    idx = task.predicate_names.index("no_corner_trap")
    assert info["psi"][idx] == 1.0
    _, _, _, _, info = env.step(1)
    assert info["violation"] and info["psi"][idx] == 0.5
    _, _, _, _, info = env.step(3)
    assert not info["violation"]


def test_psi_ranges_and_values():
    from predicates.sokoban import sokoban_psi

    lvl = parse_board(["#######",
                       "#*    #",
                       "#     #",
                       "#  @  #",
                       "#   $ #",
                       "#    .#",
                       "#######"])
    psi = sokoban_psi(lvl.walls, lvl.goals, lvl.boxes, 7)
    assert psi[0] == 0.5 and psi[2] == 1.0
    assert psi[1] == pytest.approx(1 - 2 / (2 * 2 * 4))


@pytest.mark.parametrize("name", ["Sokoban-7x7", "Sokoban-10x10"])
def test_lookahead_matches_copied_env(name):
    task = all_tasks()[name]
    env = task.make_env()
    _, info = env.reset(seed=0)
    rng = np.random.default_rng(0)
    nonzero = 0
    for _ in range(300):
        for a in range(5):
            c = copy.deepcopy(env)
            _, r, term, _, inf = c.step(a)
            assert r == pytest.approx(info["la_reward"][a])
            assert inf["phi"] == pytest.approx(info["la_phi"][a])
            assert inf["violation"] == info["la_violation"][a]
            nonzero += r != pytest.approx(-0.1)
        _, _, term, trunc, info = env.step(int(rng.integers(5)))
        if term or trunc:
            _, info = env.reset(seed=int(rng.integers(1000)))
    assert nonzero > 0
