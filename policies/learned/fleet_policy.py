"""rainbow-fleet behind the Policy interface: one network for 2 to 64 rovers, NumPy inference.

With up to `SHIELD_FROM - 1` rovers (`paper`, `paper3`) the network's greedy action decides alone.
With more, a collision shield runs beside it (as learned-policy + CS-PIBT work does for MAPF):
at the start of each round of N decisions the network scores every rover's moves in one
batched forward pass, and PIBT over the fleet's belief map (`planners.pibt.OrderedPibt`) takes
those scores as each rover's order of candidate cells — it only decides who goes first, who
is pushed and who waits, never a route. A cell another rover holds is scored by the network's
values with the other rovers left out of its crop: the network has learned that moving into a
rover is a crash and ranks it last, so PIBT would never push, and an arrival would wait for
ever at a zone walled by the rovers resting at its edge. The shield also applies the fleet's
blender synchronisation (`blender_guard`, the coordinator's rule for every policy: MIX once
every material is in the zone), which the network never learned on the largest maps, where no
training episode got that far, and a stall breaker: a cell's score drops with the rounds the rover
has stood on it (`VISIT_PENALTY`), so a rover its values hold between two cells tries the others.
`episode_stats` reports the share of decisions the shield changed.

`joint_step` plays simultaneous rounds (POGEMA's rules) with the same network and shield.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from worldsim.config import WorldConfig
from worldsim.engine import Action, World, step_action
from worldsim.knowledge import blender_guard
from worldsim.maps import Map
from worldsim.observation import centralized_layout

from policies.checkpoint import CheckpointError
from policies.features.ego import EGO_CHANNELS, FLEET_LAYOUTS, EgoTracker, OFF_MAP, ego_size
from policies.learned.rainbow_policy import RainbowPolicy
from policies.planners.pibt import STALL_ROUNDS, OrderedPibt

SHIELD_FROM = 4  # rovers from which the shield resolves conflicts
# the shield's stall breaker (hand-written, many rovers only): a cell's score drops by VISIT_PENALTY for each round
# the rover has stood on it in this task phase beyond FREE_VISITS, so a rover its values hold between two cells
# (or in a pocket) tries the others in time (tuned on the selection suite: large16 seeds 2000-2029)
VISIT_PENALTY = 0.25
FREE_VISITS = 2
_WAIT, _COLLECT, _MIX = int(Action.WAIT), int(Action.COLLECT), int(Action.MIX)
_FIX = "retrain it with `lunarfleet train-fleet` or use the shipped rainbow-fleet"


class FleetPolicy(RainbowPolicy):
    """A `fleet`-layout checkpoint; `shield=None`: on from SHIELD_FROM rovers, True/False to force it."""

    def __init__(self, path: Path | str, shield: bool | None = None):
        super().__init__(path, stall_limit=None)
        self.radius = int(self.meta["rainbow_config"].get("ego_radius", -1))
        if (self.observation not in FLEET_LAYOUTS
                or self.meta["obs_size"] != ego_size(max(self.radius, 0), self.observation)):
            raise CheckpointError(f"{self.path}: trained for input layout {self.observation!r} with crop radius "
                                  f"{self.radius} ({self.meta['obs_size']} inputs), not the fleet layout this "
                                  f"policy reads; {_FIX}")
        self.shield = shield
        self.name = f"rainbow-fleet:{self.path.name}"

    def check_world(self, cfg: WorldConfig) -> None:
        """The crop reads any map size and fleet; only the vision radius must be the trained one."""
        if cfg.vision_radius != self.world["vision_radius"]:
            raise CheckpointError(f"{self.path}: trained for vision_radius={self.world['vision_radius']} but the "
                                  f"world has vision_radius={cfg.vision_radius}; {_FIX}")

    def reset(self, cfg: WorldConfig, world_map: Map | None, seed: int) -> None:
        self.check_world(cfg)
        if self.tracker is None or self.tracker.cfg != cfg:
            self.tracker = EgoTracker(cfg, 1, radius=self.radius, layout=self.observation)
            lay = {name: sl for name, sl, _ in centralized_layout(cfg)}
            self._slots = lay["rover_pos"], lay["carrying"], lay["turn"], lay["mine_pos"], lay["blender_pos"]
            area = (2 * self.radius + 1) ** 2
            k = EGO_CHANNELS.index("rovers")
            self._rovers_ch = slice(k * area, (k + 1) * area)
        self.tracker.reset()
        self.cfg, self.shielded = cfg, (cfg.n_rovers >= SHIELD_FROM if self.shield is None else self.shield)
        self._scale = np.array([max(cfg.height - 1, 1), max(cfg.width - 1, 1)])  # Eq. 12's coordinates -> cells
        self._rng = np.random.default_rng(seed)
        self._planner: OrderedPibt | None = None
        self._zone_all: np.ndarray | None = None  # the zone's cells where no planner is made (`_zone`)
        self._given: tuple[np.ndarray, list[int], list[int]] | None = None  # `take_plan`'s, for the next round
        self._made: dict | None = None  # the plan the last `act` made (`round_plan`)
        self._plan: list[int] | None = None
        self._used = [True] * cfg.n_rovers
        self._q = np.zeros((cfg.n_rovers, 7), np.float32)
        self._prio = (self._rng.random(cfg.n_rovers) * 1e-3).tolist()
        self._best = [np.inf] * cfg.n_rovers
        self._stall = [0] * cfg.n_rovers
        self._goal = [False] * cfg.n_rovers
        self.decisions = self.changed = 0
        self._world = None if world_map is None else World(cfg, world_map)  # only joint_step draws visions

    def episode_stats(self) -> dict[str, float]:
        """The shield's share: decisions whose action differs from the network's greedy one."""
        if not self.shielded:
            return {}
        return {"shield_decisions": self.decisions, "shield_changed": self.changed,
                "shield_share": self.changed / max(self.decisions, 1)}

    def observe(self, obs: np.ndarray) -> None:
        """Another rover's turn (on board): shielded, the round's plan and priorities advance as in `act`,
        the plan taken from `take_plan` where one was given (no forward pass, no shield), else made here."""
        if self.shielded:
            self._step(obs.reshape(-1).astype(np.float32, copy=False))
        else:
            super().observe(obs)

    def starts_round(self, obs: np.ndarray) -> bool:
        """Whether deciding on `obs` makes a round plan (on board: the acting rover's, to be taken)."""
        if not self.shielded:
            return False
        if self._plan is None:
            return True
        o = obs.reshape(-1)
        pos_sl, _, turn_sl = self._slots[:3]
        i = int(np.argmax(o[turn_sl]))
        r, c = np.rint(o[pos_sl.start + 2 * i: pos_sl.start + 2 * i + 2] * self._scale).astype(np.int64).tolist()
        return self._used[i] or r * self.cfg.width + c != self._plan_from[i]

    def take_plan(self, plan: dict) -> None:
        """The round plan another rover's `act` made (`round_plan`), for the next decision that starts a
        round: its values, cells and the cells it planned from are taken as they are (a rover the planner
        saw elsewhere, on what had come in, plans its own turn itself); only the memory (belief, visits,
        priorities) is advanced here. ValueError if it does not fit the fleet."""
        q, n = np.asarray(plan["q"], dtype=np.float32), self.cfg.n_rovers
        if q.size != n * self.n_actions or len(plan["cells"]) != n or len(plan["from"]) != n:
            raise ValueError(f"a round plan of {len(plan['cells'])} cells from {len(plan['from'])} and {q.size} "
                             f"values does not fit {n} rovers")
        self._given = (q.reshape(n, self.n_actions), list(plan["cells"]), list(plan["from"]))

    def round_plan(self) -> dict | None:
        """The round plan the last `act` made, once, as `take_plan` takes it; None if it made none."""
        made, self._made = self._made, None
        return made

    def act(self, obs: np.ndarray) -> int:
        if not self.shielded:
            return super().act(obs)
        self._given = None  # its own turn: it plans itself
        a, made = self._step(obs.reshape(-1).astype(np.float32, copy=False))
        self._made = ({"cells": [int(c) for c in self._plan], "from": [int(c) for c in self._plan_from],
                       "q": self._q.ravel().tolist()} if made else None)
        return a

    def _starts_round(self, cur: list[int], i: int) -> bool:
        """A new round; or this rover is not where the round's plan started it: on board, a decision taken
        on what had come in (a stale one) planned from positions the shares since have corrected."""
        return self._used[i] or self._plan is None or cur[i] != self._plan_from[i]

    def _step(self, o: np.ndarray) -> tuple[int, bool]:
        """The acting rover's shielded action, and whether this decision made the round's plan."""
        cur, carrying, i = self._state(o)
        made = False
        if self._starts_round(cur, i):
            given, self._given = self._given, None
            if given is None:
                x = self.tracker.features_all(o)
                self._q = self.q_values(x)
                self._replan(o, x, cur, carrying, i)
                made = True
            else:
                self.tracker.fold_round(o)
                self._take_round(o, cur, carrying, *given)
        self._used[i] = True
        q = self._q[i]
        self.last_values = q
        a = self._shielded_action(q, cur, carrying, i)
        self.decisions += 1
        self.changed += a != int(np.argmax(q))
        self.tracker.record_actions(o[None], np.array([a]))
        return a, made

    def joint_step(self, cur: list[int]) -> list[int]:
        """One round of simultaneous moves (POGEMA's rules, the reach task) for rovers at flat cells `cur`:
        the network scores every rover from its crop, the shield resolves the conflicts. The map given
        at reset only draws each rover's own vision window, what POGEMA shows every agent."""
        if self._world is None or self.cfg.task != "reach":
            raise ValueError("joint_step plays the reach task on the map given at reset")
        w = self.cfg.width
        self._world.positions[:] = np.stack(np.divmod(np.asarray(cur), w), axis=1)
        o = self._world.observe().astype(np.float32)
        x = self.tracker.features_all(o)
        self._q = self.q_values(x)
        mines, blender = self._targets(o)
        resting = [c == int(r) * w + int(col) for c, (r, col) in zip(cur, mines)]
        self._q_free = self._rover_free_values(x, cur, resting)
        self._update_priorities(cur, [False] * len(cur), resting, mines, blender)
        self._held = set(cur)
        prefer = [self._preferences(a, c) for a, c in enumerate(cur)]
        nxt = self._shield(mines, blender).plan_ordered(cur, prefer, resting, list(self._prio), None,
                                                        [False] * len(cur))
        acts = np.array([int(step_action(c, v, w)) for c, v in zip(cur, nxt)])
        self.tracker.last_action[0, :] = acts
        self.decisions += len(cur)
        self.changed += int(np.sum(acts != np.argmax(self._q, axis=1)))
        return list(nxt)

    def _shielded_action(self, q: np.ndarray, cur: list[int], carrying: list[bool], i: int) -> int:
        """The plan's step (staying: the best of the network's WAIT / COLLECT / MIX) under the fleet's blender
        synchronisation: the coordinator's rule for every policy, MIX once every material is in the zone."""
        nxt, w = self._plan[i], self.cfg.width
        stay = nxt == cur[i] or nxt in cur
        a = _WAIT + int(np.argmax(q[_WAIT:])) if stay else int(step_action(cur[i], nxt, w))
        if a != _MIX and not all(carrying):  # nothing the guard would change
            return a
        return blender_guard(a, i, [divmod(c, w) for c in cur], carrying, self._blender, self.cfg.zone_radius)[0]

    def _state(self, o: np.ndarray) -> tuple[list[int], list[bool], int]:
        pos_sl, carry_sl, turn_sl = self._slots[:3]
        rc = np.rint(o[pos_sl].reshape(-1, 2) * self._scale).astype(np.int64)
        return (rc[:, 0] * self.cfg.width + rc[:, 1]).tolist(), (o[carry_sl] > 0.5).tolist(), int(np.argmax(o[turn_sl]))

    def _targets(self, o: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        mines = np.rint(o[self._slots[3]].reshape(-1, 2) * self._scale).astype(np.int64)
        return mines, np.rint(o[self._slots[4]] * self._scale).astype(np.int64)

    def _known_costs(self) -> np.ndarray:
        """1 per cell, inf where the fleet has seen a large obstacle (unseen cells count as free)."""
        p, h, w = self.tracker.pad, self.cfg.height, self.cfg.width
        seen = self.tracker.belief[0, p:p + h, p:p + w]
        return np.where((seen == 2) | (seen == OFF_MAP), np.inf, 1.0)

    def _replan(self, o: np.ndarray, x: np.ndarray, cur: list[int], carrying: list[bool], first: int) -> None:
        """One round's plan: the network's scores order each rover's cells, PIBT resolves the conflicts."""
        n, w = self.cfg.n_rovers, self.cfg.width
        mines, blender = self._targets(o)
        self._blender = blender
        zone = self._shield(mines, blender).zone_all
        resting = [c and bool(zone[v]) for c, v in zip(carrying, cur)]
        self._q_free = self._rover_free_values(x, cur, resting)
        self._update_priorities(cur, carrying, resting, mines, blender)
        at_mine = [not carrying[a] and cur[a] == mines[a, 0] * w + mines[a, 1] for a in range(n)]
        prio = [1e9 if at_mine[a] else self._prio[a] for a in range(n)]
        self._held = set(cur)
        prefer = [self._preferences(a, cur[a]) for a in range(n)]
        inward = [carrying[a] and not resting[a] for a in range(n)]
        self._plan, self._plan_from = self._planner.plan_ordered(cur, prefer, resting, prio, first, inward), list(cur)
        self._used = [False] * n

    def _take_round(self, o: np.ndarray, cur: list[int], carrying: list[bool], q: np.ndarray,
                    cells: list[int], planned_from: list[int]) -> None:
        """A round another rover planned: its values and cells, and this policy's priorities advanced as
        `_replan` advances them, so that a round it plans itself later starts from the same ones."""
        mines, blender = self._targets(o)
        self._blender = blender
        zone = self._zone(mines, blender)
        resting = [c and bool(zone[v]) for c, v in zip(carrying, cur)]
        self._update_priorities(cur, carrying, resting, mines, blender)
        self._q, self._plan, self._plan_from = q, cells, planned_from
        self._used = [False] * self.cfg.n_rovers

    def _zone(self, mines: np.ndarray, blender: np.ndarray) -> np.ndarray:
        """The blender zone's cells (flat), from the planner where it is made, else made once an episode."""
        if self._planner is not None:
            return self._planner.zone_all
        if self._zone_all is None:
            cfg = self.cfg
            self._zone_all = Map(np.zeros((cfg.height, cfg.width), np.int8), mines, mines, blender,
                                 cfg.zone_radius).zone_mask().ravel()
        return self._zone_all

    def _rover_free_values(self, x: np.ndarray, cur: list[int], resting: list[bool]) -> np.ndarray:
        """The network's values with the other rovers left out of the crop, for the rovers on their way
        beside one: how good a cell another rover holds is as a route (the shield's question), not as a
        collision. (A resting rover moves only when pushed, and then to any cell the push leaves it.)"""
        w, taken = self.cfg.width, set(cur)
        beside = [a for a, c in enumerate(cur) if not resting[a] and taken & {c - w, c + w, c - 1, c + 1}]
        q = self._q.copy()
        if beside:
            free = x[beside]
            free[:, self._rovers_ch] = 0.0
            q[beside] = self.q_values(free)
        return q

    def _shield(self, mines: np.ndarray, blender: np.ndarray) -> OrderedPibt:
        """The conflict resolver over the fleet's belief map, made once, its costs raised as obstacles are seen."""
        if self._planner is None:
            zone = self._zone(mines, blender).reshape(self.cfg.height, self.cfg.width)
            self._planner = OrderedPibt(self._known_costs(), zone, mines)
        else:
            self._planner.raise_costs(self._known_costs())
        return self._planner

    def _preferences(self, a: int, here: int) -> dict[int, float]:
        """Rover a's cells, best first: the network's values, a held cell's as if it were free (PIBT pushes),
        less the stall breaker's visit penalty."""
        w, q, qf = self.cfg.width, self._q[a], self._q_free[a]
        moves = (here - w, here + w, here - 1, here + 1)  # UP, DOWN, LEFT, RIGHT
        pref = {v: (qf[k] if v in self._held else q[k]) for k, v in enumerate(moves)}
        pref[here] = q[_WAIT:].max()
        p, seen = self.tracker.pad, self.tracker.visits[0, a]
        for v in pref:
            r, c = divmod(v, w)
            pref[v] -= VISIT_PENALTY * max(0, int(seen[r + p, c + p]) - FREE_VISITS)
        return pref

    def _update_priorities(self, cur: list[int], carrying: list[bool], resting: list[bool], mines: np.ndarray,
                           blender: np.ndarray) -> None:
        """PIBT's priorities: a round pursued raises them; a rover no closer (Manhattan, to the target
        Eq. 12 names) for STALL_ROUNDS yields with a fresh, low one."""
        w = self.cfg.width
        for a, c in enumerate(cur):
            r, col = divmod(c, w)
            t = blender if carrying[a] else mines[a]
            d = abs(r - int(t[0])) + abs(col - int(t[1]))
            if resting[a] or carrying[a] != self._goal[a]:
                self._prio[a] %= 1.0
                self._best[a], self._stall[a], self._goal[a] = d, 0, carrying[a]
            elif d < self._best[a]:
                self._best[a], self._stall[a] = d, 0
                self._prio[a] += 1.0
            elif self._stall[a] + 1 >= STALL_ROUNDS:
                self._prio[a] = float(self._rng.random()) * 1e-3
                self._stall[a] = 0
            else:
                self._stall[a] += 1
                self._prio[a] += 1.0
