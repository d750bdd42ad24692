"""The belief observation's route hints followed greedily, no learning: a hand-written
reference that sees exactly what the learned policy sees (no full map). It shows how
much of the task the hints alone solve, and what the learner adds on top."""
from __future__ import annotations

import numpy as np

from worldsim.config import WorldConfig
from worldsim.engine import Action
from worldsim.maps import Map

from policies.features.belief import BeliefTracker, feature_layout


def slot_starts(cfg: WorldConfig) -> dict[str, int]:
    out, start = {}, 0
    for name, size in feature_layout(cfg):
        out[name] = start
        start += size
    return out


def greedy_actions(feats: np.ndarray, slots: dict[str, int]) -> np.ndarray:
    """Mix when every material is in the zone, collect on the own mine, wait in the zone,
    else the first move on a cheapest route (wait when none is open)."""
    f = slots["flags"]
    carrying, on_mine, in_zone, all_in = (feats[:, f + k] > 0.5 for k in range(4))
    opt = feats[:, slots["move_optimal"]: slots["move_optimal"] + 4]
    move = np.where(opt.max(axis=1) > 0.5, np.argmax(opt, axis=1), int(Action.WAIT))
    return np.select([all_in, on_mine & ~carrying, in_zone & carrying], [int(Action.MIX), int(Action.COLLECT),
                                                                         int(Action.WAIT)], move)


class BeliefGreedyPolicy:
    name = "belief-greedy"
    needs_full_map = False

    def reset(self, cfg: WorldConfig, world_map: Map | None, seed: int) -> None:
        self.tracker = BeliefTracker(cfg, 1)
        self.slots = slot_starts(cfg)

    def act(self, obs: np.ndarray) -> int:
        o = obs.reshape(1, -1).astype(np.float32, copy=False)
        a = greedy_actions(self.tracker.features(o), self.slots)
        self.tracker.record_actions(o, a)
        return int(a[0])
