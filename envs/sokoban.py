"""Sokoban as a gymnasium environment, written for this project (the paper's Sokoban-10x10, Sec. V-A).

No maintained gymnasium Sokoban exists, so this module supplies one.  It follows the conventions
that Sokoban RL work has settled on (gym-sokoban, Boxoban):

* **Board.** A ``size`` x ``size`` room (walls around the border and inside), ``num_boxes`` boxes,
  as many goals, one player.  ``Sokoban-10x10-v0``: 10x10, 3 boxes, 120-step limit.
  ``Sokoban-7x7-v0`` (tests and demos): 7x7, 2 boxes, 60-step limit.
* **Actions.** ``Discrete(5)``: 0 no-op, 1 up, 2 down, 3 left, 4 right.  A move into a box pushes
  it when the cell behind it is free; otherwise the move does nothing.  (gym-sokoban's first five
  actions; its separate "move without push" actions are redundant here, because a move only
  pushes when a box is in the way.)
* **Reward.** -0.1 per step, +1 for a box pushed onto a goal, -1 for a box pushed off one, +10
  and termination when every box is on a goal.  The step limit is a ``TimeLimit``, so running out
  of time is signalled as *truncation* (docs/design.md §2).
* **Observation.** The board state, one channel per tile type (wall, goal, box, player), HWC uint8
  with values {0, 255}, every cell drawn as a ``cell_px`` x ``cell_px`` block.  ``cell_px`` is the
  smallest integer that makes the image at least 36 pixels wide, the least the paper's CNN
  (Sec. IV-D: 8x8/4, 4x4/2, 3x3/1) accepts: 10x10 -> 40x40x4, 7x7 -> 42x42x4.  Board state rather
  than an RGB picture because Sec. V-A says "board state" for Sokoban; the channel image is that
  state, losslessly, in a shape the shared CNN takes.
* **Levels.** Generated from the seed by *reverse play*: carve a room by a random walk, put every
  box on a goal (the solved state), then let the player walk and *pull* boxes backwards.  Every
  reverse move undone in the opposite order is a legal forward move, so every level is solvable
  by construction, and the forward solution is recorded (``env.unwrapped.solution``).  A level is
  a pure function of (level id, split, size, boxes); ``reset`` draws the level id from the env's
  seeded generator.  ``num_levels=N`` restricts play to the fixed set of ids 0..N-1, and
  ``split="test"`` gives a held-out set generated from a different stream.
  ``reset(options={"level_id": i})`` plays level i; ``reset(options={"board": rows})`` a
  hand-made board in the usual text notation (``parse_board``; used by the tests).
* **Model.** ``simulate(action)`` returns the exact successor, reward and termination without
  touching the env: it is the cheap exact model the HP lookahead uses (docs/design.md §3).
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import gymnasium as gym
import numpy as np
from gymnasium import spaces

NOOP, UP, DOWN, LEFT, RIGHT = range(5)
#: (row, column) displacement of each action
DELTAS = ((0, 0), (-1, 0), (1, 0), (0, -1), (0, 1))
#: the action that walks back along each action's direction
OPPOSITE = (NOOP, DOWN, UP, RIGHT, LEFT)

STEP_PENALTY = -0.1
BOX_ON_GOAL = 1.0
BOX_OFF_GOAL = -1.0
SOLVED_BONUS = 10.0


class Level(NamedTuple):
    """A generated level: fixed walls/goals, the start boxes and player, and a forward solution."""
    walls: np.ndarray          # bool [H, W]
    goals: np.ndarray          # bool [H, W]
    boxes: frozenset           # {(r, c)}
    player: tuple[int, int]
    solution: tuple[int, ...]  # actions that solve the level from the start state


class Step(NamedTuple):
    """The result of one (simulated) move: successor state, reward, termination, what was pushed."""
    boxes: frozenset
    player: tuple[int, int]
    reward: float
    terminated: bool
    pushed_to: tuple[int, int] | None   # where a pushed box landed, None when nothing moved


def move(walls: np.ndarray, goals: np.ndarray, boxes: frozenset, player: tuple[int, int],
         action: int) -> Step:
    """The exact Sokoban transition from (boxes, player) under ``action`` (pure function)."""
    dr, dc = DELTAS[int(action)]
    reward = STEP_PENALTY
    pushed_to = None
    if (dr, dc) != (0, 0):
        target = (player[0] + dr, player[1] + dc)
        if not walls[target]:
            if target in boxes:
                beyond = (target[0] + dr, target[1] + dc)
                if not walls[beyond] and beyond not in boxes:
                    boxes = (boxes - {target}) | {beyond}
                    reward += (BOX_ON_GOAL if goals[beyond] else 0.0) - (BOX_ON_GOAL if goals[target] else 0.0)
                    player = target
                    pushed_to = beyond
            else:
                player = target
    solved = all(goals[b] for b in boxes)
    if solved and pushed_to is not None:
        reward += SOLVED_BONUS
    return Step(boxes, player, reward, bool(solved and pushed_to is not None), pushed_to)


def is_dead_corner(walls: np.ndarray, goals: np.ndarray, cell: tuple[int, int]) -> bool:
    """A non-goal cell with a wall on one vertical and one horizontal side: a box there can never
    be pushed again, so the level is lost (the corner-trap of Sec. III-B)."""
    r, c = cell
    if goals[r, c]:
        return False
    return bool((walls[r - 1, c] or walls[r + 1, c]) and (walls[r, c - 1] or walls[r, c + 1]))


# --------------------------------------------------------------------------------------------
# Level generation by reverse play
# --------------------------------------------------------------------------------------------

#: shapes the room-carving walk paints at each step (cells relative to the walker)
_BRUSHES = (((0, 0),), ((0, 0), (0, 1)), ((0, 0), (1, 0)), ((0, 0), (0, 1), (1, 0), (1, 1)))


def _carve_room(rng: np.random.Generator, size: int) -> np.ndarray:
    """Walls everywhere, then a random walk (turning with probability 0.35) paints floor until
    about half of the interior is open.  Returns the wall mask."""
    walls = np.ones((size, size), dtype=bool)
    interior = (size - 2) ** 2
    r, c = (int(v) for v in rng.integers(1, size - 1, size=2))
    direction = int(rng.integers(1, 5))
    n = 20 * interior
    brushes = rng.integers(len(_BRUSHES), size=n).tolist()
    turns = rng.random(n).tolist()
    new_dirs = rng.integers(1, 5, size=n).tolist()
    open_cells = 0
    for k in range(n):
        if open_cells >= 0.5 * interior:
            break
        for br, bc in _BRUSHES[brushes[k]]:
            rr, cc = r + br, c + bc
            if 1 <= rr <= size - 2 and 1 <= cc <= size - 2 and walls[rr, cc]:
                walls[rr, cc] = False
                open_cells += 1
        if turns[k] < 0.35:
            direction = new_dirs[k]
        dr, dc = DELTAS[direction]
        r = min(max(r + dr, 1), size - 2)
        c = min(max(c + dc, 1), size - 2)
    return walls


def _reverse_play(rng: np.random.Generator, walls: np.ndarray, goals: np.ndarray, player,
                  steps: int):
    """Walk backwards from the solved state; a move away from an adjacent box pulls it along
    with probability 0.8.  Returns (boxes, player, forward solution)."""
    boxes = {(int(r), int(c)) for r, c in np.argwhere(goals)}
    forward: list[int] = []
    wall = walls.tolist()
    for a, u in zip(rng.integers(1, 5, size=steps).tolist(), rng.random(steps).tolist()):
        dr, dc = DELTAS[a]
        dest = (player[0] + dr, player[1] + dc)
        if wall[dest[0]][dest[1]] or dest in boxes:
            continue
        behind = (player[0] - dr, player[1] - dc)
        if behind in boxes and u < 0.8:
            boxes.remove(behind)
            boxes.add(player)
        player = dest
        forward.append(OPPOSITE[a])
    return frozenset(boxes), player, tuple(reversed(forward))


@functools.lru_cache(maxsize=4096)
def generate_level(level_id: int, size: int, num_boxes: int, split: str = "train") -> Level:
    """The level with this id: a pure function of its arguments (so the level set is fixed).

    Tries rooms until one has space, then keeps the best of 5 reverse plays, scored as
    (boxes off their goal) x (total box displacement), as gym-sokoban's generator does; a level
    must have every box off a goal.
    """
    split_code = {"train": 0, "test": 1}[split]
    rng = np.random.default_rng([int(level_id), split_code, size, num_boxes])
    for _attempt in range(1000):
        walls = _carve_room(rng, size)
        floor = [tuple(x) for x in np.argwhere(~walls)]
        if len(floor) < num_boxes + 4:
            continue
        picks = rng.choice(len(floor), size=num_boxes + 1, replace=False)
        goals = np.zeros_like(walls)
        for i in picks[:num_boxes]:
            goals[floor[i]] = True
        start_player = tuple(int(v) for v in floor[picks[num_boxes]])
        best, best_score = None, 0
        for _play in range(5):
            boxes, player, solution = _reverse_play(rng, walls, goals, start_player, steps=6 * size * size)
            off = sum(1 for b in boxes if not goals[b])
            targets = [tuple(g) for g in np.argwhere(goals)]
            displacement = sum(min(abs(b[0] - g[0]) + abs(b[1] - g[1]) for g in targets) for b in boxes)
            score = off * displacement
            if off == num_boxes and score > best_score:
                best, best_score = (boxes, player, solution), score
        if best is not None:
            walls.setflags(write=False)
            goals.setflags(write=False)
            return Level(walls, goals, best[0], best[1], best[2])
    raise RuntimeError(f"could not generate a {size}x{size} level with {num_boxes} boxes")


def parse_board(rows) -> Level:
    """A hand-made level from text: ``#`` wall, ``.`` goal, ``$`` box, ``*`` box on goal,
    ``@`` player, ``+`` player on goal, space floor (the usual Sokoban notation).  For tests."""
    h, w = len(rows), max(len(r) for r in rows)
    walls = np.zeros((h, w), dtype=bool)
    goals = np.zeros((h, w), dtype=bool)
    boxes, player = set(), None
    for r, row in enumerate(rows):
        for c, ch in enumerate(row.ljust(w)):
            walls[r, c] = ch == "#"
            goals[r, c] = ch in ".*+"
            if ch in "$*":
                boxes.add((r, c))
            if ch in "@+":
                player = (r, c)
    return Level(walls, goals, frozenset(boxes), player, ())


# --------------------------------------------------------------------------------------------
# The environment
# --------------------------------------------------------------------------------------------

_COLOURS = {"floor": (40, 40, 40), "wall": (120, 70, 40), "goal": (200, 60, 60),
            "box": (210, 170, 60), "box_on_goal": (90, 200, 90), "player": (70, 120, 230)}


class SokobanEnv(gym.Env):
    """See the module docstring.  State for the predicates: ``walls``, ``goals`` (bool [H, W]),
    ``boxes`` (frozenset of (row, col)), ``player`` (row, col), ``solution``."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 8}

    def __init__(self, size: int = 10, num_boxes: int = 3, split: str = "train",
                 num_levels: int | None = None, render_mode: str | None = None):
        if split not in ("train", "test"):
            raise ValueError(f"split must be 'train' or 'test', got {split!r}")
        self.size, self.num_boxes, self.split, self.num_levels = size, num_boxes, split, num_levels
        self.render_mode = render_mode
        self.cell_px = -(-36 // size)
        side = size * self.cell_px
        self.observation_space = spaces.Box(0, 255, shape=(side, side, 4), dtype=np.uint8)
        self.action_space = spaces.Discrete(5)
        self.level_id = -1

    # -- state and model ----------------------------------------------------------------------
    def simulate(self, action: int) -> Step:
        """The exact outcome of ``action`` from the current state; the env is left unchanged."""
        return move(self.walls, self.goals, self.boxes, self.player, action)

    def _obs(self) -> np.ndarray:
        grid = np.zeros((self.size, self.size, 4), dtype=np.uint8)
        grid[..., 0] = self.walls * 255
        grid[..., 1] = self.goals * 255
        for b in self.boxes:
            grid[b[0], b[1], 2] = 255
        grid[self.player[0], self.player[1], 3] = 255
        return np.repeat(np.repeat(grid, self.cell_px, axis=0), self.cell_px, axis=1)

    def _info(self) -> dict:
        return {"level_id": self.level_id,
                "boxes_on_goals": int(sum(1 for b in self.boxes if self.goals[b]))}

    # -- gymnasium API ------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if options and "board" in options:        # a hand-made level (tests)
            level = parse_board(options["board"])
            self.walls, self.goals = level.walls, level.goals
            self.boxes, self.player, self.solution = level.boxes, level.player, level.solution
            self.level_id = -1
            return self._obs(), self._info()
        if options and "level_id" in options:
            self.level_id = int(options["level_id"])
        else:
            high = self.num_levels if self.num_levels else 2 ** 31 - 1
            self.level_id = int(self.np_random.integers(high))
        level = generate_level(self.level_id, self.size, self.num_boxes, self.split)
        self.walls, self.goals = level.walls, level.goals
        self.boxes, self.player, self.solution = level.boxes, level.player, level.solution
        return self._obs(), self._info()

    def get_action_meanings(self) -> list[str]:
        """Names of the five actions, in order (read by the audit trail)."""
        return ["noop", "up", "down", "left", "right"]

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"invalid action {action!r}; expected an int in [0, 5)")
        out = self.simulate(int(action))
        self.boxes, self.player = out.boxes, out.player
        return self._obs(), float(out.reward), out.terminated, False, self._info()

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        px = 16
        img = np.zeros((self.size * px, self.size * px, 3), dtype=np.uint8)
        for r in range(self.size):
            for c in range(self.size):
                if self.walls[r, c]:
                    key = "wall"
                elif (r, c) in self.boxes:
                    key = "box_on_goal" if self.goals[r, c] else "box"
                elif (r, c) == tuple(self.player):
                    key = "player"
                elif self.goals[r, c]:
                    key = "goal"
                else:
                    key = "floor"
                img[r * px:(r + 1) * px, c * px:(c + 1) * px] = _COLOURS[key]
        return img
