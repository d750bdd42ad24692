"""The scalar engine: one world, stepped one decision at a time, reading like SPEC §2.

Decisions cycle over the rovers (0, 1, ..., N-1, 0, ...), the paper's centralized
cycling mode. `step(action)` applies the action of the rover whose turn it is.
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from . import apf
from .config import WorldConfig
from .maps import LARGE, SMALL, Map, generate
from .metrics import EpisodeMetrics
from .observation import CH_BLENDER, CH_OFF_MAP, CH_OWN_MINE, CH_ROVERS, CH_TERRAIN, VISION_CHANNELS, flatten, padded_static_layers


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
MOVE_DELTAS = np.array([(-1, 0), (1, 0), (0, -1), (0, 1), (0, 0), (0, 0), (0, 0)], dtype=np.int64)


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
        return Phase.IN_ZONE if self.zone[tuple(self.positions[i])] else Phase.CARRYING

    def state(self) -> dict[str, np.ndarray | int | bool]:
        """The dynamic state, as the fleet publishes and replay verifies it."""
        return {"positions": self.positions.copy(), "carrying": self.carrying.copy(), "arrived": self.arrived.copy(),
                "turn": self.turn, "t": self.t, "terminated": self.terminated, "truncated": self.truncated}

    # ---- rules -------------------------------------------------------------------------
    def _all_in_zone(self) -> bool:
        return bool(self.carrying.all() and all(self.zone[tuple(p)] for p in self.positions))

    def step(self, action: int) -> StepResult:
        if self.done:
            raise RuntimeError("episode is over: call reset()")
        if not isinstance(action, (int, np.integer)) or not 0 <= int(action) < N_ACTIONS:
            raise InvalidActionError(f"action={action!r} is invalid: must be an integer in [0, {N_ACTIONS}) "
                                     f"({', '.join(a.name.lower() for a in Action)})")
        a, i, rw, m = Action(int(action)), self.turn, self.cfg.rewards, self.metrics
        phi_before = self.potential() if self.fields.mode == "potential" else 0.0
        r, c = (int(x) for x in self.positions[i])
        if a in MOVES:
            dr, dc = MOVES[a]
            nr, nc = r + dr, c + dc
            h, w = self.map.shape
            occupied = [tuple(p) for j, p in enumerate(self.positions) if j != i]
            zone_full = self.zone[nr, nc] if (0 <= nr < h and 0 <= nc < w) else False
            zone_full = zone_full and not self.zone[r, c] and sum(self.zone[p] for p in occupied) >= self.cfg.zone_capacity
            if not (0 <= nr < h and 0 <= nc < w) or self.map.grid[nr, nc] == LARGE or zone_full:
                event, reward = Event.BLOCKED, rw.blocked
                m.blocked += 1
            elif (nr, nc) in occupied:
                event, reward = Event.CRASH, rw.crash
                m.crashes += 1
            else:
                self.positions[i] = (nr, nc)
                m.path_length += 1
                if self.map.grid[nr, nc] == SMALL:
                    event, reward = Event.MOVED_SMALL, rw.move_small
                    m.small_crossings += 1
                else:
                    event, reward = Event.MOVED, rw.move_free
        elif a == Action.WAIT:
            event, reward = Event.WAITED, rw.wait
            m.waits += 1
        elif a == Action.COLLECT:
            if not self.carrying[i] and (r, c) == tuple(self.map.mines[i]):
                self.carrying[i] = True
                event, reward = Event.COLLECTED, rw.collect
            else:
                event, reward = Event.INVALID, rw.invalid
                m.invalid += 1
        else:  # MIX
            if self._all_in_zone():
                event, reward = Event.MIXED, rw.mix
                self.terminated = True
                m.success = True
            else:
                event, reward = Event.INVALID, rw.invalid
                m.invalid += 1

        entered = bool(self.carrying[i] and not self.arrived[i] and self.zone[tuple(self.positions[i])])
        if entered:
            self.arrived[i] = True
            reward += rw.enter_zone
            if m.first_arrival < 0:
                m.first_arrival = self.t
            if self.arrived.all():
                m.last_arrival = self.t
        if self.near_large[tuple(self.positions[i])]:
            m.near_large += 1

        task_reward = reward
        reward += self._shaping(i, phi_before)
        self.t += 1
        m.decisions = self.t
        m.task_reward += task_reward
        m.total_reward += reward
        if not self.terminated and self.t >= self.cfg.max_decisions:
            self.truncated = True
        self.turn = (self.turn + 1) % self.cfg.n_rovers
        self.trajectory.append(self.positions.copy())
        return StepResult(float(reward), self.terminated, self.truncated, event, entered, i)

    # ---- heuristic ---------------------------------------------------------------------
    def _rover_term(self, i: int) -> float:
        """Term of the nearest other rover (Eq. 19: the strongest one), 0 inside the zone."""
        p = self.positions[i]
        if self.zone[tuple(p)] or self.cfg.n_rovers < 2:
            return 0.0
        h, w = self.map.shape
        return min(float(self.fields.rover[q[0] - p[0] + h - 1, q[1] - p[1] + w - 1])
                   for j, q in enumerate(self.positions) if j != i)

    def _target_index(self, i: int) -> int:
        return self.cfg.n_rovers if self.carrying[i] else i

    def rover_heuristic(self, i: int) -> float:
        """h of Eq. 13 (paper mode) or phi_i (potential mode) for rover i where it stands."""
        r, c = self.positions[i]
        f = self.fields
        return float(f.static[r, c]) + float(f.target[self._target_index(i), r, c]) + self._rover_term(i)

    def potential(self) -> float:
        """Phi(s) = sum_i phi_i; 0 in the terminal state (potential mode)."""
        if self.terminated:
            return 0.0
        total = 0.0
        for i in range(self.cfg.n_rovers):
            total += self.rover_heuristic(i)
        return total

    def _shaping(self, i: int, phi_before: float) -> float:
        mode = self.fields.mode
        if mode == "paper":
            return self.rover_heuristic(i)
        if mode == "potential":
            return self.cfg.shaping_gamma * self.potential() - phi_before
        return 0.0

    # ---- observations ------------------------------------------------------------------
    def vision(self, i: int) -> np.ndarray:
        """Rover i's (5, 2n+1, 2n+1) int8 window; channels as in observation.VISION_CHANNELS."""
        n = self.cfg.vision_radius
        s = 2 * n + 1
        r, c = (int(x) for x in self.positions[i])
        v = np.zeros((len(VISION_CHANNELS), s, s), dtype=np.int8)
        v[CH_TERRAIN] = self._terrain[r: r + s, c: c + s]
        v[CH_OFF_MAP] = self._off_map[r: r + s, c: c + s]
        for j, (qr, qc) in enumerate(self.positions):
            if j != i and abs(qr - r) <= n and abs(qc - c) <= n:
                v[CH_ROVERS, qr - r + n, qc - c + n] = 1
        mr, mc = self.map.mines[i]
        if abs(mr - r) <= n and abs(mc - c) <= n:
            v[CH_OWN_MINE, mr - r + n, mc - c + n] = 1
        br, bc = self.map.blender
        if abs(br - r) <= n and abs(bc - c) <= n:
            v[CH_BLENDER, br - r + n, bc - c + n] = 1
        return v

    def visions(self) -> np.ndarray:
        return np.stack([self.vision(i) for i in range(self.cfg.n_rovers)])

    def observe(self) -> np.ndarray:
        """The centralized observation (Eq. 12 + turn), layout in observation.centralized_layout."""
        return flatten(self.visions(), self.positions, self.map.blender, self.map.mines, self.carrying, self.turn,
                       self.map.shape)
