"""LaCAM: complete multi-agent path finding for simultaneous moves, with PIBT as its successor generator.

PIBT alone (policies.planners.pibt) is incomplete on MAPF with fixed goals: in a dead end a higher-priority
rover and a lower one that must pass each other livelock, and on the POGEMA benchmark's random maps
its success falls from 0.99 at 8 agents to 0.49 at 64 (docs/pogema.md). LaCAM (Okumura, AAAI 2023) makes
it complete by searching over *configurations* (every agent's cell at once):

  * a high-level node is a configuration reached by the search, with PIBT priorities and a lazily
    grown tree of low-level constraints ("agent i goes to cell v next", added one agent at a time
    in priority order);
  * expanding a node pops its next constraint set, and PIBT completes it into a successor
    configuration (agents under a constraint are pre-assigned; the rest plan as usual), with
    LaCAM2's swap rule: two agents that must pass each other in a corridor back off together to
    the nearest branch (without it 64 agents on POGEMA's generated 20x20 maps at density 0.3 took
    > 10 s, with it ~30 ms);
  * depth-first over an OPEN stack; a configuration met again is pushed again rather than
    duplicated, so every node's constraint tree is eventually enumerated — no reachable
    configuration is missed, and an exhausted search proves that there is no solution.

Moves are POGEMA's (collision_system="soft"): all agents step at once, nobody may enter a cell
another ends the step in, nobody swaps with a neighbour; following into a cell being left is fine.
The search is bounded: a byte estimate of the nodes held against `LacamParams.max_bytes` (over
it: LacamBudgetError, before memory runs out) and a limit on the process's CPU time (LacamBudgetError too).
"""
from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from policies.planners.pibt import Pibt


@dataclass(frozen=True)
class LacamParams:
    max_bytes: int = 1 << 29  # estimated bytes of search state (nodes, constraints) before LacamBudgetError
    time_limit_s: float = 30.0  # search CPU seconds (this process's: fair on a shared machine) before LacamBudgetError
    seed: int = 0  # the PIBT tie-breaks and the order constraints are tried in


NODE_BYTES_PER_AGENT = 120  # a node's configuration tuple, priorities and order (measured order of magnitude)
NODE_BYTES = 600  # a node's fixed overhead (object, deque, dict slot)
CONSTRAINT_BYTES = 120  # one low-level constraint (a small tuple)


class LacamBudgetError(RuntimeError):
    """The search ran over its memory estimate or its time limit; the message names which and by how much."""


def uniform_costs(obstacles: np.ndarray) -> np.ndarray:
    """POGEMA's cost map: every step costs 1, obstacles are impassable."""
    return np.where(np.asarray(obstacles, dtype=bool), np.inf, 1.0)


class ConstrainedPibt:
    """PIBT (the classic rule, for simultaneous moves) where some agents' next cells are fixed first.

    It reuses pibt.Pibt's neighbour table and cost-to-go fields, but not its `plan`: that one is made
    for the cycling world (a rover whose push fails waits for the cell rather than trying its next
    one) and has no way to pre-assign agents. Here an agent tries its cells best first, pushing
    whoever stands there, and moves on to the next cell when the push fails; swaps are ruled out
    for everyone, since a fixed agent may be entering the cell of an agent that plans after it.
    """

    def __init__(self, obstacles: np.ndarray, targets: np.ndarray, rng: np.random.Generator):
        obstacles = np.asarray(obstacles, dtype=bool)
        base = Pibt(uniform_costs(obstacles), np.zeros_like(obstacles), targets)
        self.w, self.nbrs, self.rng = base.w, base.nbrs, rng
        self.goals = tuple(int(r) * base.w + int(c) for r, c in targets)
        self.dist = [base.mine_field(a, g).tolist() for a, g in enumerate(self.goals)]

    def plan_fixed(self, cur: tuple[int, ...], order: list[int], fixed: dict[int, int]) -> list[int] | None:
        """Every agent's next cell with agent a going to fixed[a], the others planned in `order`;
        None where no such joint step exists."""
        occ = {c: a for a, c in enumerate(cur)}
        if len(set(fixed.values())) < len(fixed):  # two fixed agents on one cell
            return None
        if any(fixed.get(occ.get(v, -1)) == cur[a] for a, v in fixed.items() if v != cur[a]):
            return None  # two fixed agents swap
        self._cur, self._occ = cur, occ
        self._next: list[int | None] = [None] * len(cur)
        self._res: dict[int, int] = {}  # cell -> the agent that ends the step there
        for a, v in fixed.items():
            self._next[a], self._res[v] = v, a
        for a, v in fixed.items():
            b = occ.get(v)
            if b is not None and b != a and self._next[b] is None and not self._push(b, a):
                return None  # b cannot leave the cell a is fixed to enter
        for a in order:
            if self._next[a] is None:
                self._push(a, None)
        return self._next  # type: ignore[return-value]

    def _push(self, a: int, parent: int | None) -> bool:
        """Give a its best cell that is free next step, pushing its occupant on (who may not take
        a's cell); False, with a staying, where every cell fails: then a's pusher tries its next."""
        here, dist, res, occ, nxt = self._cur[a], self.dist[a], self._res, self._occ, self._next
        cells = [here, *self.nbrs[here]]
        keys = self.rng.random(len(cells))  # random tie-breaks among equally short cells
        order = [v for _, _, v in sorted(zip((dist[v] for v in cells), keys, cells))]
        partner = self._swap_partner(a, order[0])
        if partner is not None:  # step away from the best cell instead, and pull the partner after us
            order.reverse()
        for v in order:
            if v in res:
                continue
            b = occ.get(v)
            if b is not None and b != a and nxt[b] == here:  # b enters a's cell as a enters b's: a swap
                continue
            nxt[a], res[v] = v, a
            if b is None or b == a or nxt[b] is not None or self._push(b, a):
                if partner is not None and nxt[partner] is None and here not in res:
                    nxt[partner], res[here] = here, partner
                return True
            # b failed and stays on v (its claim replaced a's): a tries its next cell
        nxt[a], res[here] = here, a  # only a's pusher can hold a's cell: it moves on to another
        return False

    # ---- PIBT with swap (Okumura, IJCAI 2023): two agents that must pass each other in a corridor
    # back off together to the nearest branch instead of pushing each other back and forth
    def _swap_partner(self, a: int, best: int) -> int | None:
        """The agent a should swap with by backing off and pulling it along, if a swap is both needed and possible."""
        here, occ = self._cur[a], self._occ
        if best == here:
            return None
        b = occ.get(best)
        if b is not None and self._next[b] is None and self._swap_required(a, b, here, best) \
                and self._swap_possible(best, here):
            return b
        for u in self.nbrs[here]:  # clearing the way: a neighbour pushing towards a's best cell
            k = occ.get(u)
            if k is not None and u != best and self._swap_required(k, a, here, best) and self._swap_possible(best, here):
                return k
        return None

    def _corridor_step(self, behind: int, ahead: int) -> tuple[int, int | None]:
        """Ways on from `ahead` (coming from `behind`), not counting dead ends where an agent rests on its goal;
        and the last such way."""
        ways, last = 0, None
        for u in self.nbrs[ahead]:
            k = self._occ.get(u)
            if u == behind or (len(self.nbrs[u]) == 1 and k is not None and self.goals[k] == u):
                continue
            ways, last = ways + 1, u
        return ways, last

    def _swap_required(self, pusher: int, puller: int, v_pusher: int, v_puller: int) -> bool:
        """Pushing the puller along the corridor ahead reaches no branch before the pusher gets its way, and
        the two want to pass each other."""
        dp, dq = self.dist[pusher], self.dist[puller]
        while dp[v_puller] < dp[v_pusher]:
            ways, on = self._corridor_step(v_pusher, v_puller)
            if ways >= 2:
                return False  # a branch: pushing works
            if ways == 0:
                break
            v_pusher, v_puller = v_puller, on
        return dq[v_pusher] < dq[v_puller] and (dp[v_pusher] == 0 or dp[v_puller] < dp[v_pusher])

    def _swap_possible(self, v_pusher: int, v_puller: int) -> bool:
        """Backing off from v_puller (away from v_pusher) reaches a branch where the two can pass."""
        origin = v_pusher
        while v_puller != origin:
            ways, on = self._corridor_step(v_pusher, v_puller)
            if ways >= 2:
                return True
            if ways == 0:
                return False
            v_pusher, v_puller = v_puller, on
        return False

@dataclass(frozen=True)
class _Constraint:
    parent: "_Constraint | None"
    agent: int
    cell: int
    depth: int  # how many agents it fixes


@dataclass(eq=False)
class _Node:
    config: tuple[int, ...]
    parent: "_Node | None"
    priority: list[float]
    order: list[int]  # agents by falling priority: the order constraints are added in
    tree: deque

    @staticmethod
    def make(config: tuple[int, ...], parent: "_Node | None", priority: list[float]) -> "_Node":
        order = sorted(range(len(config)), key=lambda k: -priority[k])
        root = _Constraint(None, -1, -1, 0)
        return _Node(config, parent, priority, order, deque([root]))


@dataclass(frozen=True)
class LacamResult:
    configs: list[tuple[int, ...]] | None  # flat cells of every agent per step, start to goal; None: no solution
    nodes: int  # high-level nodes made
    seconds: float  # CPU seconds of the search


class Lacam:
    """A LaCAM search over one POGEMA-like instance (obstacles, starts, targets as (row, col))."""

    def __init__(self, obstacles: np.ndarray, starts: np.ndarray, targets: np.ndarray,
                 params: LacamParams = LacamParams()):
        self.params = params
        self.rng = np.random.default_rng(params.seed)
        self.pibt = ConstrainedPibt(obstacles, targets, self.rng)
        w = self.pibt.w
        self.starts = tuple(int(r) * w + int(c) for r, c in starts)
        self.goals = self.pibt.goals
        self.n = len(self.starts)

    def solve(self) -> LacamResult:
        """Configurations from the starts to the goals; LacamBudgetError past the memory or time budget."""
        t0 = time.process_time()
        n, goals, nbrs, rng = self.n, self.goals, self.pibt.nbrs, self.rng
        start = _Node.make(self.starts, None, self._priorities(self.starts, self._tie_breaks()))
        explored = {start.config: start}
        open_ = [start]
        constraints = 0
        while open_:
            self._check_budget(len(explored), constraints, t0)
            node = open_[-1]
            if node.config == goals:
                return LacamResult(self._path(node), len(explored), time.process_time() - t0)
            if not node.tree:
                open_.pop()
                continue
            c = node.tree.popleft()
            if c.depth < n:
                i = node.order[c.depth]
                here = node.config[i]
                cells = [here, *nbrs[here]]
                rng.shuffle(cells)
                node.tree.extend(_Constraint(c, i, v, c.depth + 1) for v in cells)
                constraints += len(cells)
            nxt = self.pibt.plan_fixed(node.config, node.order, self._fixed(c))
            if nxt is None:
                continue
            config = tuple(nxt)
            known = explored.get(config)
            if known is not None:
                open_.append(known)
                continue
            child = _Node.make(config, node, self._priorities(config, node.priority))
            explored[config] = child
            open_.append(child)
        return LacamResult(None, len(explored), time.process_time() - t0)

    def _tie_breaks(self) -> list[float]:
        """Priorities in [0, 1): the agent farther from its goal first (LaCAM's start), ties at random."""
        d = [self.pibt.dist[a][s] for a, s in enumerate(self.starts)]
        top = max(max(d), 1.0)
        return [0.9 * x / top + 1e-3 * r for x, r in zip(d, self.rng.random(self.n))]

    def _priorities(self, config: tuple[int, ...], before: list[float]) -> list[float]:
        """PIBT's rule: an agent off its goal gains 1 per step; on it, it drops back to its tie-break."""
        return [p % 1.0 if c == g else p + 1.0 for p, c, g in zip(before, config, self.goals)]

    @staticmethod
    def _fixed(c: _Constraint) -> dict[int, int]:
        fixed = {}
        while c.parent is not None:
            fixed[c.agent] = c.cell
            c = c.parent
        return fixed

    @staticmethod
    def _path(node: _Node) -> list[tuple[int, ...]]:
        out = []
        while node is not None:
            out.append(node.config)
            node = node.parent
        return out[::-1]

    def _check_budget(self, nodes: int, constraints: int, t0: float) -> None:
        held = nodes * (NODE_BYTES + NODE_BYTES_PER_AGENT * self.n) + constraints * CONSTRAINT_BYTES
        if held > self.params.max_bytes:
            raise LacamBudgetError(f"LaCAM would hold about {held / 2**20:.0f} MiB ({nodes} nodes, {constraints} "
                                   f"constraints) for {self.n} agents, over max_bytes={self.params.max_bytes / 2**20:.0f}"
                                   " MiB: raise it or give up on this instance")
        spent = time.process_time() - t0
        if spent > self.params.time_limit_s:
            raise LacamBudgetError(f"LaCAM searched {spent:.1f} CPU s ({nodes} nodes) for {self.n} agents without a "
                                   f"solution, over time_limit_s={self.params.time_limit_s}")
