"""Multi-agent A* (the paper's baseline, refs 23-24), made strong and fast.

Full-map planner: each rover start -> own mine (collect) -> a parking cell of the mixing
zone, cost aware (a small obstacle costs SMALL_COST, a cell next to a large obstacle
costs NEAR_LARGE_COST more: the safety margin), planned in space-time with prioritized
planning against a reservation table, so that the cycling order never produces a crash.
Priority: the rover with the longest route plans first; other orders are tried
only when that one finds no conflict-free plan. Arrivals are aligned: a rover that would reach the zone
early waits at its mine instead, so the fleet meets at the blender together.

Rounds: rover i's k-th decision (k = 0, 1, ...) is decision k*N + i of the episode.
Rover j entering cell c in round t meets rover i's position of round t (i < j) or t-1
(i > j), and i's next move meets j's new cell, so a planned rover reserves its cell at
rounds t-1, t and t+1 — conservative, and exact enough for a 4-connected grid.
"""
from __future__ import annotations

import heapq
import itertools
import time

import numpy as np

from worldsim.config import WorldConfig
from worldsim.engine import Action
from worldsim.maps import LARGE, SMALL, Map
from worldsim.observation import centralized_layout

from policies.base import MEMORY_BUDGET, PlannerBudgetError

SMALL_COST = 3.0
NEAR_LARGE_COST = 1.0
WAIT_COST = 1.0
MAX_ORDERS = 6
HORIZON_SLACK = 200  # rounds beyond the static estimate before a search gives up
STATE_BYTES = 400  # what one (cell, round) search state holds: dict entries, parent link, heap entry
_DIRS = ((-1, 0, Action.UP), (1, 0, Action.DOWN), (0, -1, Action.LEFT), (0, 1, Action.RIGHT))


def step_costs(grid: np.ndarray) -> np.ndarray:
    """Cost of entering each cell (inf: large obstacle)."""
    h, w = grid.shape
    cost = np.where(grid == SMALL, SMALL_COST, 1.0)
    pad = np.pad(grid == LARGE, 1)
    near = np.zeros((h, w), dtype=bool)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            near |= pad[1 + dr: 1 + dr + h, 1 + dc: 1 + dc + w]
    cost = cost + NEAR_LARGE_COST * near
    cost[grid == LARGE] = np.inf
    return cost


def dijkstra(cost: np.ndarray, goals: list[tuple[int, int]]) -> np.ndarray:
    """Static cost-to-go to the nearest goal (the admissible A* heuristic), compiled."""
    from policies.features.belief import cost_to_go  # numba (~60 MiB): imported where it is used
    return cost_to_go(cost, np.asarray(goals, dtype=np.int64).reshape(-1, 2), len(goals))


class Reservations:
    """Cells taken by already planned rovers, per round (+-1), and cells parked for good."""

    def __init__(self) -> None:
        self.at: set[tuple[int, int, int]] = set()
        self.parked: dict[tuple[int, int], int] = {}  # cell -> first round it is parked
        self.last_use: dict[tuple[int, int], int] = {}

    def add_path(self, cells: list[tuple[int, int]]) -> None:
        for t, c in enumerate(cells):
            for dt in (-1, 0, 1):
                self.at.add((c[0], c[1], t + dt))
            self.last_use[c] = max(self.last_use.get(c, -1), t + 1)
        self.parked[cells[-1]] = len(cells) - 1

    def free(self, cell: tuple[int, int], t: int) -> bool:
        if (cell[0], cell[1], t) in self.at:
            return False
        p = self.parked.get(cell)
        return p is None or t < p - 1

    def can_park(self, cell: tuple[int, int], t: int) -> bool:
        return cell not in self.parked and t > self.last_use.get(cell, -2)


def neighbours(cost: np.ndarray) -> list[list[tuple[tuple[int, int], float]]]:
    """Per cell id r*W+c: the (cell, step cost) it can move to, waiting included."""
    h, w = cost.shape
    cl = cost.tolist()
    inf = float("inf")
    out = []
    for r in range(h):
        for c in range(w):
            nb = [((r + dr, c + dc), cl[r + dr][c + dc]) for dr, dc, _ in _DIRS
                  if 0 <= r + dr < h and 0 <= c + dc < w and cl[r + dr][c + dc] < inf]
            nb.append(((r, c), WAIT_COST))
            out.append(nb)
    return out


def space_time_astar(nbrs, width: int, start: tuple[int, int], t0: int, goals: set[tuple[int, int]],
                     heur: np.ndarray, res: Reservations, park: bool,
                     max_states: int) -> list[tuple[int, int]] | None:
    """Cells for rounds t0.. until a goal is reached, avoiding reservations (A* over (cell, round)).

    Raises PlannerBudgetError past max_states: the space-time graph of a large world outgrows any
    memory long before a search exhausts it."""
    hl = heur.tolist()
    h0 = hl[start[0]][start[1]]
    if h0 == float("inf"):
        return None
    horizon = t0 + int(h0) + HORIZON_SLACK
    counter = itertools.count()
    heap = [(h0, 0.0, 0, start, t0)]
    parent: dict[tuple[tuple[int, int], int], tuple[tuple[int, int], int] | None] = {(start, t0): None}
    best_g = {(start, t0): 0.0}
    free, push, pop = res.free, heapq.heappush, heapq.heappop
    while heap:
        _, g, _, cell, t = pop(heap)
        if g > best_g[(cell, t)]:
            continue
        if cell in goals and (not park or res.can_park(cell, t)):
            path = []
            node: tuple[tuple[int, int], int] | None = (cell, t)
            while node is not None:
                path.append(node[0])
                node = parent[node]
            return path[::-1]
        if t >= horizon:
            continue
        t1 = t + 1
        for nxt, step in nbrs[cell[0] * width + cell[1]]:
            if not free(nxt, t1):
                continue
            key = (nxt, t1)
            ng = g + step
            if ng < best_g.get(key, np.inf):
                if len(best_g) >= max_states:
                    raise PlannerBudgetError(
                        f"astar: a space-time search from {start} went past {max_states:,} states "
                        f"(~{max_states * STATE_BYTES / 2**20:.0f} MiB, its memory budget); it does not scale to this "
                        "world: use --policy pibt")
                best_g[key] = ng
                parent[key] = (cell, t)
                push(heap, (ng + hl[nxt[0]][nxt[1]], ng, next(counter), nxt, t1))
    return None


class MultiAgentAStar:
    name = "astar"
    needs_full_map = True

    def __init__(self, memory_budget: int = MEMORY_BUDGET):
        self.max_states = memory_budget // STATE_BYTES

    def reset(self, cfg: WorldConfig, world_map: Map | None, seed: int) -> None:
        if world_map is None:
            raise ValueError("multi-agent A* needs the full map")
        self.cfg, self.map = cfg, world_map
        lay = {name: sl for name, sl, _ in centralized_layout(cfg)}
        self._turn = lay["turn"]
        t = time.perf_counter()
        self.cells = self.plan()
        if self.cells is None:  # no order gave a conflict-free plan: every rover waits, the episode fails
            self.cells = {i: [tuple(int(x) for x in world_map.starts[i])] for i in range(cfg.n_rovers)}
            self.planned = False
        else:
            self.planned = True
        # the round a rover stands on its mine first is its collect (both legs meet there)
        self.collect_round = [self.cells[i].index(tuple(int(x) for x in world_map.mines[i]))
                              if self.planned else -1 for i in range(cfg.n_rovers)]
        self.plan_ms = (time.perf_counter() - t) * 1e3
        self.round = np.zeros(cfg.n_rovers, dtype=np.int64)

    def _plan_order(self, order, cost, h_mine, h_zone, zone) -> dict[int, list] | None:
        res = Reservations()
        nbrs, width = self._nbrs, self.map.shape[1]
        plans = {}
        for i in order:
            start, mine = tuple(int(x) for x in self.map.starts[i]), tuple(int(x) for x in self.map.mines[i])
            leg1 = space_time_astar(nbrs, width, start, 0, {mine}, h_mine[i], res, park=False, max_states=self.max_states)
            if leg1 is None:
                return None
            t_collect = len(leg1)  # one round standing on the mine to collect
            if not res.free(mine, t_collect):
                return None
            leg2 = space_time_astar(nbrs, width, mine, t_collect, zone, h_zone, res, park=True,
                                    max_states=self.max_states)
            if leg2 is None:
                return None
            cells = leg1 + leg2  # leg2 starts on the mine: that round is the collect
            res.add_path(cells)
            plans[i] = cells
        return plans

    def episode_stats(self) -> dict[str, float]:
        return {"planned": self.planned, "plan_ms": self.plan_ms}

    def plan(self) -> dict[int, list] | None:
        """Conflict-free cells per rover, or None when none of the MAX_ORDERS priority orders gives one."""
        m, n = self.map, self.cfg.n_rovers
        cost = step_costs(m.grid)
        zone = {tuple(int(x) for x in p) for p in np.argwhere(m.zone_mask() & (m.grid != LARGE))}
        h_mine = [dijkstra(cost, [tuple(int(x) for x in m.mines[i])]) for i in range(n)]
        h_zone = dijkstra(cost, sorted(zone))
        self._nbrs = neighbours(cost)
        # priority orders: the rover with the longest static route first, then the others in turn
        first = sorted(range(n), key=lambda i: -(h_mine[i][tuple(m.starts[i])] + h_zone[tuple(m.mines[i])]))
        others = (o for o in itertools.permutations(range(n)) if o != tuple(first))  # lazily: n! orders exist
        orders = [tuple(first)] + list(itertools.islice(others, MAX_ORDERS - 1))
        for order in orders:
            plans = self._plan_order(order, cost, h_mine, h_zone, zone)
            if plans is not None:  # the first conflict-free order: the plan must exist fast (<= 5 ms)
                return self._align(plans)
        return None

    def _align(self, plans: dict[int, list]) -> dict[int, list]:
        """Delay early rovers at their mine so arrivals coincide, where the delay keeps the plan conflict-free."""
        arrive = {i: len(c) - 1 for i, c in plans.items()}
        latest = max(arrive.values())
        for i in sorted(plans, key=lambda k: arrive[k]):
            delay = latest - arrive[i]
            if delay <= 0:
                continue
            cells = plans[i]
            mine = tuple(int(x) for x in self.map.mines[i])
            k = cells.index(mine)
            candidate = cells[: k + 1] + [mine] * delay + cells[k + 1:]
            others = Reservations()
            for j, cj in plans.items():
                if j != i:
                    others.add_path(cj)
            if all(others.free(c, t) for t, c in enumerate(candidate)) and others.can_park(candidate[-1], len(candidate) - 1):
                plans[i] = candidate
        return plans

    def act(self, obs: np.ndarray) -> int:
        if not self.planned:
            return int(Action.WAIT)
        i = int(np.argmax(obs[self._turn]))
        k = int(self.round[i])
        self.round[i] += 1
        cells = self.cells[i]
        if k + 1 < len(cells):
            here, nxt = cells[k], cells[k + 1]
            if here == nxt:
                return int(Action.COLLECT if k == self.collect_round[i] else Action.WAIT)
            dr, dc = nxt[0] - here[0], nxt[1] - here[1]
            return int(next(a for r, c, a in _DIRS if (r, c) == (dr, dc)))
        if all(self.round[j] >= len(self.cells[j]) - 1 for j in range(self.cfg.n_rovers)):
            return int(Action.MIX)
        return int(Action.WAIT)
