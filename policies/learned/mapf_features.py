"""What one agent of a POGEMA instance sees, as the learned MAPF policy's input, for all agents at once.

POGEMA's agents observe an 11x11 window around themselves (obs_radius 5): obstacles (the area off the
map counts as obstacle, as POGEMA draws it), the other agents, and their own target. POGEMA's learned
solvers (SCRIMP, MAPF-GPT) also get a cost-to-go to their own goal, computed from the static map; so
does this one, within the window and relative to the agent's own cell (a step that brings it closer
reads -1/COST_SCALE), so the same route shape reads the same wherever it is on the map. Beyond the
window only the goal's direction is given (offset and distance, scaled). Never the full map, never
another agent's goal, never a planner's move.

Per agent the vector is CHANNELS x SIDE x SIDE window values (channel-major), then SCALARS:
    obstacle   1 for an obstacle or off the map
    agent      1 where another agent stands (own cell 0)
    cost       (cost-to-go there - own cost-to-go) / COST_SCALE, clipped to +-COST_CLIP;
               UNREACHABLE for an obstacle, off the map or a cell cut off from the goal
    scalars    goal row offset, goal column offset (/ GOAL_SCALE, clipped to +-1), own cost-to-go
               / GOAL_SCALE (clipped to 1), on its goal (0/1)
"""
from __future__ import annotations

import numpy as np

from policies.features.belief import cost_to_go
from policies.planners.lacam import uniform_costs

RADIUS = 5  # POGEMA's obs_radius on its benchmark
SIDE = 2 * RADIUS + 1
CHANNELS = ("obstacle", "agent", "cost")
SCALARS = ("goal_dr", "goal_dc", "goal_dist", "on_goal")
N_FEATURES = len(CHANNELS) * SIDE * SIDE + len(SCALARS)
COST_SCALE = 8.0  # a window's farthest cell is 10 steps off: relative costs span about +-1.25
COST_CLIP = 2.0  # a detour around a wall can read far more; past this it is all "much farther"
UNREACHABLE = 3.0  # beyond the clip: no cost-to-go reads like an obstacle
GOAL_SCALE = 32.0  # POGEMA's benchmark maps are 17-21 cells a side


class MapfFeatures:
    """The features of every agent of one instance; the cost-to-go fields are made once, at construction."""

    def __init__(self, obstacles: np.ndarray, targets: np.ndarray):
        obstacles = np.asarray(obstacles, dtype=bool)
        self.targets = np.asarray(targets, dtype=np.int64).reshape(-1, 2)
        self.shape = obstacles.shape
        cost = uniform_costs(obstacles)
        pad = ((RADIUS, RADIUS), (RADIUS, RADIUS))
        self.obstacles = np.pad(obstacles, pad, constant_values=True)
        self.dist = np.stack([np.pad(cost_to_go(cost, t[None], 1), pad, constant_values=np.inf)
                              for t in self.targets])
        self._span = np.arange(SIDE)

    def __call__(self, rc: np.ndarray) -> np.ndarray:
        """(N, N_FEATURES) float32 for agents at rc (N, 2) (row, col); agent i's goal is targets[i]."""
        rc = np.asarray(rc, dtype=np.int64).reshape(-1, 2)
        n = len(rc)
        rows = (rc[:, 0, None] + self._span)[:, :, None]  # padded coordinates: the window starts at rc
        cols = (rc[:, 1, None] + self._span)[:, None, :]
        obst = self.obstacles[rows, cols]
        occ = np.zeros_like(self.obstacles)
        occ[rc[:, 0] + RADIUS, rc[:, 1] + RADIUS] = True
        agents = occ[rows, cols]
        agents[:, RADIUS, RADIUS] = False
        d = self.dist[np.arange(n)[:, None, None], rows, cols]
        own = d[:, RADIUS, RADIUS]
        rel = np.clip((d - own[:, None, None]) / COST_SCALE, -COST_CLIP, COST_CLIP)
        rel[~np.isfinite(d)] = UNREACHABLE
        off = (self.targets - rc) / GOAL_SCALE
        scalars = np.column_stack([np.clip(off, -1.0, 1.0), np.minimum(own / GOAL_SCALE, 1.0),
                                   (own == 0).astype(np.float64)])
        win = np.stack([obst, agents, rel], axis=1).reshape(n, -1)
        return np.concatenate([win, scalars], axis=1).astype(np.float32)
