"""A random policy that never walks into what it can see: large obstacles, the map's edge, rovers.

    lunarfleet eval --policy examples/random_policy.py:RandomLegal --episodes 5
    lunarfleet launch --policy examples/random_policy.py:RandomLegal --delay 20ms --loss 0.1
"""
import numpy as np

from policies.decoded import DecodedPolicy, Observation
from worldsim.engine import Action


class RandomLegal(DecodedPolicy):
    name = "random-legal"

    def start(self, cfg, world_map, seed):
        self.rng = np.random.default_rng(seed)  # seeded per episode: the same run twice is the same run

    def decide(self, view: Observation) -> int:
        me = view.rover
        if not view.carrying[me] and (view.position == view.mines[me]).all():
            return Action.COLLECT
        if view.carrying.all() and all(view.in_zone(p) for p in view.positions):
            return Action.MIX
        moves = view.open_moves()
        return int(self.rng.choice(moves)) if moves else Action.WAIT
