"""Multi-agent A*: optimal on small hand-made maps, conflict-free, and solves the suite."""
import numpy as np
import pytest

from policies.planners.astar import MultiAgentAStar, step_costs
from worldsim.config import WorldConfig, preset
from worldsim.engine import World
from worldsim.maps import LARGE, SMALL, from_arrays, generate


def play(cfg, m):
    p = MultiAgentAStar()
    w = World(cfg, m)
    p.reset(cfg, m, 0)
    while not w.done:
        w.step(p.act(w.observe()))
    return p, w


def test_single_rover_takes_the_cheapest_route_around_a_small_obstacle():
    # 1 rover on a 3x7 strip: the direct route crosses a small obstacle (cost 3) vs a detour of +2 moves
    grid = np.zeros((3, 7), dtype=np.int8)
    grid[1, 2] = SMALL
    m = from_arrays(grid, starts=[(1, 0)], mines=[(1, 4)], blender=(1, 6), zone_radius=0)
    cfg = WorldConfig(height=3, width=7, n_rovers=1, n_small=1, n_large=0, zone_radius=0, zone_capacity=1)
    p, w = play(cfg, m)
    assert w.metrics.success
    route = p.cells[0][: p.cells[0].index((1, 4)) + 1]  # start -> mine
    legs = sum(step_costs(grid)[c] for a, c in zip(route, route[1:]) if a != c)
    # direct: cells (1,1)=1, (1,2)=3, (1,3)=1, (1,4)=1 = 6; detour over row 0: 6 moves = 6: tie, never worse
    assert legs == pytest.approx(6.0)
    assert w.metrics.path_length in (4 + 2, 6 + 2)


def test_safety_margin_prefers_cells_away_from_large_obstacles():
    grid = np.zeros((5, 5), dtype=np.int8)
    grid[0, 2] = LARGE
    m = from_arrays(grid, starts=[(1, 0)], mines=[(1, 4)], blender=(4, 4), zone_radius=0)
    cfg = WorldConfig(height=5, width=5, n_rovers=1, n_small=0, n_large=1, zone_radius=0, zone_capacity=1)
    p, w = play(cfg, m)
    leg1 = p.cells[0][: p.cells[0].index((1, 4)) + 1]
    # straight along row 1 touches 3 cells next to the large obstacle (+3) = 7; via row 2 costs 6 + 0 = 6
    assert all(r != 1 or c in (0, 4) for r, c in leg1)
    assert w.metrics.success


def test_two_rovers_pass_in_a_corridor_without_crashing():
    # a one-cell corridor (row 1) with a side pocket (2,3..5) under the blender: the rovers travel in
    # opposite directions and one must step aside; space-time planning makes it do so
    grid = np.full((3, 9), LARGE, dtype=np.int8)
    grid[1, :] = 0
    grid[2, 3:6] = 0
    m = from_arrays(grid, starts=[(1, 0), (1, 8)], mines=[(1, 7), (1, 1)], blender=(2, 4), zone_radius=1)
    cfg = WorldConfig(height=3, width=9, n_rovers=2, n_small=0, n_large=int((grid == LARGE).sum()))
    p, w = play(cfg, m)
    assert w.metrics.success and w.metrics.crashes == 0 and w.metrics.blocked == 0


def test_solves_suite_maps_fast_and_without_crashes():
    cfg = preset("paper")
    times = []
    for s in range(1000, 1040):
        p, w = play(cfg, generate(cfg, s))
        times.append(p.plan_ms)
        assert w.metrics.success and w.metrics.crashes == 0, s
    assert np.median(times[1:]) < 50  # generous here; benchmarks/bench_policies.py measures it for real
