"""LaCAM: complete where PIBT livelocks, every step legal under POGEMA's simultaneous rules, bounded."""
from __future__ import annotations

import numpy as np
import pytest

from policies.planners.lacam import Lacam, LacamBudgetError, LacamParams, uniform_costs
from policies.planners.pibt import Pibt
from worldsim.config import WorldConfig
from worldsim.maps import LARGE, generate


def _grid(rows: list[str]) -> np.ndarray:
    return np.array([[ch == "#" for ch in r] for r in rows])


def _legal(obstacles: np.ndarray, configs: list[tuple[int, ...]], goals: list[int]) -> None:
    """One step or none to a passable neighbour, no shared cell, no swap; the last configuration is the goals."""
    h, w = obstacles.shape
    for before, after in zip(configs, configs[1:]):
        assert len(set(after)) == len(after), "two agents on one cell"
        for a, (u, v) in enumerate(zip(before, after)):
            (r0, c0), (r1, c1) = divmod(u, w), divmod(v, w)
            assert abs(r0 - r1) + abs(c0 - c1) <= 1 and not obstacles[r1, c1], f"agent {a}: illegal {u} -> {v}"
        moved = {(u, v) for u, v in zip(before, after) if u != v}
        assert not any((v, u) in moved for u, v in moved), "two agents swap"
    assert list(configs[-1]) == goals


def _pibt_rounds(obstacles: np.ndarray, starts, targets, rounds: int) -> int | None:
    """Our plain PIBT (simultaneous moves), as the benchmark plays it: rounds to the goals, None if never."""
    w = obstacles.shape[1]
    p = Pibt(uniform_costs(obstacles), np.zeros_like(obstacles), np.asarray(targets))
    cur, goals = [r * w + c for r, c in starts], [r * w + c for r, c in targets]
    prio = [1e-3 * a for a in range(len(cur))]
    for t in range(rounds):
        if cur == goals:
            return t
        resting = [c == g for c, g in zip(cur, goals)]
        prio = [q % 1.0 if rest else q + 1.0 for q, rest in zip(prio, resting)]
        cur = p.plan(cur, [p.mine_field(a, cur[a]) for a in range(len(cur))], resting, prio, None)
    return None


def test_solves_the_pocket_swap_that_pibt_livelocks_on():
    obstacles = _grid([".....", "##.##", "#####"])  # a corridor with one side pocket: the only way past
    starts, targets = [(0, 0), (0, 4)], [(0, 4), (0, 0)]
    assert _pibt_rounds(obstacles, starts, targets, 200) is None
    res = Lacam(obstacles, np.array(starts), np.array(targets)).solve()
    assert res.configs is not None
    _legal(obstacles, res.configs, [4, 0])
    assert len(res.configs) - 1 == 6  # one ducks into the pocket, the other passes: the shortest joint plan


def test_exhausted_search_proves_there_is_no_solution():
    obstacles = _grid([".....", ".####", ".####"])  # a path graph: agents on it can never pass each other
    res = Lacam(obstacles, np.array([(0, 4), (2, 0), (0, 0)]), np.array([(2, 0), (0, 4), (0, 1)])).solve()
    assert res.configs is None and res.nodes > 1


def test_random_reach_worlds_are_solved_legally():
    cfg = WorldConfig(height=16, width=16, n_rovers=24, n_small=0, n_large=64, task="reach", zone_radius=3,
                      zone_capacity=24)
    for seed in range(3):
        m = generate(cfg, seed)
        obstacles = m.grid == LARGE
        res = Lacam(obstacles, m.starts, m.mines, LacamParams(seed=seed)).solve()
        assert res.configs is not None
        _legal(obstacles, res.configs, [int(r) * 16 + int(c) for r, c in m.mines])


def test_budgets_raise_clear_errors():
    cfg = WorldConfig(height=16, width=16, n_rovers=24, n_small=0, n_large=64, task="reach", zone_radius=3,
                      zone_capacity=24)
    m = generate(cfg, 0)
    with pytest.raises(LacamBudgetError, match="max_bytes"):
        Lacam(m.grid == LARGE, m.starts, m.mines, LacamParams(max_bytes=1000)).solve()
    with pytest.raises(LacamBudgetError, match="time_limit_s"):
        Lacam(m.grid == LARGE, m.starts, m.mines, LacamParams(time_limit_s=0.0)).solve()
