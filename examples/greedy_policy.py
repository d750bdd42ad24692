"""A greedy policy: step to the open neighbour nearest the target (own mine, then the blender),
collect on the mine, wait in the zone, mix when every material is there.

    lunarfleet eval --policy examples/greedy_policy.py:Greedy --episodes 20
"""
import numpy as np

from policies.decoded import DecodedPolicy, Observation
from worldsim.engine import MOVES, Action


class Greedy(DecodedPolicy):
    name = "greedy"

    def start(self, cfg, world_map, seed):
        self.rng = np.random.default_rng(seed)  # breaks ties, and loops now and then

    def decide(self, view: Observation) -> int:
        me, here = view.rover, view.position
        if not view.carrying[me] and (here == view.mines[me]).all():
            return Action.COLLECT
        if view.carrying.all() and all(view.in_zone(p) for p in view.positions):
            return Action.MIX
        if view.carrying[me] and view.in_zone(here):
            return Action.WAIT
        moves = view.open_moves()
        if not moves:
            return Action.WAIT
        if self.rng.random() < 0.1:  # a rover boxed in by a wall it cannot see around must try something else
            return int(self.rng.choice(moves))
        distance = [np.abs(here + MOVES[a] - view.target).sum() for a in moves]
        return int(moves[int(np.argmin(distance))])
