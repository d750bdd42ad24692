"""A simple full-map controller: each decision, step along a cheapest route to the acting
rover's current target, treating the other rovers as blocked. The world demo's built-in
controller and a strong reference (SPEC §4: 100% of the validation maps)."""
from __future__ import annotations

import heapq

import numpy as np

from worldsim.config import WorldConfig
from worldsim.engine import MOVE_DELTAS, Action
from worldsim.maps import LARGE, SMALL, Map
from worldsim.observation import centralized_layout

SMALL_COST = 3.0  # a small obstacle costs as much as its Table 4 penalty (-3 vs -0.5 per move: x6 is too shy)


class GreedyBFSPolicy:
    name = "bfs"
    needs_full_map = True

    def reset(self, cfg: WorldConfig, world_map: Map | None, seed: int) -> None:
        if world_map is None:
            raise ValueError("the bfs controller needs the full map")
        self.cfg, self.map = cfg, world_map
        self.zone = world_map.zone_mask()
        lay = {name: sl for name, sl, _ in centralized_layout(cfg)}
        self._pos, self._carry, self._turn = lay["rover_pos"], lay["carrying"], lay["turn"]
        self._scale = np.array([max(cfg.height - 1, 1), max(cfg.width - 1, 1)], dtype=np.float64)

    def _decode(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
        pos = np.rint(obs[self._pos].reshape(-1, 2) * self._scale).astype(np.int64)
        return pos, obs[self._carry] > 0.5, int(np.argmax(obs[self._turn]))

    def act(self, obs: np.ndarray) -> int:
        pos, carrying, i = self._decode(obs)
        here = tuple(int(x) for x in pos[i])
        if not carrying[i]:
            if here == tuple(self.map.mines[i]):
                return int(Action.COLLECT)
            goals = {tuple(int(x) for x in self.map.mines[i])}
        else:
            if carrying.all() and all(self.zone[tuple(p)] for p in pos):
                return int(Action.MIX)
            if self.zone[here]:
                return int(Action.WAIT)
            goals = {tuple(p) for p in np.argwhere(self.zone & (self.map.grid != LARGE))}
        blocked = {tuple(int(x) for x in p) for j, p in enumerate(pos) if j != i}
        step = self._first_step(here, goals - blocked, blocked)
        return int(Action.WAIT) if step is None else step

    def _first_step(self, start, goals, blocked) -> int | None:
        """Dijkstra from start; the first move of a cheapest path to any goal."""
        grid, (h, w) = self.map.grid, self.map.shape
        best = {start: 0.0}
        heap: list[tuple[float, tuple[int, int], int]] = []
        for a in range(4):
            nr, nc = start[0] + MOVE_DELTAS[a][0], start[1] + MOVE_DELTAS[a][1]
            if 0 <= nr < h and 0 <= nc < w and grid[nr, nc] != LARGE and (nr, nc) not in blocked:
                cost = SMALL_COST if grid[nr, nc] == SMALL else 1.0
                heapq.heappush(heap, (cost, (int(nr), int(nc)), a))
        while heap:
            d, cell, first = heapq.heappop(heap)
            if d >= best.get(cell, np.inf):
                continue
            best[cell] = d
            if cell in goals:
                return first
            for dr, dc in MOVE_DELTAS[:4]:
                nr, nc = cell[0] + dr, cell[1] + dc
                if 0 <= nr < h and 0 <= nc < w and grid[nr, nc] != LARGE and (nr, nc) not in blocked:
                    nd = d + (SMALL_COST if grid[nr, nc] == SMALL else 1.0)
                    if nd < best.get((nr, nc), np.inf):
                        heapq.heappush(heap, (nd, (int(nr), int(nc)), first))
        return None
