"""Anytime refinement of a LaCAM plan: large-neighbourhood search that only ever keeps a cheaper plan.

LaCAM's first solution is complete but long: on the POGEMA benchmark's 64-agent random maps ours cost 36%
more than the published LaCAM, whose figures come from Okumura's anytime LaCAM* (LaCAM3, "Engineering
LaCAM*", 2024) and its iterative refinement. This module is that refinement, as in MAPF-LNS (Li et al.,
IJCAI 2021) and LaCAM3's refiner: within a CPU budget, take a small group of agents off the plan, replan them
one by one (in random order) by a space-time search around everyone else's fixed paths, and keep the new
paths only if the plan's sum of costs did not rise. The first solution is the starting point, so the result is
never worse than it, and every kept plan is collision-free under the same rules as the search's.

Rules (POGEMA's collision_system="soft", as policies.planners.lacam): all agents step at once to a neighbour
or stay, no two end a step on one cell, no two swap; following into a cell being left is allowed.

Cost is POGEMA's: an agent costs the step of its last arrival on its target (0 if it never leaves it), the
plan's sum of costs (SoC) is their sum. An agent's single-agent replan is exact for that cost given the others:
a layered breadth-first search over time, one NumPy pass per step over every cell (a 20x20 map is 400 cells),
so one agent of a 64-agent plan is replanned in a few milliseconds.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

MOVES = 4  # up, down, left, right; flat-cell offsets are (-W, +W, -1, +1)
SLACK = 64  # steps a replanned path may end after the plan's last arrival (a longer one is not looked for)


@dataclass(frozen=True)
class RefineParams:
    time_limit_s: float = 1.0  # CPU seconds of refinement (this process's: fair on a shared machine)
    max_group: int = 8  # agents replanned together at most; groups of 1 can only shorten, larger ones untangle
    seed: int = 0  # group choice and replanning order


@dataclass(frozen=True)
class RefineResult:
    configs: list[tuple[int, ...]]  # flat cells of every agent per step, start to goal
    soc_first: int  # the first solution's sum of costs
    soc: int  # the refined plan's (never above soc_first)
    iterations: int  # groups tried
    seconds: float  # CPU seconds spent


def arrival(path: np.ndarray, goal: int) -> int:
    """POGEMA's cost of one agent: the step of its last arrival on the goal (0 if it is never off it)."""
    off = np.flatnonzero(path != goal)
    return int(off[-1]) + 1 if off.size else 0


class Space:
    """The map's move table: for each cell and move, the cell one comes from (a padding cell where none)."""

    def __init__(self, obstacles: np.ndarray):
        obstacles = np.asarray(obstacles, dtype=bool)
        h, w = obstacles.shape
        self.w, self.cells = w, h * w
        self.offsets = np.array([-w, w, -1, 1])
        r, c = np.divmod(np.arange(h * w), w)
        ok_from = [r < h - 1, r > 0, c < w - 1, c > 0]  # entering v by move d comes from v - offset[d]
        passable = ~obstacles.ravel()
        self.src = np.full((MOVES, h * w), h * w)  # index h*w is the padding cell, never reachable
        for d in range(MOVES):
            u = np.arange(h * w) - self.offsets[d]
            good = ok_from[d] & passable
            good[good] &= passable[u[good]]
            self.src[d, good] = u[good]


class Plan:
    """Every agent's path padded to a common horizon, with per-step counts of who stands where and who moves how,
    so one agent can be taken out and replanned against the others in O(cells) per step."""

    def __init__(self, space: Space, configs: list[tuple[int, ...]], goals: tuple[int, ...]):
        self.space, self.goals = space, np.asarray(goals)
        t = len(configs)
        self.horizon = t + SLACK
        self.paths = np.empty((len(goals), self.horizon), dtype=np.int64)
        self.paths[:, :t] = np.asarray(configs).T
        self.paths[:, t:] = self.paths[:, t - 1:t]
        self.occ = np.zeros((self.horizon, space.cells + 1), dtype=np.int16)
        self.moves = np.zeros((self.horizon, MOVES, space.cells + 1), dtype=np.int16)
        for a in range(len(goals)):
            self._count(a, 1)
        self.costs = np.array([arrival(p, g) for p, g in zip(self.paths, goals)])

    def _count(self, a: int, sign: int) -> None:
        """Add (sign 1) or remove (-1) agent a's cells and moves; moves[t, d, v]: someone leaves v at t by move d."""
        p, steps = self.paths[a], np.arange(self.horizon)
        self.occ[steps, p] += sign  # one cell per step: no index repeats
        delta = p[1:] - p[:-1]
        for d, off in enumerate(self.space.offsets):
            at = np.flatnonzero(delta == off)
            self.moves[at, d, p[at]] += sign

    def take_out(self, a: int) -> np.ndarray:
        """Remove agent a from the counts; its path (a copy) to put back if the replan is not kept."""
        self._count(a, -1)
        return self.paths[a].copy()

    def put_in(self, a: int, path: np.ndarray | list[int]) -> None:
        """Agent a (taken out) on this path, padded on its last cell, back in the counts."""
        self.paths[a, :len(path)], self.paths[a, len(path):] = path, path[-1]
        self.costs[a] = arrival(self.paths[a], int(self.goals[a]))
        self._count(a, 1)

    def search(self, a: int) -> list[int] | None:
        """Agent a's (taken out) path of the earliest last arrival around the others' paths, staying on its goal after:
        a layered BFS over time, reach[t] the cells a can stand on at step t; the goal ends it at the first step it
        is reached after the last step anyone else stands on it. None if there is none within the horizon."""
        start, goal = int(self.paths[a, 0]), int(self.goals[a])
        src, cells = self.space.src, self.space.cells
        busy = np.flatnonzero(self.occ[:, goal])
        after = int(busy[-1]) + 1 if busy.size else 0
        reach = np.zeros(cells + 1, dtype=bool)
        reach[start] = True
        layers = [reach]
        for t in range(self.horizon - 1):
            if t >= after and reach[goal]:
                return self._back(layers, goal)
            nxt = reach.copy()
            for d in range(MOVES):  # enter v from src[d, v], unless whoever is on v goes there: a swap
                nxt[:cells] |= reach[src[d]] & (self.moves[t, d ^ 1, :cells] == 0)
            nxt &= self.occ[t + 1] == 0
            nxt[cells] = False
            if not nxt.any():
                return None
            reach = nxt
            layers.append(reach)
        return None

    def _back(self, layers: list[np.ndarray], goal: int) -> list[int]:
        """One path through the layers, from the goal back to the start: a wait where possible, else a legal step."""
        src, path, v = self.space.src, [goal], goal
        for t in range(len(layers) - 2, -1, -1):
            if not layers[t][v]:
                v = next(int(src[d, v]) for d in range(MOVES)
                         if layers[t][src[d, v]] and self.moves[t, d ^ 1, v] == 0)
            path.append(v)
        return path[::-1]

    def configs(self) -> list[tuple[int, ...]]:
        """The plan as configurations, cut at the last arrival."""
        end = max(int(self.costs.max()), 0) + 1
        return [tuple(int(x) for x in col) for col in self.paths[:, :end].T]


def refine(obstacles: np.ndarray, configs: list[tuple[int, ...]], goals: tuple[int, ...],
           dist: list[list[float]], params: RefineParams = RefineParams()) -> RefineResult:
    """A plan of a sum of costs no higher than configs' (a legal plan from the starts to the goals), the best found
    within params.time_limit_s; dist[a][v] is agent a's shortest distance from v to its goal."""
    t0 = time.process_time()
    rng = np.random.default_rng(params.seed)
    plan = Plan(Space(obstacles), configs, goals)
    bound = np.array([max(int(dist[a][s]), 0) for a, s in enumerate(configs[0])])
    first, iterations = int(plan.costs.sum()), 0
    while time.process_time() - t0 < params.time_limit_s and plan.costs.sum() > bound.sum():
        iterations += 1
        try_group(plan, choose_group(plan, bound, dist, rng, params.max_group), rng)
    return RefineResult(plan.configs(), first, int(plan.costs.sum()), iterations, time.process_time() - t0)


def try_group(plan: Plan, group: list[int], rng: np.random.Generator) -> bool:
    """Replan the group's agents one by one (random order) around the rest; keep them where the sum of their
    costs did not rise, else put the old paths back. True if kept."""
    before = int(plan.costs[group].sum())
    old = {a: plan.take_out(a) for a in group}
    done: list[int] = []
    for a in rng.permutation(group):
        path = plan.search(int(a))
        if path is None:
            break
        plan.put_in(int(a), path)
        done.append(int(a))
    if len(done) == len(group) and plan.costs[group].sum() <= before:
        return True
    for a in done:
        plan.take_out(a)
    for a, path in old.items():
        plan.put_in(a, path)
    return False


def choose_group(plan: Plan, bound: np.ndarray, dist: list[list[float]], rng: np.random.Generator,
                 max_group: int) -> list[int]:
    """MAPF-LNS's agent-based neighbourhood: a delayed agent (chance by its delay) and agents whose paths cross a
    shortest path of it, the others at random; 1 to max_group agents."""
    n = len(bound)
    size = int(rng.integers(1, min(max_group, n) + 1))
    delay = (plan.costs - bound).astype(float)
    a = int(rng.choice(n, p=delay / delay.sum()))
    cells = shortest_cells(plan.space, int(plan.paths[a, 0]), dist[a], rng)
    crossing = np.flatnonzero(np.isin(plan.paths, cells).any(axis=1))
    crossing = rng.permutation(crossing[crossing != a])[:size - 1]
    rest = rng.permutation(np.setdiff1d(np.arange(n), [a, *crossing]))[:size - 1 - len(crossing)]
    return [a, *map(int, crossing), *map(int, rest)]


def shortest_cells(space: Space, start: int, dist: list[float], rng: np.random.Generator) -> list[int]:
    """The cells of one shortest path from start to the goal of this distance field, ties broken at random."""
    path, v = [start], start
    while dist[v] > 0:
        steps = [int(u) for u in space.src[:, v] if u < space.cells and dist[u] == dist[v] - 1]
        v = steps[int(rng.integers(len(steps)))]
        path.append(v)
    return path
