"""PIBT for the cycling world: many rovers, one move each per round, no deadlock at a corridor.

Priority Inheritance with Backtracking (Okumura et al., 2022) plans one joint step for
all rovers at a time: rovers in priority order take their best free neighbour; a rover
whose best cell is occupied *pushes* the occupant (who inherits its priority and must
move, recursively), and backtracks to its next cell if the push fails. Memory is
O(N·H·W) (one cost-to-go field per goal), time per round O(N) neighbour look-ups plus
one Dijkstra — 64 rovers on 128×128 is about 9 MiB and a millisecond.

The cycling world moves one rover per decision (order 0, 1, …, N-1), so a joint step is
only executable if every rover entering a cell that is occupied at the round's start
enters it *after* its occupant has left. This adaptation keeps exactly those steps:
  * follow (hard push): a may take b's cell only if b moves earlier in the round;
  * soft push: if b moves later, a waits this round and b is still asked to leave, so a
    enters next round (a softly pushed rover may wait too, and pass the request on).
A plan made at the acting rover's turn is therefore replayed crash-free over the next N
decisions; a rover whose planned cell is taken anyway (a safe stop in the fleet) waits.

Goals: before collecting, the own mine; after, the nearest *free* cell of the mixing
zone (a field remade every round), so arrivals head for the room that is left and a
rover pushed inside the zone passes the push on towards it. Priorities grow each round
a rover pursues its goal; one that gets no closer for STALL_ROUNDS yields (a fresh,
low priority), which breaks the stand-offs plain PIBT cannot leave in dead ends.
docs/planner.md explains each rule and what it was measured against.
"""
from __future__ import annotations

import time

import numpy as np

from worldsim.config import WorldConfig
from worldsim.engine import Action, step_action
from worldsim.maps import FREE, Map
from worldsim.observation import CH_OFF_MAP, CH_TERRAIN, TERRAIN_SCALE, VISION_CHANNELS, centralized_layout

from policies.planners.astar import step_costs
from policies.base import MEMORY_BUDGET, PlannerBudgetError

STALL_ROUNDS = 4  # rounds a rover may get no closer to its goal before it yields its priority
STAY_PENALTY = 1.5  # staying costs more than a step along an equally short route, less than a step back
LEAVE_ZONE = 100.0  # a rover pushed in the zone leaves it only when no zone cell is left to it


def planner_bytes(cfg: WorldConfig) -> int:
    """What the planner holds for a world: N mine fields and two zone fields (float64), the neighbour table."""
    cells = cfg.height * cfg.width
    return (cfg.n_rovers + 2) * cells * 8 + cells * 5 * 8


class Pibt:
    """The planner over one grid: cost-to-go fields per goal, and `plan` for one joint round.

    The cost map may be raised cell by cell (`raise_costs`: a belief learning of obstacles); a
    mine field is then remade only when the rover it serves stands where the change can matter:
    raising cell x changes the field only at cells whose cost-to-go is at least x's.
    """

    def __init__(self, cost: np.ndarray, zone: np.ndarray, mines: np.ndarray):
        h, w = cost.shape
        self.shape, self.w = (h, w), w
        self.cost = cost.astype(np.float64).ravel()
        self.zone_all = zone.ravel().copy()
        flat = np.isfinite(self.cost)
        self.nbrs: list[tuple[int, ...]] = [()] * (h * w)
        for k in range(h * w):
            self._link(k, flat)
        self.mine_cells = [(int(r), int(c)) for r, c in mines]
        self._mine_fields: list[np.ndarray | None] = [None] * len(self.mine_cells)
        self._stale_from = [np.inf] * len(self.mine_cells)
        self.field_builds = 0

    @property
    def zone(self) -> np.ndarray:
        return self.zone_all & np.isfinite(self.cost)

    def _link(self, k: int, passable: np.ndarray) -> None:
        h, w = self.shape
        r, c = divmod(k, w)
        self.nbrs[k] = tuple(v for v, ok in ((k - w, r > 0), (k + w, r < h - 1), (k - 1, c > 0), (k + 1, c < w - 1))
                             if ok and passable[v])

    def raise_costs(self, cost: np.ndarray) -> None:
        """Take a new cost map that is nowhere lower than the old one (unknown cells were costed as free)."""
        new = cost.astype(np.float64).ravel()
        changed = np.flatnonzero(new != self.cost)
        if not changed.size:
            return
        blocked = changed[~np.isfinite(new[changed])]
        self.cost = new
        if blocked.size:
            passable = np.isfinite(new)
            for k in {int(v) for b in blocked for v in (b, b - 1, b + 1, b - self.w, b + self.w) if 0 <= v < new.size}:
                self._link(k, passable)
        for a, f in enumerate(self._mine_fields):
            if f is not None:
                self._stale_from[a] = min(self._stale_from[a], float(f[changed].min()))

    def mine_field(self, a: int, here: int) -> np.ndarray:
        """Rover a's cost-to-go to its mine, remade if a raised cost can matter around `here`."""
        f = self._mine_fields[a]
        if f is not None and self._stale_from[a] < np.inf:
            near = max(f[v] for v in self.nbrs[here] + (here,))
            if near >= self._stale_from[a]:
                f = None
        if f is None:
            f = self._mine_fields[a] = self._field([self.mine_cells[a]])
            self._stale_from[a] = np.inf
        return f

    def zone_fields(self, cur: list[int]) -> tuple[np.ndarray, np.ndarray]:
        """(to the nearest free zone cell, the same for a rover already in the zone: leaving costs LEAVE_ZONE).

        Remade every round: arrivals head for the room that is left, and a rover pushed inside the zone
        passes the push on towards it, so the zone fills from wherever it is empty, not from its entrance."""
        zone = self.zone
        free = zone.copy()
        free[cur] = False
        cells = [divmod(int(k), self.w) for k in np.flatnonzero(free)]
        if not cells:  # every zone cell taken (all rovers in): nowhere left to head for
            to_free = np.zeros_like(self.cost)
        else:
            to_free = self._field(cells)
        return to_free, to_free + LEAVE_ZONE * ~zone

    def _field(self, goals: list[tuple[int, int]]) -> np.ndarray:
        from policies.features.belief import cost_to_go  # numba (~60 MiB): only where a field is built
        self.field_builds += 1
        cost = self.cost.reshape(self.shape)
        return cost_to_go(cost, np.asarray(goals, dtype=np.int64).reshape(-1, 2), len(goals)).ravel()

    # ---- one round ------------------------------------------------------------------
    def plan(self, cur: list[int], fields: list[np.ndarray], resting: list[bool], priority: list[float],
             first: int | None, inward: list[bool] | None = None) -> list[int]:
        """Next cell (flat id) of every rover, executable in turn order first, first+1, … (mod N);
        first=None: for simultaneous moves (POGEMA's), where any rover may follow any other.

        inward: rovers heading into the zone. One of them never pushes a resting rover out of the
        zone (a swap of who is inside gains nothing): the push can only pass on inside it."""
        n = len(cur)
        self._cur, self._fields, self._resting = cur, fields, resting
        self._inward = inward or [False] * n
        self._ord = [0] * n if first is None else [(a - first) % n for a in range(n)]
        self._simultaneous = first is None
        self._occ = {c: a for a, c in enumerate(cur)}
        self._res: dict[int, int] = {}  # cell -> rover that ends the round there (-1: held empty)
        self._next: list[int | None] = [None] * n
        self._trail: list[tuple[int, int, int | None]] = []  # undo log: (0, rover, _) or (1, cell, old holder)
        for a in sorted(range(n), key=lambda k: -priority[k]):
            if self._next[a] is None:
                self._pibt(a, None)
        return self._next  # type: ignore[return-value]

    def _candidates(self, a: int, parent: int | None) -> list[int]:
        """a's cells, best first; a pushed rover breaks ties by stepping out of its pusher's way
        (the cell farther from the pusher's goal), so a corridor's alcove is taken, not its dead end."""
        here, f, cost = self._cur[a], self._fields[a], self.cost
        if self._resting[a] and parent is None:  # arrived: stays unless pushed
            return [here]
        g = self._fields[parent] if parent is not None else None
        nbrs = self.nbrs[here]
        if parent is not None and self._resting[a] and self._inward[parent]:
            nbrs = tuple(v for v in nbrs if self.zone_all[v])
        keyed = [(f[v] + cost[v], -g[v] if g is not None else 0.0, v) for v in nbrs]
        keyed.append((f[here] + STAY_PENALTY, 0.0, here))
        keyed.sort()
        return [v for _, _, v in keyed]

    def _take(self, a: int, v: int) -> None:
        self._trail.append((0, a, None))
        self._trail.append((1, v, self._res.get(v)))
        self._next[a], self._res[v] = v, a

    def _hold(self, v: int) -> None:
        self._trail.append((1, v, self._res.get(v)))
        self._res[v] = -1

    def _undo(self, mark: int) -> None:
        while len(self._trail) > mark:
            kind, k, old = self._trail.pop()
            if kind == 0:
                self._next[k] = None
            elif old is None:
                del self._res[k]
            else:
                self._res[k] = old

    def _pibt(self, a: int, parent: int | None, hard: bool = False) -> bool:
        """Secure a's next cell. Pushed hard (the parent takes a's cell) a must leave, or fails and
        everything planned for the push is undone; pushed softly (the parent waits for a's cell) a
        may also wait. A rover that waits asks the rover on its best cell to leave (a soft push)."""
        here, res, occ = self._cur[a], self._res, self._occ
        for v in self._candidates(a, parent):
            if v in res or (parent is not None and v == self._cur[parent]):
                continue
            b = occ.get(v)
            if b is None or b == a:
                self._take(a, v)
                return True
            if self._next[b] is not None:  # b already planned to leave v
                if self._before(b, a):
                    self._take(a, v)
                    return True
                continue
            if self._before(b, a):  # b moves first: push it and follow
                mark = len(self._trail)
                self._take(a, v)
                if self._pibt(b, a, hard=True):
                    return True
                self._undo(mark)
            if not hard:  # wait for v rather than wander: b is asked to leave it
                self._take(a, here)
                self._soft_push(a, b)
                return True
        self._take(a, here)  # nowhere to go: a soft-pushed rover waits, a hard-pushed one fails
        return not hard

    def _before(self, b: int, a: int) -> bool:
        return self._simultaneous or self._ord[b] < self._ord[a]

    def _soft_push(self, a: int, b: int) -> None:
        """a waits this round; b is asked to leave its cell (held empty for it), and may wait too."""
        self._hold(self._cur[b])
        self._pibt(b, a)


class PibtPolicy:
    """PIBT on the full map: the scalable multi-agent planner (the paper's MA-A* role)."""

    name = "pibt"
    needs_full_map = True

    def __init__(self, memory_budget: int = MEMORY_BUDGET):
        self.memory_budget = memory_budget

    def check_world(self, cfg: WorldConfig) -> None:
        need = planner_bytes(cfg)
        if need > self.memory_budget:
            raise PlannerBudgetError(f"{self.name} would hold {need / 2**20:.0f} MiB for {cfg.n_rovers} rovers on "
                                     f"{cfg.height}x{cfg.width}, over its budget of {self.memory_budget / 2**20:.0f} MiB")

    def _setup(self, cfg: WorldConfig) -> dict[str, slice]:
        """What both resets need of the world: it fits, its width, where the observation holds
        the positions, carrying flags and turn; the observation's layout, returned."""
        self.check_world(cfg)
        self.cfg, self.w = cfg, cfg.width
        lay = {name: sl for name, sl, _ in centralized_layout(cfg)}
        self._slots = (lay["rover_pos"], lay["carrying"], lay["turn"])
        self._scale = np.array([max(cfg.height - 1, 1), max(cfg.width - 1, 1)])
        return lay

    def reset(self, cfg: WorldConfig, world_map: Map | None, seed: int) -> None:
        if world_map is None:
            raise ValueError(f"{self.name} needs the full map")
        self._setup(cfg)
        self.mines = [int(r) * cfg.width + int(c) for r, c in world_map.mines]
        self.planner = Pibt(step_costs(world_map.grid), world_map.zone_mask(), world_map.mines)
        self._start_episode(seed)

    def _start_episode(self, seed: int) -> None:
        n = self.cfg.n_rovers
        self._rng = np.random.default_rng(seed)
        self.priority = (self._rng.random(n) * 1e-3).tolist()  # integer part: rounds pursued; fraction: tie-break
        self._best = [np.inf] * n  # closest to its current goal so far (cost-to-go)
        self._stall = [0] * n  # rounds since it last got closer
        self._goal = [False] * n  # the goal it pursues (blend: carrying or not)
        self.yields = 0
        self._plan: list[int] | None = None
        self._used = [True] * self.cfg.n_rovers
        self.rounds = 0
        self._round_s: list[float] = []  # wall time of each round's plan (fields included)

    def episode_stats(self) -> dict[str, float]:
        """Plan time per decision round (the planner's bounded work), for the evaluator's rows."""
        t = np.asarray(self._round_s) * 1e3
        if not t.size:
            return {"plan_rounds": 0, "yields": self.yields, "round_ms_p50": 0.0, "round_ms_p99": 0.0, "round_ms_max": 0.0}
        return {"plan_rounds": len(t), "yields": self.yields, "round_ms_p50": float(np.median(t)),
                "round_ms_p99": float(np.percentile(t, 99)), "round_ms_max": float(t.max())}

    def joint_step(self, cur: list[int], first: int | None = None) -> list[int]:
        """One round's next cells for rovers at `cur` (reach task: carrying plays no part), e.g. to drive
        another simulator; first=None plans for simultaneous moves (POGEMA's rules)."""
        self._replan(cur, [False] * len(cur), [False] * len(cur), first)
        return list(self._plan)

    def _observe(self, obs: np.ndarray) -> tuple[list[int], list[bool], int]:
        """Flat cells of every rover, carrying flags, the acting rover (Eq. 12's state slots only)."""
        pos_sl, carry_sl, turn_sl = self._slots
        rc = np.rint(obs[pos_sl].reshape(-1, 2) * self._scale).astype(np.int64)
        return (rc[:, 0] * self.w + rc[:, 1]).tolist(), (obs[carry_sl] > 0.5).tolist(), int(np.argmax(obs[turn_sl]))

    def act(self, obs: np.ndarray) -> int:
        cur, carrying, i = self._observe(obs)
        zone = self.planner.zone_all  # (a rover stands on a passable cell)
        in_zone = [bool(zone[c]) for c in cur]
        if self.cfg.task == "blend":
            if all(carrying) and all(in_zone):
                return int(Action.MIX)
            if not carrying[i] and cur[i] == self.mines[i]:
                return int(Action.COLLECT)
        if self._used[i] or self._plan is None:
            t = time.perf_counter()
            self._see(obs, cur)
            self._replan(cur, carrying, in_zone, i)
            self._round_s.append(time.perf_counter() - t)
        self._used[i] = True
        nxt = self._plan[i]
        if nxt == cur[i] or nxt in cur:
            return int(Action.WAIT)
        return int(step_action(cur[i], nxt, self.w))

    def _see(self, obs: np.ndarray, cur: list[int]) -> None:
        """The full-map planner knows the map already."""

    def _replan(self, cur: list[int], carrying: list[bool], in_zone: list[bool], first: int) -> None:
        p, n = self.planner, len(cur)
        if self.cfg.task == "reach":  # a rover on its target rests there, and comes back when pushed off
            resting = [c == m for c, m in zip(cur, self.mines)]
            fields = [p.mine_field(a, cur[a]) for a in range(n)]
        else:
            resting = [c and z for c, z in zip(carrying, in_zone)]
            to_free, rest_field = p.zone_fields(cur)
            fields = [(rest_field if resting[a] else to_free) if carrying[a] else p.mine_field(a, cur[a])
                      for a in range(n)]
        for a in range(n):
            d = float(fields[a][cur[a]])
            if resting[a] or carrying[a] != self._goal[a]:  # at its goal, or a new one: back to its tie-break
                self.priority[a] %= 1.0
                self._best[a], self._stall[a], self._goal[a] = d, 0, carrying[a]
            elif d < self._best[a]:
                self._best[a], self._stall[a] = d, 0
                self.priority[a] += 1.0
            elif self._stall[a] + 1 >= STALL_ROUNDS:  # no closer for a while: yield, with a fresh tie-break
                self.priority[a] = float(self._rng.random()) * 1e-3
                self._stall[a] = 0
                self.yields += 1
            else:
                self._stall[a] += 1
                self.priority[a] += 1.0
        # a rover about to collect stands still first: nobody may push it off its mine
        prio = [1e9 if self.cfg.task == "blend" and not carrying[a] and cur[a] == self.mines[a] else self.priority[a]
                for a in range(n)]
        inward = [carrying[a] and not resting[a] for a in range(n)] if self.cfg.task == "blend" else None
        self._plan = p.plan(cur, fields, resting, prio, first, inward)
        self._used = [False] * n
        self.rounds += 1


class BeliefPibtPolicy(PibtPolicy):
    """The same planner on what the fleet has seen: no full map (Eq. 12's information).

    The coordinator receives every rover's vision; they are folded into a belief map at each
    round's plan (cells nobody has seen are costed as free), and the cost map the planner
    holds only ever rises as obstacles come into view. Mines and blender are in Eq. 12.
    """

    name = "belief-pibt"
    needs_full_map = False

    def reset(self, cfg: WorldConfig, world_map: Map | None, seed: int) -> None:
        from policies.features.belief import UNKNOWN
        lay = self._setup(cfg)
        self._mine_sl, self._blender_sl = lay["mine_pos"], lay["blender_pos"]
        self._r = cfg.vision_radius
        self._s = 2 * self._r + 1
        self._belief = np.full((cfg.height + 2 * self._r, cfg.width + 2 * self._r), UNKNOWN, dtype=np.int8)
        self.planner = None
        self._start_episode(seed)

    def _see(self, obs: np.ndarray, cur: list[int]) -> None:
        from policies.features.belief import UNKNOWN
        n, s, r = self.cfg.n_rovers, self._s, self._r
        v = obs[: n * len(VISION_CHANNELS) * s * s].reshape(n, len(VISION_CHANNELS), s, s)
        terrain = np.rint(v[:, CH_TERRAIN] / TERRAIN_SCALE).astype(np.int8)
        on_map = v[:, CH_OFF_MAP] < 0.5
        b = self._belief
        before = b.copy() if self.planner is not None else None
        for j, cell in enumerate(cur):
            row, col = divmod(cell, self.w)
            win = b[row: row + s, col: col + s]
            np.copyto(win, terrain[j], where=on_map[j])
        seen = b[r: r + self.cfg.height, r: r + self.cfg.width]
        if self.planner is None:
            mines = np.rint(obs[self._mine_sl].reshape(-1, 2) * self._scale).astype(np.int64)
            blender = np.rint(obs[self._blender_sl] * self._scale).astype(np.int64)
            zone = Map(np.zeros((self.cfg.height, self.cfg.width), dtype=np.int8), mines, mines, blender,
                       self.cfg.zone_radius).zone_mask()
            self.mines = [int(rr) * self.w + int(cc) for rr, cc in mines]
            self.planner = Pibt(step_costs(np.where(seen == UNKNOWN, FREE, seen)), zone, mines)
        elif not np.array_equal(before, b):
            self.planner.raise_costs(step_costs(np.where(seen == UNKNOWN, FREE, seen)))

    def act(self, obs: np.ndarray) -> int:
        if self.planner is None:
            self._see(obs, self._observe(obs)[0])
        return super().act(obs)


class OrderedPibt(Pibt):
    """PIBT whose candidate cells come in an order given per rover (a learned policy's action values)
    instead of a cost-to-go field: it only resolves conflicts — who goes first, who is pushed,
    who waits — and never chooses a route. `prefer[a][v]`: rover a's preference for cell v."""

    def plan_ordered(self, cur: list[int], prefer: list[dict[int, float]], resting: list[bool],
                     priority: list[float], first: int, inward: list[bool]) -> list[int]:
        self._prefer = prefer
        return self.plan(cur, [np.zeros(0)] * len(cur), resting, priority, first, inward)

    def _candidates(self, a: int, parent: int | None) -> list[int]:
        here = self._cur[a]
        if self._resting[a] and parent is None:
            return [here]
        nbrs = self.nbrs[here]
        if parent is not None and self._resting[a] and (self._inward[parent] or self._resting[parent]):
            nbrs = tuple(v for v in nbrs if self.zone_all[v])  # a push passed on among resting rovers stays inside
        pref = self._prefer[a]
        return sorted(nbrs + (here,), key=lambda v: -pref.get(v, -np.inf))
