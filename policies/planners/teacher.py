"""The privileged teacher: a full-map, cost-aware rule that labels any state of a batch of worlds.

`rainbow-fleet` learns from it (DAgger: the student drives, the teacher says what it would
have done in the student's own states). It sees the whole map, so it is never the
student's input — only its label. Per map it holds one Dijkstra cost-to-go field per
rover's mine and one to the mixing zone, over step costs that price the paper's APF
concerns: a small obstacle costs `small_cost` more than a free cell, a cell beside a large
obstacle `near_cost` more. From those fields its rule, for the rover whose turn it is:

* every rover carrying and in the zone: MIX; on its own mine without material: COLLECT;
* carrying and in the zone: WAIT (never fidget: Table 4 charges a move less than a wait, but
  a move in the zone buys nothing); in a zone shared by many rovers (`inward_from` or more)
  step to a free zone cell nearer the blender, so the later arrivals find room at the edge;
* otherwise the free neighbour with the least step cost + cost-to-go; WAIT when that is a
  detour worse than `detour` (a rover in the way moves on at its own turn).

Vectorised over environments: one gather per candidate move, no per-env Python.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from worldsim.batch import BatchWorld, MapPool
from worldsim.engine import Action
from worldsim.maps import LARGE, SMALL

from policies.features.belief import cost_to_go

_WAIT, _COLLECT, _MIX = int(Action.WAIT), int(Action.COLLECT), int(Action.MIX)
LOSS = 8.0  # the worst advantage: a blocked move or a crash (Table 4: -8), an invalid COLLECT / MIX


@dataclass(frozen=True)
class TeacherCosts:
    """What the teacher's routes pay, besides one per step (tuned on the selection suite)."""

    small_cost: float = 1.5
    near_cost: float = 0.35
    detour: float = 1.0  # a free neighbour at most this much worse than the best route is taken; else WAIT
    inward_from: int = 4  # rovers per world from which arrived rovers make room in the zone
    patience: int = 2  # turns a rover waits for another in its way before it goes round


def entry_costs(grid: np.ndarray, c: TeacherCosts) -> np.ndarray:
    """Cost of entering each cell (inf: a large obstacle)."""
    h, w = grid.shape
    pad = np.pad(grid == LARGE, 1)
    near = np.zeros((h, w), dtype=bool)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            near |= pad[1 + dr: 1 + dr + h, 1 + dc: 1 + dc + w]
    cost = 1.0 + c.small_cost * (grid == SMALL) + c.near_cost * near
    cost[grid == LARGE] = np.inf
    return cost


class Teacher:
    """Fields of every map of a pool, in the batch engine's padded flat cells, and `actions`."""

    def __init__(self, pool: MapPool, costs: TeacherCosts = TeacherCosts()):
        cfg = pool.cfg
        self.pool, self.costs, self.n = pool, costs, cfg.n_rovers
        h, w = cfg.height, cfg.width
        fields, cell_cost = [], []
        for m in pool.maps:
            cost = entry_costs(m.grid, costs)
            zone = [tuple(rc) for rc in np.argwhere(m.zone_mask() & (m.grid != LARGE))]
            goals = [[tuple(mine)] for mine in m.mines] + [zone]
            f = [cost_to_go(cost, np.asarray(g, dtype=np.int64).reshape(-1, 2), len(g)) for g in goals]
            fields.append(np.pad(np.stack(f), [(0, 0), (1, 1), (1, 1)], constant_values=np.inf).reshape(len(f), -1))
            cell_cost.append(np.pad(cost, 1, constant_values=np.inf).reshape(-1))
        self.fields = np.stack(fields).astype(np.float32)  # (M, N+1, P): to each mine, then to the zone
        self.cell_cost = np.stack(cell_cost).astype(np.float32)  # (M, P)
        self.delta = np.array([-(w + 2), w + 2, -1, 1], dtype=np.int64)
        self._blender = np.array([(m.blender[0] + 1) * (w + 2) + m.blender[1] + 1 for m in pool.maps], dtype=np.int64)
        self._wp = w + 2
        self._zone_cache: dict[tuple[int, bytes], np.ndarray] = {}

    def actions(self, world: BatchWorld, values: np.ndarray | None = None) -> np.ndarray:
        """The teacher's action for the acting rover of every env of `world` (its pool must be ours): the
        best of `values` (this state's, computed if not given), moves first on a tie; it remembers who waited."""
        act = np.argmax(self.values(world) if values is None else values, axis=1)
        b, i = np.arange(world.n_envs), world.turn
        waited = self._waits(world)
        waited[b, i] = np.where(act == _WAIT, waited[b, i] + 1, 0)
        return act

    def values(self, world: BatchWorld) -> np.ndarray:
        """(B, 7) float32: each action's advantage to the teacher, 0 for the best, -LOSS at worst (a move
        into a large obstacle or a rover, an invalid COLLECT / MIX). A move's is minus what it adds to
        the route's cost-to-go; what the student learns to predict, so that under partial observation
        it picks the action of the least expected cost, not the teacher's most frequent choice."""
        b = np.arange(world.n_envs)
        m, i = world.map_ids, world.turn
        here = world._cells[b, i]  # padded flat cells
        carrying, all_in = world.carrying[b, i], (world._n_carrying == self.n) & (world._in_zone == self.n)
        in_zone = self.pool.zone[m, here]
        adv = np.full((world.n_envs, 7), -LOSS, dtype=np.float32)
        adv[:, :5] = self._route(world, b, m, i, here)
        resting = carrying & in_zone & ~all_in
        adv[resting, :5] = self._in_zone_values(world, m[resting], here[resting])
        collect = ~carrying & (here == self.pool.mine_cells[m, i])
        for rows, a in ((collect, _COLLECT), (all_in, _MIX)):
            adv[rows, :5] = np.minimum(adv[rows, :5], -2.0)
            adv[rows, a] = 0.0
        return adv

    def _route(self, world: BatchWorld, b: np.ndarray, m: np.ndarray, i: np.ndarray, here: np.ndarray) -> np.ndarray:
        """(B, 5) values of the moves and WAIT along the cost-to-go. WAIT is worth a `detour` (and a bit):
        waiting for a rover in the way beats going round it, unless it rests (carrying in the zone) or this
        rover has already waited `patience` turns in a row for it."""
        waited = self._waits(world)
        field = self.fields[m, np.where(world.carrying[b, i], self.n, i)]  # (B, P)
        for e in np.flatnonzero(world.carrying[b, i] & ~self.pool.zone[m, here] & (world._in_zone > 0)):
            field[e] = self._free_zone_field(world, int(e))
        nxt = here[:, None] + self.delta[None]  # (B, 4)
        val = self.cell_cost[m[:, None], nxt] + np.take_along_axis(field, nxt, 1)
        taken = world._occupied[b[:, None], nxt]
        best = np.argmin(val, axis=1)
        blocked = taken[b, best]
        occupant_rests = self.pool.zone[m, nxt[b, best]] & blocked  # a rover in the zone only leaves when pushed
        give_way = ~blocked | occupant_rests | (waited[b, i] >= self.costs.patience)
        out = np.empty((len(b), 5), dtype=np.float32)
        with np.errstate(invalid="ignore"):  # no route at all (inf - inf): every move is worth the least
            gain = field[b, here][:, None] - np.where(taken, np.inf, val)
        out[:, :4] = np.clip(np.nan_to_num(gain, nan=-LOSS), -LOSS, 0.0)
        out[:, 4] = np.where(give_way, -LOSS + 1.0, -self.costs.detour - 0.01)
        return out

    def _in_zone_values(self, world: BatchWorld, m: np.ndarray, here: np.ndarray) -> np.ndarray:
        """(k, 5): WAIT is best; a move costs one. With many rovers a free zone cell nearer the blender is
        as good as waiting, and taken first, so the later arrivals find room at the edge."""
        k = len(here)
        nxt, occupied = here[:, None] + self.delta[None], world._occupied
        free = ~occupied[np.arange(k)[:, None], nxt] & np.isfinite(self.cell_cost[m[:, None], nxt])
        out = np.where(free, -1.0, -LOSS).astype(np.float32)
        out = np.concatenate([out, np.zeros((k, 1), np.float32)], axis=1)
        if self.n >= self.costs.inward_from:
            blender = self._blender[m]
            ring = lambda c: np.maximum(np.abs(c // self._wp - (blender // self._wp)[:, None]),
                                        np.abs(c % self._wp - (blender % self._wp)[:, None]))
            inward = free & self.pool.zone[m[:, None], nxt] & (ring(nxt) < ring(here[:, None]))
            out[:, :4] = np.where(inward, 0.0, out[:, :4])
            out[:, 4] = np.where(inward.any(1), -0.5, 0.0)
        return out

    def _free_zone_field(self, world: BatchWorld, e: int) -> np.ndarray:
        """Cost-to-go to the zone cells nobody rests on, around the rovers that rest there (cached per
        map and resting set: the field changes only when a rover arrives)."""
        m = int(world.map_ids[e])
        cells = world._cells[e]
        resting = np.sort(cells[world.carrying[e] & self.pool.zone[m, cells]])
        key = (m, resting.tobytes())
        f = self._zone_cache.get(key)
        if f is None:
            if len(self._zone_cache) > 20_000:
                self._zone_cache.clear()
            cost = self.cell_cost[m].astype(np.float64)
            cost[resting] = np.inf
            free = np.flatnonzero(self.pool.zone[m] & np.isfinite(cost))
            h, w = self.pool.cfg.height + 2, self._wp
            f = (cost_to_go(cost.reshape(h, w), np.stack([free // w, free % w], 1), len(free)).reshape(-1)
                 if len(free) else self.fields[m, self.n]).astype(np.float32)
            self._zone_cache[key] = f
        return f

    def _waits(self, world: BatchWorld) -> np.ndarray:
        """Turns each rover of `world` has waited in a row (restarted with each episode)."""
        if getattr(self, "_waited", None) is None or self._waited.shape != (world.n_envs, self.n):
            self._waited = np.zeros((world.n_envs, self.n), dtype=np.int64)
        self._waited[world.t < self.n] = 0
        return self._waited
