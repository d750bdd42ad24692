"""The scalar engine: one world, stepped one decision at a time, reading like SPEC §2.

Decisions cycle over the rovers (0, 1, ..., N-1, 0, ...), the paper's centralized
cycling mode. `step(action)` applies the action of the rover whose turn it is.

The state lives in numpy arrays (`positions`, `carrying`, `arrived`); the rules read
them once per decision as Python lists and look the static map up in nested lists,
because numpy scalar access costs more than the rules themselves (SPEC §7: >= 50,000
decisions/s with an observation each).
"""
from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from enum import IntEnum
from typing import TypeVar

import numpy as np

from . import apf
from .config import WorldConfig
from .maps import LARGE, SMALL, Map, generate
from .metrics import EpisodeMetrics, counted_on
from .observation import (CH_BLENDER, CH_OFF_MAP, CH_OWN_MINE, CH_ROVERS, CH_TERRAIN, VISION_CHANNELS, centralized_layout,
                          observation_template, padded_static_layers, scaled_coordinates, window_layers)


class Action(IntEnum):
    UP = 0
    DOWN = 1
    LEFT = 2
    RIGHT = 3
    WAIT = 4
    COLLECT = 5
    MIX = 6


N_ACTIONS = len(Action)
MOVES = {Action.UP: (-1, 0), Action.DOWN: (1, 0), Action.LEFT: (0, -1), Action.RIGHT: (0, 1)}
_ROW_COL = np.arange(2)  # picks (row, col) scales in scaled_coordinates lookups
MOVE_DELTAS = np.array([(-1, 0), (1, 0), (0, -1), (0, 1), (0, 0), (0, 0), (0, 0)], dtype=np.int64)


def step_action(here: int, there: int, width: int) -> Action:
    """The move from flat cell `here` to `there` (row * width + col; one step or none: WAIT)."""
    for action, (dr, dc) in MOVES.items():
        if there - here == dr * width + dc:
            return action
    if there == here:
        return Action.WAIT
    raise ValueError(f"cells {here} -> {there} are not one step apart on a grid of width {width}")


class Phase(IntEnum):
    """A rover's task state."""

    TO_MINE = 0
    CARRYING = 1
    IN_ZONE = 2
    DONE = 3


class Event(IntEnum):
    """What a decision did (one per decision; `entered_zone` is reported beside it)."""

    MOVED = 0
    MOVED_SMALL = 1
    BLOCKED = 2
    CRASH = 3
    WAITED = 4
    COLLECTED = 5
    INVALID = 6
    MIXED = 7


COUNTED_ON = {e: counted_on(e.name) for e in Event}  # the EpisodeMetrics fields each event adds one to


class InvalidActionError(ValueError):
    pass


@dataclass(frozen=True)
class StepResult:
    reward: float
    terminated: bool  # the episode ended by a successful mix
    truncated: bool  # the decision limit was reached without a mix
    event: Event
    entered_zone: bool
    rover: int


def _step_result(reward: float, terminated: bool, truncated: bool, event: Event, entered_zone: bool,
                 rover: int) -> StepResult:
    """StepResult(...) without the frozen dataclass's per-field object.__setattr__ (2.5 us of a 10 us step)."""
    res = object.__new__(StepResult)
    res.__dict__.update(reward=reward, terminated=terminated, truncated=truncated, event=event,
                        entered_zone=entered_zone, rover=rover)
    return res


def near_large_field(grid: np.ndarray) -> np.ndarray:
    """True at cells with a large obstacle among their 8 neighbours."""
    pad = np.pad(grid == LARGE, 1)
    h, w = grid.shape
    out = np.zeros((h, w), dtype=bool)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            if dr or dc:
                out |= pad[1 + dr: 1 + dr + h, 1 + dc: 1 + dc + w]
    return out


class World:
    """One episode on one map: the true state, the rules, the metrics."""

    def __init__(self, cfg: WorldConfig, world_map: Map):
        if world_map.n_rovers != cfg.n_rovers or world_map.shape != (cfg.height, cfg.width):
            raise ValueError(f"map has {world_map.n_rovers} rovers on {world_map.shape}; config wants "
                             f"{cfg.n_rovers} on {(cfg.height, cfg.width)}")
        self.cfg, self.map = cfg, world_map
        self.fields = apf.shaping_fields(world_map, cfg.shaping)
        self.near_large = near_large_field(world_map.grid)
        self.zone = world_map.zone_mask()
        self._terrain, self._off_map = padded_static_layers(world_map.grid, cfg.vision_radius)
        # the same static tables as nested lists of Python scalars (the same float64 values)
        self._grid = world_map.grid.tolist()
        self._in_zone = self.zone.tolist()
        self._near = self.near_large.tolist()
        self._static = self.fields.static.tolist()
        self._target = self.fields.target.tolist()
        self._rover = self.fields.rover.tolist()
        self._mines = [tuple(p) for p in world_map.mines.tolist()]
        # observation parts: window layers, scaled coordinates, and the cached vector (static slots filled)
        self._layers = window_layers(world_map.grid, world_map.blender, cfg.vision_radius)
        self._coords = scaled_coordinates(world_map.shape)
        lay = {name: sl for name, sl, _ in centralized_layout(cfg)}
        self._obs_pos, self._obs_carrying, self._obs_turn = lay["rover_pos"], lay["carrying"], lay["turn"].start
        self._obs = observation_template(cfg, world_map.blender, world_map.mines)
        self._windows: dict[tuple[int, int], np.ndarray] = {}
        self._obs_positions: list[list[int]] | None = None  # the positions self._obs's visions show
        self._phi_state: tuple[list | None, list | None, float] = (None, None, 0.0)  # (positions, carrying, Phi)
        self.reset()

    @classmethod
    def from_seed(cls, cfg: WorldConfig, seed: int) -> "World":
        return cls(cfg, generate(cfg, seed))

    # ---- state -------------------------------------------------------------------------
    def reset(self) -> None:
        self.positions = self.map.starts.copy()
        self.carrying = np.zeros(self.cfg.n_rovers, dtype=bool)
        self.arrived = np.zeros(self.cfg.n_rovers, dtype=bool)
        self.turn = 0
        self.t = 0
        self.terminated = False
        self.truncated = False
        self.metrics = EpisodeMetrics()
        self.trajectory: list[np.ndarray] = [self.positions.copy()]

    @property
    def done(self) -> bool:
        return self.terminated or self.truncated

    def phase(self, i: int) -> Phase:
        if self.terminated:
            return Phase.DONE
        if not self.carrying[i]:
            return Phase.TO_MINE
        r, c = self.positions[i].tolist()
        return Phase.IN_ZONE if self._in_zone[r][c] else Phase.CARRYING

    def state(self) -> dict[str, np.ndarray | int | bool]:
        """The dynamic state, as the fleet publishes and replay verifies it."""
        return {"positions": self.positions.copy(), "carrying": self.carrying.copy(), "arrived": self.arrived.copy(),
                "turn": self.turn, "t": self.t, "terminated": self.terminated, "truncated": self.truncated}

    # ---- rules -------------------------------------------------------------------------
    def _all_in_zone(self, pos: list[list[int]], carrying: list[bool]) -> bool:
        return all(carrying) and all(self._in_zone[r][c] for r, c in pos)

    def step(self, action: int) -> StepResult:
        if self.done:
            raise RuntimeError("episode is over: call reset()")
        if not isinstance(action, (int, np.integer)) or not 0 <= int(action) < N_ACTIONS:
            raise InvalidActionError(f"action={action!r} is invalid: must be an integer in [0, {N_ACTIONS}) "
                                     f"({', '.join(a.name.lower() for a in Action)})")
        a, i, rw, m = int(action), self.turn, self.cfg.rewards, self.metrics
        pos, carrying, zone, grid = self.positions.tolist(), self.carrying.tolist(), self._in_zone, self._grid
        phi_before = self._potential(pos, carrying) if self.fields.mode == "potential" else 0.0
        r, c = pos[i]
        if a in MOVES:
            dr, dc = MOVES[a]
            nr, nc = r + dr, c + dc
            h, w = self.map.shape
            occupied = [(qr, qc) for j, (qr, qc) in enumerate(pos) if j != i]
            # (the zone is never full for an entering rover: the config demands N_rb >= N)
            if not (0 <= nr < h and 0 <= nc < w) or grid[nr][nc] == LARGE:
                event, reward = Event.BLOCKED, rw.blocked
            elif (nr, nc) in occupied:
                event, reward = Event.CRASH, rw.crash
            else:
                self.positions[i] = pos[i] = [nr, nc]
                r, c = nr, nc
                if grid[nr][nc] == SMALL:
                    event, reward = Event.MOVED_SMALL, rw.move_small
                else:
                    event, reward = Event.MOVED, rw.move_free
        elif a == Action.WAIT:
            event, reward = Event.WAITED, rw.wait
        elif a == Action.COLLECT:
            if not carrying[i] and (r, c) == self._mines[i]:
                self.carrying[i] = carrying[i] = True
                event, reward = Event.COLLECTED, rw.collect
            else:
                event, reward = Event.INVALID, rw.invalid
        else:  # MIX
            if self._all_in_zone(pos, carrying):
                event, reward = Event.MIXED, rw.mix
                self.terminated = True
                m.success = True
            else:
                event, reward = Event.INVALID, rw.invalid
        counts = m.__dict__  # one dict update per counted field: the step's hot path
        for name in COUNTED_ON[event]:
            counts[name] += 1

        if self.cfg.task == "reach" and all(tuple(q) == mine for q, mine in zip(pos, self._mines)):
            self.terminated = True
            m.success = True
        entered = carrying[i] and not self.arrived[i] and zone[r][c]
        if entered:
            self.arrived[i] = True
            reward += rw.enter_zone
            if m.first_arrival < 0:
                m.first_arrival = self.t
            if self.arrived.all():
                m.last_arrival = self.t
        if self._near[r][c]:
            m.near_large += 1

        task_reward = reward
        reward += self._shaping(i, pos, carrying, phi_before)
        self.t += 1
        m.decisions = self.t
        m.task_reward += task_reward
        m.total_reward += reward
        if not self.terminated and self.t >= self.cfg.max_decisions:
            self.truncated = True
        self.turn = (self.turn + 1) % self.cfg.n_rovers
        self.trajectory.append(self.positions.copy())
        return _step_result(float(reward), self.terminated, self.truncated, event, entered, i)

    # ---- heuristic ---------------------------------------------------------------------
    def _rover_term(self, i: int, pos: list[list[int]] | None = None) -> float:
        """Term of the nearest other rover (Eq. 19: the strongest one), 0 inside the zone."""
        if pos is None:
            pos = self.positions.tolist()
        r, c = pos[i]
        if self._in_zone[r][c] or self.cfg.n_rovers < 2:
            return 0.0
        h, w = self.map.shape
        return min(self._rover[qr - r + h - 1][qc - c + w - 1] for j, (qr, qc) in enumerate(pos) if j != i)

    def _heuristic(self, i: int, pos: list[list[int]], carrying: list[bool]) -> float:
        r, c = pos[i]
        target = self.cfg.n_rovers if carrying[i] else i
        return self._static[r][c] + self._target[target][r][c] + self._rover_term(i, pos)

    def _potential(self, pos: list[list[int]], carrying: list[bool]) -> float:
        """Sum of phi_i in rover order; remembers the last state, so Phi(s) of a step is the previous Phi(s')."""
        if pos == self._phi_state[0] and carrying == self._phi_state[1]:
            return self._phi_state[2]
        total = 0.0
        for i in range(self.cfg.n_rovers):
            total += self._heuristic(i, pos, carrying)
        self._phi_state = (list(pos), list(carrying), total)  # step replaces pos items, never mutates them
        return total

    def rover_heuristic(self, i: int) -> float:
        """h of Eq. 13 (paper mode) or phi_i (potential mode) for rover i where it stands."""
        return self._heuristic(i, self.positions.tolist(), self.carrying.tolist())

    def potential(self) -> float:
        """Phi(s) = sum_i phi_i; 0 in the terminal state (potential mode)."""
        if self.terminated:
            return 0.0
        return self._potential(self.positions.tolist(), self.carrying.tolist())

    def _shaping(self, i: int, pos: list[list[int]], carrying: list[bool], phi_before: float) -> float:
        mode = self.fields.mode
        if mode == "paper":
            return self._heuristic(i, pos, carrying)
        if mode == "potential":
            return self.cfg.shaping_gamma * (0.0 if self.terminated else self._potential(pos, carrying)) - phi_before
        return 0.0

    # ---- observations ------------------------------------------------------------------
    def vision(self, i: int) -> np.ndarray:
        """Rover i's (5, 2n+1, 2n+1) int8 window; channels as in observation.VISION_CHANNELS."""
        n = self.cfg.vision_radius
        s = 2 * n + 1
        pos = self.positions.tolist()
        r, c = pos[i]
        v = np.zeros((len(VISION_CHANNELS), s, s), dtype=np.int8)
        v[CH_TERRAIN] = self._terrain[r: r + s, c: c + s]
        v[CH_OFF_MAP] = self._off_map[r: r + s, c: c + s]
        for j, (qr, qc) in enumerate(pos):
            if j != i and abs(qr - r) <= n and abs(qc - c) <= n:
                v[CH_ROVERS, qr - r + n, qc - c + n] = 1
        mr, mc = self._mines[i]
        if abs(mr - r) <= n and abs(mc - c) <= n:
            v[CH_OWN_MINE, mr - r + n, mc - c + n] = 1
        br, bc = self.map.blender.tolist()
        if abs(br - r) <= n and abs(bc - c) <= n:
            v[CH_BLENDER, br - r + n, bc - c + n] = 1
        return v

    def visions(self) -> np.ndarray:
        return np.stack([self.vision(i) for i in range(self.cfg.n_rovers)])

    def observe(self) -> np.ndarray:
        """The centralized observation (Eq. 12 + turn), layout in observation.centralized_layout.

        Equal to observation.flatten(self.visions(), ...). Built from precomputed parts into a
        cached vector whose vision and position slots are redone only when a rover has moved
        (compared by value, so any change of `positions` is seen); a copy is returned.
        """
        obs, pos = self._obs, self.positions.tolist()
        if pos != self._obs_positions:
            self._write_visions(obs, pos)
            obs[self._obs_pos] = self._coords[self.positions, _ROW_COL].reshape(-1)
            self._obs_positions = pos
        obs[self._obs_carrying] = self.carrying
        obs[self._obs_turn: self._obs_turn + self.cfg.n_rovers] = 0.0
        obs[self._obs_turn + self.turn] = 1.0
        return obs.copy()

    def _write_visions(self, obs: np.ndarray, pos: list[list[int]]) -> None:
        n = self.cfg.vision_radius
        s = 2 * n + 1
        block = len(VISION_CHANNELS) * s * s
        for i, (r, c) in enumerate(pos):
            base = i * block
            obs[base: base + block] = self._window(r, c)
            for j, (qr, qc) in enumerate(pos):
                if j != i and abs(qr - r) <= n and abs(qc - c) <= n:
                    obs[base + (CH_ROVERS * s + qr - r + n) * s + qc - c + n] = 1.0
            mr, mc = self._mines[i]
            if abs(mr - r) <= n and abs(mc - c) <= n:
                obs[base + (CH_OWN_MINE * s + mr - r + n) * s + mc - c + n] = 1.0

    def _window(self, r: int, c: int) -> np.ndarray:
        """The flat static window at (r, c), made on first visit: a contiguous copy is 4x faster than a 3-D slice."""
        w = self._windows.get((r, c))
        if w is None:
            s = 2 * self.cfg.vision_radius + 1
            w = self._windows[(r, c)] = self._layers[:, r: r + s, c: c + s].ravel()
        return w


# ---- replay ------------------------------------------------------------------------
Seen = TypeVar("Seen")


def replay_steps(world: World, actions: Iterable[int], before: Callable[[World], Seen] | None = None
                 ) -> Iterator[tuple[int, Seen | None, StepResult]]:
    """Apply recorded actions to `world` one by one, yielding (action, before(world), what the step did).

    `before` reads the world in the state the action was chosen in (a policy's observation, whose
    turn it was, the recorded state to compare), which the caller cannot see once the step is made.
    Stops at the episode's end, as the world refuses any further step.
    """
    for a in actions:
        if world.done:
            return
        seen = before(world) if before is not None else None
        yield a, seen, world.step(a)


def replay(cfg: WorldConfig, seed: int, actions: Iterable[int]) -> World:
    """The world of map `seed` after the recorded `actions` (its trajectory, metrics, state): no policy needed."""
    world = World.from_seed(cfg, seed)
    for _ in replay_steps(world, actions):
        pass
    return world
