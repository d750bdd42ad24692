"""The belief observation: what the rovers saw, planned through; unknown cells count as free."""
import numpy as np

from policies.features.belief import BeliefTracker, cost_to_go, feature_layout
from policies.planners.belief_greedy import slot_starts
from worldsim.config import WorldConfig
from worldsim.engine import Action, World
from worldsim.maps import LARGE, from_arrays


def world_with_wall():
    # rover 0 at (5,1) must reach its mine at (5,9); a wall of large obstacles at column 5, rows 2..9
    grid = np.zeros((11, 11), dtype=np.int8)
    grid[2:10, 5] = LARGE
    m = from_arrays(grid, starts=[(5, 1), (0, 10)], mines=[(5, 9), (10, 10)], blender=(9, 1))
    cfg = WorldConfig(height=11, width=11, n_small=0, n_large=8, vision_radius=2)
    return cfg, World(cfg, m)


def test_layout_sizes_add_up():
    cfg, w = world_with_wall()
    tracker = BeliefTracker(cfg, 1)
    assert tracker.features(w.observe()[None]).shape == (1, sum(n for _, n in feature_layout(cfg)))


def test_unknown_is_free_then_a_seen_wall_turns_the_route():
    cfg, w = world_with_wall()
    slots = slot_starts(cfg)
    tracker = BeliefTracker(cfg, 1)
    f = tracker.features(w.observe()[None])[0]
    opt = f[slots["move_optimal"]: slots["move_optimal"] + 4]
    assert opt[Action.RIGHT] == 1  # the wall at column 5 is out of sight (radius 2): straight ahead looks best
    w.step(int(Action.RIGHT))  # rover 0 -> (5,2)
    w.step(int(Action.WAIT))   # rover 1
    w.step(int(Action.RIGHT))  # rover 0 -> (5,3): now it sees column 5
    w.step(int(Action.WAIT))
    tracker.features(np.stack([w.observe()]))  # fold in what was seen on the way
    f = tracker.features(w.observe()[None])[0]
    assert (tracker.belief[0, 3:8, 5] == LARGE).all()
    opt = f[slots["move_optimal"]: slots["move_optimal"] + 4]
    assert opt[Action.RIGHT] == 0 and (opt[Action.UP] == 1 or opt[Action.DOWN] == 1)


def test_visits_count_per_phase_and_reset():
    cfg, w = world_with_wall()
    slots = slot_starts(cfg)
    tracker = BeliefTracker(cfg, 1)
    for _ in range(3):
        o = w.observe()[None]
        f = tracker.features(o)[0]
        w.step(int(Action.WAIT))  # rover 0 waits
        tracker.features(w.observe()[None])  # rover 1's turn
        w.step(int(Action.WAIT))
    assert f[slots["visits_here"]] == 3 * 0.25
    tracker.reset()
    assert tracker.visits.sum() == 0 and (tracker.belief == -1).all()


def test_cost_to_go_matches_hand_values():
    cost = np.ones((3, 4))
    cost[1, 1] = np.inf
    cost[0, 2] = 3.0
    d = cost_to_go(cost, np.array([[0, 3]]), 1)
    assert d[0, 3] == 0 and d[1, 3] == 1 and d[0, 2] == 1 and d[0, 1] == 4  # entering (0,2) costs 3
    assert d[1, 1] == np.inf and d[2, 0] == 5  # (2,0)->(2,1)->(2,2)->(2,3)->(1,3)->(0,3)
