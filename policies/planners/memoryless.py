"""Two hand-written memoryless baselines that see exactly Eq. 12 — the rovers' current windows,
positions, mines, blender, carrying flags, turn — and nothing remembered. A learner on Eq. 12
is worth something only where it beats them (SPEC §4: Eq. 12 is enough information for 100%).

* `apf-descent`: steepest descent on the APF potential (Eqs. 14, 16, 18, 20 with the `paper`
  shaping's constants, apf.APF_PAPER) over the obstacles the windows show; each move goes to
  the lowest-potential open neighbour, ties broken by a seeded RNG. What the shaping alone gives.
* `window-planner`: the cheapest route (policies.features.belief's step costs) over the current windows,
  unseen cells counted free, other rovers blocking; ties among cheapest first moves seeded-random.

Both mix when every material is in the zone, collect on the own mine, and wait in the zone.
"""
from __future__ import annotations

import numpy as np

from worldsim import apf
from worldsim.config import WorldConfig
from worldsim.engine import Action
from worldsim.maps import LARGE, SMALL, Map
from worldsim.observation import CH_OFF_MAP, CH_TERRAIN, decode

from policies.features.belief import BeliefTracker
from policies.planners.belief_greedy import greedy_actions, slot_starts

MOVES = np.array([(-1, 0), (1, 0), (0, -1), (0, 1)])  # up, down, left, right (Action order)


def _in_zone(cell: np.ndarray, blender: np.ndarray, radius: int) -> bool:
    return bool(np.abs(cell - blender).max() <= radius)


class ApfDescentPolicy:
    name = "apf-descent"
    needs_full_map = False

    def reset(self, cfg: WorldConfig, world_map: Map | None, seed: int) -> None:
        self.cfg, self.rng, self.c = cfg, np.random.default_rng(seed), apf.APF_PAPER

    def act(self, obs: np.ndarray) -> int:
        cfg = self.cfg
        d = decode(np.asarray(obs, dtype=np.float32), cfg)
        i, pos, carrying, blender = d["turn"], d["positions"], d["carrying"], d["blender"]
        in_zone = [_in_zone(p, blender, cfg.zone_radius) for p in pos]
        if carrying.all() and all(in_zone):
            return int(Action.MIX)
        if not carrying[i] and (pos[i] == d["mines"][i]).all():
            return int(Action.COLLECT)
        if carrying[i] and in_zone[i]:
            return int(Action.WAIT)
        known = np.full((cfg.height, cfg.width), -1, dtype=np.int8)  # terrain the windows show now
        r0 = cfg.vision_radius
        for p, v in zip(pos, d["visions"]):
            rr, cc = np.nonzero(v[CH_OFF_MAP] == 0)
            known[p[0] + rr - r0, p[1] + cc - r0] = v[CH_TERRAIN, rr, cc]
        large, small = np.argwhere(known == LARGE), np.argwhere(known == SMALL)
        others = np.delete(pos, i, axis=0)
        best, choices = np.inf, []
        for m, delta in enumerate(MOVES):
            cell = pos[i] + delta
            if not (0 <= cell[0] < cfg.height and 0 <= cell[1] < cfg.width) or known[cell[0], cell[1]] == LARGE \
                    or any((cell == o).all() for o in others):
                continue
            u = self._potential(cell, large, small, others, blender, d["mines"][i], bool(carrying[i]))
            if u < best - 1e-9:
                best, choices = u, [m]
            elif u <= best + 1e-9:
                choices.append(m)
        return int(self.rng.choice(choices)) if choices else int(Action.WAIT)

    def _potential(self, cell, large, small, others, blender, mine, carrying: bool) -> float:
        c, cfg = self.c, self.cfg
        u = 0.0
        if len(large):
            u += c.alpha_large * apf.repulsive_potential(np.hypot(*(large - cell).T), c.k_large, c.d_large).sum()
        if len(small):
            u += c.alpha_small * apf.repulsive_potential(np.hypot(*(small - cell).T), c.k_small, c.d_small).sum()
        if len(others) and not _in_zone(cell, blender, cfg.zone_radius):
            u += c.alpha_rover * float(apf.repulsive_potential(np.hypot(*(others - cell).T).min(), c.k_rover, c.d_rover))
        if carrying:
            q = np.hypot(*np.maximum(np.abs(cell - blender) - cfg.zone_radius, 0))
        else:
            q = np.hypot(*(cell - mine))
        return u + c.alpha_target * float(apf.attractive_potential(q, c.k_target, c.d_target))


class WindowPlannerPolicy:
    name = "window-planner"
    needs_full_map = False

    def reset(self, cfg: WorldConfig, world_map: Map | None, seed: int) -> None:
        self.tracker, self.slots, self.rng = BeliefTracker(cfg, 1), slot_starts(cfg), np.random.default_rng(seed)

    def act(self, obs: np.ndarray) -> int:
        o = np.asarray(obs, dtype=np.float32).reshape(1, -1)
        self.tracker.reset()  # memoryless: the belief holds only the windows of this observation
        feats = self.tracker.features(o)
        a = int(greedy_actions(feats, self.slots)[0])
        if a < int(Action.WAIT):
            opt = np.flatnonzero(feats[0, self.slots["move_optimal"]: self.slots["move_optimal"] + 4] > 0.5)
            a = int(self.rng.choice(opt))
        return a
