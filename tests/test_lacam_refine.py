"""LaCAM's anytime refinement: never a higher sum of costs than the first solution, every step still legal."""
from __future__ import annotations

import numpy as np

from policies.planners.lacam import Lacam, LacamParams
from policies.planners.lacam_refine import Plan, RefineParams, Space, arrival, refine
from tests.test_lacam import _grid, _legal
from worldsim.config import WorldConfig
from worldsim.maps import LARGE, generate


def _soc(configs: list[tuple[int, ...]], goals: tuple[int, ...]) -> int:
    paths = np.asarray(configs).T
    return sum(arrival(p, g) for p, g in zip(paths, goals))


def test_refined_plans_are_legal_and_never_costlier():
    cfg = WorldConfig(height=16, width=16, n_rovers=32, n_small=0, n_large=64, task="reach", zone_radius=3,
                      zone_capacity=32)
    improved = 0
    for seed in range(3):
        m = generate(cfg, seed)
        obstacles = m.grid == LARGE
        lacam = Lacam(obstacles, m.starts, m.mines, LacamParams(seed=seed))
        first = lacam.solve().configs
        res = refine(obstacles, first, lacam.goals, lacam.pibt.dist, RefineParams(time_limit_s=0.3, seed=seed))
        assert res.soc_first == _soc(first, lacam.goals)
        assert res.soc == _soc(res.configs, lacam.goals) <= res.soc_first
        assert res.configs[0] == first[0]
        _legal(obstacles, res.configs, list(lacam.goals))
        improved += res.soc < res.soc_first
    assert improved >= 2  # LaCAM's first solutions on 32 agents are far from optimal: refinement finds better


def test_a_lone_replan_is_the_shortest_path_around_the_others():
    obstacles = _grid([".....", ".#.#.", "....."])
    w = 5
    configs = [(0, 4), (1 * w + 0, 4), (2 * w + 0, 4), (2 * w + 1, 4), (2 * w + 2, 4)]  # agent 0 detours
    plan = Plan(Space(obstacles), configs, (2 * w + 2, 4))
    plan.take_out(0)
    path = plan.search(0)
    assert path is not None and len(path) - 1 == 4  # 0 -> 5 -> 10 -> 11 -> 12 or 0 -> 1 -> 2 -> 7 -> 12: 4 steps
    configs = [(0, 2), (1, 2), (1, 2)]  # agent 1 sits on cell 2, agent 0 must not walk into it
    plan = Plan(Space(obstacles), configs, (3, 2))
    plan.take_out(0)
    path = plan.search(0)
    assert path is not None and 2 not in path and len(path) - 1 == 9  # round the far side: 0-5-10-...-14-9-4-3
