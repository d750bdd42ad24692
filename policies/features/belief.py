"""The belief observation: what the fleet has seen so far, turned into route hints.

A step beyond the paper (SPEC §4): the paper's Eq. 12 observation cannot tell a
rover that a wall of large obstacles five cells away blocks its way. The coordinator
already receives every rover's vision, so it accumulates them into a belief map
(unknown cells counted free) and, for the rover whose turn it is, plans a cheapest
route to its current target on that map. The policy gets, beside Eq. 12:

* Eq. 12's positions, carrying flags and turn; of the visions only the acting rover's
  own (the others are folded into the belief map, which the hints summarise),
* per move (up, down, left, right): can it be taken; is it on a cheapest route; how much
  worse than the best it is; how often this rover stood on that cell in this task phase;
* the cost-to-go from here, visits of the current cell, the last action (one-hot),
  flags: carrying, on own mine, in the zone, every material in the zone.

Everything is computed from the observation stream alone, batched over environments,
so training (batch engine) and the fleet's coordinator build identical inputs.
"""
from __future__ import annotations

import numba
import numpy as np

from worldsim.config import WorldConfig
from worldsim.observation import VISION_CHANNELS, centralized_layout, vision_side

from policies.features.ego import VISIT_SCALE, LastActions  # visit count k enters as min(k * VISIT_SCALE, 2), in both observations

UNKNOWN = -1  # belief of a cell no rover has seen; planned through as free
STEP_COST_FREE = 1.0
STEP_COST_SMALL = 1.5  # a small obstacle vs a detour (swept on the validation maps, docs/results.md)
STEP_COST_NEAR_LARGE = 0.5  # added for a cell next to a known large obstacle: the safety margin


def feature_layout(cfg: WorldConfig) -> list[tuple[str, int]]:
    """(name, size) of the belief observation's slots, after the Eq. 12 vector."""
    s = vision_side(cfg)
    lay = centralized_layout(cfg)
    state = lay[-1][1].stop - lay[cfg.n_rovers][1].start
    return [("eq12_state", state),  # Eq. 12 without the visions: positions, blender, mines, carrying, turn
            ("ego_vision", len(VISION_CHANNELS) * s * s),
            ("move_passable", 4), ("move_optimal", 4), ("move_regret", 4), ("move_visits", 4),
            ("cost_to_go", 1), ("visits_here", 1), ("last_action", 7),
            ("flags", 4)]  # carrying, on own mine, in zone, all materials in zone


def belief_size(cfg: WorldConfig) -> int:
    return sum(n for _, n in feature_layout(cfg))


@numba.njit(cache=True)
def _sift_down(heap_d: np.ndarray, heap_c: np.ndarray, size: int) -> None:
    """Restore the min-heap property from the root after a pop."""
    i = 0
    while True:
        l, m = 2 * i + 1, i
        if l < size and heap_d[l] < heap_d[m]:
            m = l
        if l + 1 < size and heap_d[l + 1] < heap_d[m]:
            m = l + 1
        if m == i:
            return
        heap_d[i], heap_d[m] = heap_d[m], heap_d[i]
        heap_c[i], heap_c[m] = heap_c[m], heap_c[i]
        i = m


@numba.njit(cache=True)
def cost_to_go(cost: np.ndarray, goals: np.ndarray, n_goals: int) -> np.ndarray:
    """Dijkstra from the goal cells; moving onto cell c costs cost[c] (inf: impassable)."""
    h, w = cost.shape
    dist = np.full((h, w), np.inf)
    heap_d = np.empty(h * w * 4 + n_goals, dtype=np.float64)
    heap_c = np.empty(h * w * 4 + n_goals, dtype=np.int64)
    size = 0
    for g in range(n_goals):
        r, c = goals[g, 0], goals[g, 1]
        if cost[r, c] < np.inf and dist[r, c] > 0.0:
            dist[r, c] = 0.0
            heap_d[size] = 0.0
            heap_c[size] = r * w + c
            size += 1
    # all goals start at 0: already a valid heap
    dr = (-1, 1, 0, 0)
    dc = (0, 0, -1, 1)
    while size > 0:
        d, cell = heap_d[0], heap_c[0]
        size -= 1
        heap_d[0], heap_c[0] = heap_d[size], heap_c[size]
        _sift_down(heap_d, heap_c, size)
        r, c = cell // w, cell % w
        if d > dist[r, c]:
            continue
        nd = d + cost[r, c]  # a neighbour reaches this cell by entering it
        for k in range(4):
            rr, cc = r + dr[k], c + dc[k]
            if 0 <= rr < h and 0 <= cc < w and cost[rr, cc] < np.inf and nd < dist[rr, cc]:
                dist[rr, cc] = nd
                j = size
                heap_d[j], heap_c[j] = nd, rr * w + cc
                size += 1
                while j > 0:
                    p = (j - 1) // 2
                    if heap_d[p] <= heap_d[j]:
                        break
                    heap_d[p], heap_d[j] = heap_d[j], heap_d[p]
                    heap_c[p], heap_c[j] = heap_c[j], heap_c[p]
                    j = p
    return dist


@numba.njit(cache=True)
def fold_row(o: np.ndarray, b: int, belief: np.ndarray, visits: np.ndarray, phase: np.ndarray, n: int, s: int,
             zone_radius: int, pos: np.ndarray, mines: np.ndarray, carrying: np.ndarray, in_zone: np.ndarray) -> tuple:
    """Decode one Eq. 12 row into pos/mines/carrying/in_zone, fold every rover's window into
    env b's belief, restart visit counts of a rover whose task phase changed and count one
    visit of the acting rover. Returns (acting rover, blender row, blender col, all in zone)."""
    _, h, w = belief.shape
    r0 = s // 2
    vis_len = 5 * s * s
    base = n * vis_len
    sh, sw = max(h - 1, 1), max(w - 1, 1)
    for j in range(n):
        pos[j, 0] = int(np.rint(o[base + 2 * j] * sh))
        pos[j, 1] = int(np.rint(o[base + 2 * j + 1] * sw))
        mines[j, 0] = int(np.rint(o[base + 2 * n + 2 + 2 * j] * sh))
        mines[j, 1] = int(np.rint(o[base + 2 * n + 2 + 2 * j + 1] * sw))
        carrying[j] = o[base + 4 * n + 2 + j] > 0.5
    br = int(np.rint(o[base + 2 * n] * sh))
    bc = int(np.rint(o[base + 2 * n + 1] * sw))
    i = 0
    for j in range(n):
        if o[base + 5 * n + 2 + j] > 0.5:
            i = j
    all_in = True
    for j in range(n):
        in_zone[j] = abs(pos[j, 0] - br) <= zone_radius and abs(pos[j, 1] - bc) <= zone_radius
        all_in = all_in and carrying[j] and in_zone[j]
        for a in range(s):
            for c in range(s):
                if o[j * vis_len + 4 * s * s + a * s + c] < 0.5:  # on the map
                    belief[b, pos[j, 0] + a - r0, pos[j, 1] + c - r0] = np.int8(np.rint(o[j * vis_len + a * s + c] * 2.0))
        ph = np.int8(1 if carrying[j] else 0) + np.int8(1 if (carrying[j] and in_zone[j]) else 0)
        if ph != phase[b, j]:
            visits[b, j] = 0
            phase[b, j] = ph
    visits[b, i, pos[i, 0], pos[i, 1]] += 1
    return i, br, bc, all_in


@numba.njit(cache=True)
def _copy_eq12(o: np.ndarray, i: int, n: int, vis_len: int, out_row: np.ndarray) -> int:
    """Eq. 12's state slots, then the acting rover's vision (the other visions live in the belief);
    returns where the hints start."""
    base = n * vis_len
    ns = o.shape[0] - base
    for k in range(ns):
        out_row[k] = o[base + k]
    for k in range(vis_len):
        out_row[ns + k] = o[i * vis_len + k]
    return ns + vis_len


@numba.njit(cache=True)
def _goals(carrying: bool, br: int, bc: int, mine: np.ndarray, zone_radius: int, h: int, w: int,
           goals: np.ndarray) -> int:
    """The acting rover's target cells into `goals`: its mine, or the mixing zone once it carries;
    returns how many."""
    if not carrying:
        goals[0, 0], goals[0, 1] = mine[0], mine[1]
        return 1
    ng = 0
    for r in range(max(br - zone_radius, 0), min(br + zone_radius + 1, h)):
        for c in range(max(bc - zone_radius, 0), min(bc + zone_radius + 1, w)):
            goals[ng, 0], goals[ng, 1] = r, c
            ng += 1
    return ng


@numba.njit(cache=True)
def _move_hints(cost: np.ndarray, dist: np.ndarray, visits: np.ndarray, pr: int, pc: int, k0: int,
                out_row: np.ndarray) -> None:
    """Per move from (pr, pc), the slots move_passable, move_optimal, move_regret, move_visits;
    `visits` is the acting rover's (H, W) counts."""
    h, w = cost.shape
    dr = (-1, 1, 0, 0)
    dc = (0, 0, -1, 1)
    best = np.inf
    q = np.full(4, np.inf)
    for m in range(4):
        rr, cc = pr + dr[m], pc + dc[m]
        if 0 <= rr < h and 0 <= cc < w and cost[rr, cc] < np.inf:
            out_row[k0 + m] = 1.0
            q[m] = cost[rr, cc] + dist[rr, cc]
            best = min(best, q[m])
            out_row[k0 + 12 + m] = min(visits[rr, cc] * VISIT_SCALE, 2.0)
        else:
            out_row[k0 + m] = 0.0
            out_row[k0 + 12 + m] = 0.0
    for m in range(4):
        if q[m] < np.inf:
            out_row[k0 + 4 + m] = 1.0 if q[m] == best else 0.0
            out_row[k0 + 8 + m] = -min((q[m] - best) / 4.0, 1.0)
        else:
            out_row[k0 + 4 + m] = 0.0
            out_row[k0 + 8 + m] = -1.0


@numba.njit(cache=True)
def _features(obs: np.ndarray, env_ids: np.ndarray, belief: np.ndarray, visits: np.ndarray, phase: np.ndarray, last_action: np.ndarray,
              n: int, s: int, zone_radius: int, out: np.ndarray) -> None:
    """Fold visions into the beliefs, update visits, and write the belief observation (one pass per env)."""
    _, h, w = belief.shape
    vis_len = 5 * s * s
    pos = np.empty((n, 2), dtype=np.int64)
    mines = np.empty((n, 2), dtype=np.int64)
    carrying = np.empty(n, dtype=np.bool_)
    in_zone = np.empty(n, dtype=np.bool_)
    goals = np.empty((h * w, 2), dtype=np.int64)
    cost = np.empty((h, w))
    for row in range(obs.shape[0]):
        o = obs[row]
        b = env_ids[row]
        i, br, bc, all_in = fold_row(o, b, belief, visits, phase, n, s, zone_radius, pos, mines, carrying, in_zone)
        pr, pc = pos[i, 0], pos[i, 1]
        k0 = _copy_eq12(o, i, n, vis_len, out[row])
        # step costs on the belief map, other rovers blocking (here, not in a function of its own,
        # which measured 1-2% slower per call)
        for r in range(h):
            for c in range(w):
                v = belief[b, r, c]
                if v == 2:
                    cost[r, c] = np.inf
                    continue
                cost[r, c] = STEP_COST_SMALL if v == 1 else STEP_COST_FREE
                for ar in range(max(r - 1, 0), min(r + 2, h)):
                    for ac in range(max(c - 1, 0), min(c + 2, w)):
                        if belief[b, ar, ac] == 2:
                            cost[r, c] = (STEP_COST_SMALL if v == 1 else STEP_COST_FREE) + STEP_COST_NEAR_LARGE
        for j in range(n):
            if j != i:
                cost[pos[j, 0], pos[j, 1]] = np.inf
        ng = _goals(carrying[i], br, bc, mines[i], zone_radius, h, w, goals)
        if cost[pr, pc] == np.inf:
            cost[pr, pc] = STEP_COST_FREE
        dist = cost_to_go(cost, goals, ng)
        _move_hints(cost, dist, visits[b, i], pr, pc, k0, out[row])
        here = dist[pr, pc]
        out[row, k0 + 16] = min(here / (h + w), 2.0) if here < np.inf else 2.0
        out[row, k0 + 17] = min(visits[b, i, pr, pc] * VISIT_SCALE, 2.0)
        for a in range(7):
            out[row, k0 + 18 + a] = 1.0 if last_action[b, i] == a else 0.0
        out[row, k0 + 25] = 1.0 if carrying[i] else 0.0
        out[row, k0 + 26] = 1.0 if (pr == mines[i, 0] and pc == mines[i, 1]) else 0.0
        out[row, k0 + 27] = 1.0 if in_zone[i] else 0.0
        out[row, k0 + 28] = 1.0 if all_in else 0.0


class BeliefTracker(LastActions):
    """Belief maps, visit counts and last actions for B environments, fed observations only."""

    def __init__(self, cfg: WorldConfig, n_envs: int):
        self.cfg, self.n_envs = cfg, n_envs
        self.n, self.s, self.h, self.w = cfg.n_rovers, vision_side(cfg), cfg.height, cfg.width
        names = [name for name, _, _ in centralized_layout(cfg)]
        assert names[self.n:] == ["rover_pos", "blender_pos", "mine_pos", "carrying", "turn"], "layout changed: update _features"
        self._turn = centralized_layout(cfg)[-1][1]
        self.obs_size = belief_size(cfg)
        self.belief = np.full((n_envs, self.h, self.w), UNKNOWN, dtype=np.int8)
        self.visits = np.zeros((n_envs, self.n, self.h, self.w), dtype=np.int16)
        self.phase = np.zeros((n_envs, self.n), dtype=np.int8)
        self.last_action = np.full((n_envs, self.n), -1, dtype=np.int64)

    def reset(self, env_ids: np.ndarray | None = None) -> None:
        ids = slice(None) if env_ids is None else env_ids
        self.belief[ids] = UNKNOWN
        self.visits[ids] = 0
        self.phase[ids] = 0
        self.last_action[ids] = -1

    def features(self, obs: np.ndarray, env_ids: np.ndarray | None = None) -> np.ndarray:
        """(len(obs), obs_size) float32: the slots of `feature_layout`.

        Row k of `obs` belongs to env env_ids[k] (default: all envs in order); each call
        folds these observations into those envs' beliefs and counts one visit.
        """
        if env_ids is None:
            env_ids = np.arange(obs.shape[0])
        out = np.empty((obs.shape[0], self.obs_size), dtype=np.float32)
        _features(np.ascontiguousarray(obs, dtype=np.float32), np.asarray(env_ids, dtype=np.int64), self.belief, self.visits, self.phase, self.last_action,
                  self.n, self.s, self.cfg.zone_radius, out)
        return out
