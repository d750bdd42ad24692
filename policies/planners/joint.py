"""The exact joint planner of two rovers: the task's own return, maximised over routes and timing.

On `paper` (20x20, 2 rovers) the joint state — both cells, both carrying flags, whose turn —
has 2·4·400² = 1.28 M values, few enough to solve exactly per map. Every successful episode
earns the same 1100 (Table 4: 2 collects, 2 zone entries, one mix), so the best return is
1100 minus the least total cost of the decisions on the way, and that is a shortest path in
the joint state graph: a free move costs 0.5, a small obstacle 3, a wait (or an invalid
action) 2, a blocked move 8, a crash 10, COLLECT and MIX nothing. One backward Dijkstra from
the states where the acting rover can MIX gives the cost-to-go of every joint state — which
is who goes first, when to wait, and both rovers arriving together, all at once.

It sees the full map, so it is a privileged teacher (the student's label, never its input)
and a reference row beside `astar` and `belief-greedy`. Two prices may be added beside
Table 4, both in `JointCosts`: a price per move (`move_extra`: a move that only saves a
wait — the early rover fidgeting in the zone — buys a longer path) and one per entry of a
cell beside a large obstacle (`near_extra`, the APF's safety concern). Costs are integer
ticks (8 per reward unit), so Dial's bucket queue solves a map in one pass.
"""
from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from worldsim.batch import BatchWorld, MapPool
from worldsim.config import WorldConfig
from worldsim.engine import Action, near_large_field
from worldsim.maps import LARGE, SMALL, Map
from worldsim.observation import centralized_layout

from policies.planners.teacher import LOSS

TICKS = 8  # cost ticks per reward unit: Table 4's costs are multiples of 1/2, the extras of 1/8
UNREACHABLE = np.iinfo(np.uint16).max
_DR = np.array([-1, 1, 0, 0], dtype=np.int64)  # UP, DOWN, LEFT, RIGHT: the engine's action order
_DC = np.array([0, 0, -1, 1], dtype=np.int64)


@dataclass(frozen=True)
class JointCosts:
    """Ticks (1/8 of a reward unit) per event: Table 4's costs, and the two prices beside it."""

    free: int = 4  # -0.5
    small: int = 24  # -3
    wait: int = 16  # -2 (an invalid COLLECT / MIX costs the same)
    blocked: int = 64  # -8
    crash: int = 80  # -10
    move_extra: int = 0  # per move, on top of Table 4
    near_extra: int = 0  # per entry of a cell beside a large obstacle
    late: int = 0  # per decision of a rover not yet arrived (carrying, in the zone): progress before waiting

    def entry(self, grid: np.ndarray) -> np.ndarray:
        """(H, W) int64 ticks of moving onto each cell; -1 where a move cannot go (a large obstacle)."""
        cost = np.where(grid == SMALL, self.small, self.free) + self.move_extra
        cost = cost + self.near_extra * near_large_field(grid)
        return np.where(grid == LARGE, -1, cost).astype(np.int64)


# the prices the learned planner's teacher adds (tuned on the selection suite, seeds 2000-2059: the path of
# belief-greedy's length, near-large below the paper's RL, Table 4's return still above astar's and belief-greedy's;
# `late` makes a rover go before it waits, which a student that cannot see when the other arrives must learn:
# without it the teacher's waits fall anywhere on the way, and a student waits for ever)
PRICED = JointCosts(move_extra=16, near_extra=4, late=4)


@numba.njit(cache=True)
def _solve(entry: np.ndarray, zone: np.ndarray, mine0: int, mine1: int, wait: int, late: int) -> np.ndarray:
    """Cost-to-go (ticks) of every joint state s = ((turn*4 + carry0 + 2*carry1) * P + p0) * P + p1 by
    Dial's algorithm, backward from the states whose acting rover can MIX. A predecessor of a state whose
    turn is t' is a state whose turn is the other rover j's, which then moved (from a neighbour, paying
    the entry of its new cell), waited (`wait`) or collected (free, on its mine); each of them pays `late`
    more where j had not yet arrived (carrying, in the zone)."""
    h, w = entry.shape
    p = h * w
    n = 8 * p * p
    dist = np.full(n, 0xFFFF, dtype=np.uint16)
    max_d = 0xFFFE
    head = np.full(max_d + 1, -1, dtype=np.int32)
    cap = n * 6 + 16  # a state is pushed at most once per in-edge (wait, 4 moves, collect)
    nxt = np.empty(cap, dtype=np.int32)  # int32: half the bucket queue's memory (a 20x20 map's: 61 MB)
    item = np.empty(cap, dtype=np.int32)
    used = 0
    for t in range(2):
        for a in range(p):
            if entry.flat[a] < 0 or not zone.flat[a]:
                continue
            for b in range(p):
                if b != a and entry.flat[b] >= 0 and zone.flat[b]:
                    s = ((t * 4 + 3) * p + a) * p + b
                    dist[s] = 0
                    item[used] = s
                    nxt[used] = head[0]
                    head[0] = used
                    used += 1
    mines = (mine0, mine1)
    d = 0
    while d <= max_d:
        k = head[d]
        if k < 0:
            d += 1
            continue
        head[d] = nxt[k]
        s = item[k]
        if dist[s] != d:
            continue
        p1 = s % p
        p0 = (s // p) % p
        c = (s // (p * p)) % 4
        tn = s // (4 * p * p)
        j = 1 - tn  # the rover that acted to reach s
        base = (j * 4 + c) * p * p
        for kind in range(6):
            here = p0 if j == 0 else p1
            if kind == 0:  # j waited (or tried an invalid action: the same cost)
                prev, cost = base + p0 * p + p1, wait + (0 if (c >> j) & 1 and zone.flat[here] else late)
            elif kind == 5:
                if not (c >> j) & 1 or here != mines[j]:
                    continue
                prev, cost = ((j * 4 + (c & ~(1 << j))) * p + p0) * p + p1, late
            else:
                other = p1 if j == 0 else p0
                r, col = here // w + _DR[kind - 1], here % w + _DC[kind - 1]
                if r < 0 or r >= h or col < 0 or col >= w:
                    continue
                q = r * w + col
                if entry.flat[q] < 0 or q == other:
                    continue
                prev = base + (q * p + p1 if j == 0 else p0 * p + q)
                cost = entry.flat[here] + (0 if (c >> j) & 1 and zone.flat[q] else late)
            nd = d + cost
            if nd < dist[prev] and nd <= max_d:
                dist[prev] = nd
                item[used] = prev
                nxt[used] = head[nd]
                head[nd] = used
                used += 1
    return dist


@numba.njit(cache=True)
def _q_values(dist: np.ndarray, entry: np.ndarray, zone: np.ndarray, mines: np.ndarray, turn: np.ndarray,
              carry: np.ndarray, cells: np.ndarray, costs: np.ndarray, stays: np.ndarray) -> np.ndarray:
    """(B, 7) ticks of each action for B joint states (turn (B,), carry (B, 2), cells (B, 2) flat):
    the action's cost plus the cost-to-go of where it leads; `costs` = (wait, blocked, crash, late).
    `stays` (B, 7) is set where the action leaves the joint state as it was (but for the turn)."""
    h, w = entry.shape
    p = h * w
    wait, blocked, crash, late = costs[0], costs[1], costs[2], costs[3]
    out = np.empty((len(turn), 7), dtype=np.float64)
    stays[:] = True
    for e in range(len(turn)):
        i = turn[e]
        o = 1 - i
        c = carry[e, 0] + 2 * carry[e, 1]
        pos = cells[e].copy()
        flip = ((o * 4 + c) * p + pos[0]) * p + pos[1]
        lag = 0 if carry[e, i] and zone.flat[pos[i]] else late
        stay = float(dist[flip]) + lag
        for a in range(4):
            r, col = pos[i] // w + _DR[a], pos[i] % w + _DC[a]
            if r < 0 or r >= h or col < 0 or col >= w or entry[r, col] < 0:
                out[e, a] = blocked + stay
                continue
            q = r * w + col
            if q == pos[o]:
                out[e, a] = crash + stay
                continue
            moved = pos.copy()
            moved[i] = q
            out[e, a] = entry[r, col] + lag + float(dist[((o * 4 + c) * p + moved[0]) * p + moved[1]])
            stays[e, a] = False
        out[e, 4] = wait + stay
        if not carry[e, i] and pos[i] == mines[i]:
            c2 = c | (1 << i)
            out[e, 5] = lag + float(dist[((o * 4 + c2) * p + pos[0]) * p + pos[1]])
            stays[e, 5] = False
        else:
            out[e, 5] = wait + stay
        if c == 3 and zone.flat[pos[0]] and zone.flat[pos[1]]:
            out[e, 6] = 0.0
            stays[e, 6] = False
        else:
            out[e, 6] = wait + stay
    return out


class JointSolution:
    """One map's cost-to-go over every joint state, and the action values it implies."""

    def __init__(self, world_map: Map, costs: JointCosts = JointCosts()):
        if world_map.n_rovers != 2:
            raise ValueError(f"the exact joint planner solves 2 rovers; this map has {world_map.n_rovers}")
        self.costs, self.shape = costs, world_map.shape
        self.entry = costs.entry(world_map.grid)
        self.zone = world_map.zone_mask() & (world_map.grid != LARGE)
        w = world_map.shape[1]
        self.mines = np.array([r * w + c for r, c in world_map.mines.tolist()], dtype=np.int64)
        self.dist = _solve(self.entry, self.zone, int(self.mines[0]), int(self.mines[1]), costs.wait, costs.late)
        self._costs = np.array([costs.wait, costs.blocked, costs.crash, costs.late], dtype=np.int64)

    def q_values(self, turn: np.ndarray, carrying: np.ndarray, positions: np.ndarray) -> np.ndarray:
        """(B, 7) ticks to the end of the episode after each action, for B states (positions (B, 2, 2))."""
        return self.q_and_stays(turn, carrying, positions)[0]

    def q_and_stays(self, turn: np.ndarray, carrying: np.ndarray, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`q_values`, and (B, 7) bool: the actions that leave the joint state unchanged (a wait, a blocked
        move, a crash, an invalid COLLECT or MIX)."""
        cells = positions[..., 0] * self.shape[1] + positions[..., 1]
        stays = np.empty((len(cells), 7), dtype=np.bool_)
        q = _q_values(self.dist, self.entry, self.zone, self.mines, np.asarray(turn, np.int64),
                      np.asarray(carrying, np.int64), cells.astype(np.int64), self._costs, stays)
        return q, stays

    def cost_to_go(self, turn: int, carrying: np.ndarray, positions: np.ndarray) -> float:
        """Reward units from this state to the mix (inf where no mix can be reached)."""
        cells = positions[:, 0] * self.shape[1] + positions[:, 1]
        p = self.shape[0] * self.shape[1]
        v = self.dist[((turn * 4 + int(carrying[0]) + 2 * int(carrying[1])) * p + cells[0]) * p + cells[1]]
        return np.inf if v == UNREACHABLE else v / TICKS


class JointPlanner:
    """The exact joint optimum as a policy (full map): the acting rover's action of least cost-to-go,
    moves before WAIT, WAIT before COLLECT / MIX's invalid uses on a tie (np.argmin takes the first)."""

    name = "joint"
    needs_full_map = True

    def __init__(self, costs: JointCosts = JointCosts(), name: str = "joint"):
        self.costs, self.name = costs, name

    def check_world(self, cfg: WorldConfig) -> None:
        if cfg.n_rovers != 2:
            raise ValueError(f"--policy joint solves exactly 2 rovers (the paper preset); this world has {cfg.n_rovers}")

    def reset(self, cfg: WorldConfig, world_map: Map | None, seed: int) -> None:
        if world_map is None:
            raise ValueError("the joint planner needs the full map")
        self.check_world(cfg)
        self.solution = JointSolution(world_map, self.costs)
        lay = {name: sl for name, sl, _ in centralized_layout(cfg)}
        self._pos, self._carry, self._turn = lay["rover_pos"], lay["carrying"], lay["turn"]
        self._scale = np.array([max(cfg.height - 1, 1), max(cfg.width - 1, 1)], dtype=np.float64)

    def act(self, obs: np.ndarray) -> int:
        pos = np.rint(obs[self._pos].reshape(-1, 2) * self._scale).astype(np.int64)
        carrying = obs[self._carry] > 0.5
        turn = int(np.argmax(obs[self._turn]))
        q = self.solution.q_values(np.array([turn]), carrying[None], pos[None])[0]
        return int(np.argmin(q)) if q.min() < UNREACHABLE else int(Action.WAIT)  # no mix reachable: wait


class JointTeacher:
    """The exact joint optimum as `train-fleet`'s privileged teacher over a batch of 2-rover worlds: each
    state's label is every action's advantage, V(s) - Q(s, a) in reward units, clipped to [-LOSS, 0] as the
    rule teacher's are (`policies.planners.teacher`). A map's solution is computed the first time one of
    its episodes is labelled (0.1 s, 2.5 MB) and kept."""

    def __init__(self, pool: MapPool, costs: JointCosts = JointCosts()):
        if pool.cfg.n_rovers != 2:
            raise ValueError(f"the joint teacher labels 2-rover worlds; this pool has {pool.cfg.n_rovers}")
        self.pool, self.costs = pool, costs
        self._solutions: dict[int, JointSolution] = {}

    def solution(self, map_id: int) -> JointSolution:
        sol = self._solutions.get(map_id)
        if sol is None:
            sol = self._solutions[map_id] = JointSolution(self.pool.maps[map_id], self.costs)
        return sol

    def values(self, world: BatchWorld, stalled: np.ndarray | None = None) -> np.ndarray:
        """(B, 7) float32 advantages of each env's acting rover.

        `stalled` (B,) marks the envs whose joint state the driver has repeated (a whole round without a
        move). The teacher's values assume it acts well from the next decision on, so there a wait costs
        only one wait; but a driver that repeats a state is in a loop, and its wait costs the rest of the
        episode. Where the teacher's best action changes the state, the actions that do not are labelled
        the worst (-LOSS), as the driver's own continuation prices them."""
        q = np.empty((world.n_envs, 7), dtype=np.float64)
        stays = np.zeros((world.n_envs, 7), dtype=bool)
        for m in np.unique(world.map_ids):
            rows = np.flatnonzero(world.map_ids == m)
            q[rows], stays[rows] = self.solution(int(m)).q_and_stays(world.turn[rows], world.carrying[rows],
                                                                     world.positions[rows])
        adv = np.clip((q.min(axis=1, keepdims=True) - q) / TICKS, -LOSS, 0.0)
        if stalled is not None:
            best = np.argmax(adv, axis=1)
            loop = stalled & ~stays[np.arange(len(best)), best]
            adv[loop[:, None] & stays] = -LOSS
        return adv.astype(np.float32)

    def actions(self, world: BatchWorld, values: np.ndarray | None = None) -> np.ndarray:
        """The best action of every env (moves first on a tie, as the planner's)."""
        return np.argmax(self.values(world) if values is None else values, axis=1)
