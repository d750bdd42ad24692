"""The exact joint planner: its cost-to-go is the engine's own optimum, and it beats every rule per map."""
from __future__ import annotations

import itertools

import numpy as np
import pytest

from experiments.evaluate import run_episode
from policies.planners.joint import JointCosts, JointPlanner, JointSolution, JointTeacher
from policies.registry import load_policy
from worldsim.batch import BatchWorld, MapPool
from worldsim.config import preset
from worldsim.engine import N_ACTIONS, World
from worldsim.maps import LARGE, SMALL, Map, generate

TARGET = 1100.0  # every successful episode's bonuses on a 2-rover map: 2 collects, 2 zone entries, one mix


def tiny_map() -> tuple:
    """5x5, two rovers, a small and a large obstacle between them and the blender."""
    grid = np.zeros((5, 5), dtype=np.int8)
    grid[2, 1], grid[1, 3], grid[3, 3] = SMALL, LARGE, SMALL
    m = Map(grid=grid, starts=np.array([[0, 0], [4, 0]]), mines=np.array([[0, 4], [4, 2]]),
            blender=np.array([2, 3]), zone_radius=1)
    return preset("paper", height=5, width=5, n_small=2, n_large=1, shaping="none"), m


def engine_optimum(cfg, m: Map) -> float:
    """The best task return from the start, by value iteration over the engine's own steps (every joint
    state with the arrival flags, every action): an oracle independent of the planner's graph."""
    world = World(cfg, m)
    free = [tuple(c) for c in np.argwhere(m.grid != LARGE)]
    states = [(p, c, a, t) for p in itertools.permutations(free, 2) for c in itertools.product((0, 1), repeat=2)
              for a in itertools.product((0, 1), repeat=2) for t in (0, 1)
              if all(ai <= ci for ai, ci in zip(a, c))]
    edges = {}
    for s in states:
        p, c, a, t = s
        out = []
        for act in range(N_ACTIONS):
            world.reset()
            world.positions[:] = np.array(p)
            world.carrying[:], world.arrived[:], world.turn = np.array(c, bool), np.array(a, bool), t
            res = world.step(act)
            nxt = None if res.terminated else (tuple(map(tuple, world.positions.tolist())),
                                               tuple(int(x) for x in world.carrying),
                                               tuple(int(x) for x in world.arrived), int(world.turn))
            out.append((res.reward, nxt))
        edges[s] = out
    value = {s: -1e9 for s in states}
    for _ in range(1000):
        changed = False
        for s, out in edges.items():
            v = max(r + (0.0 if n is None else value[n]) for r, n in out)
            if v > value[s] + 1e-9:
                value[s], changed = v, True
        if not changed:
            break
    start = (tuple(map(tuple, m.starts.tolist())), (0, 0), (0, 0), 0)
    return value[start]


def test_the_cost_to_go_is_the_engines_optimum():
    cfg, m = tiny_map()  # no shaping: the engine's reward is Table 4's alone
    best = engine_optimum(cfg, m)
    sol = JointSolution(m)
    assert TARGET - sol.cost_to_go(0, np.zeros(2, bool), m.starts) == pytest.approx(best)


def test_playing_the_optimum_earns_what_it_predicts_and_beats_every_rule_on_each_map():
    cfg = preset("paper")
    rules = {name: load_policy(name) for name in ("astar", "belief-greedy", "bfs")}
    for seed in range(2000, 2006):
        m = generate(cfg, seed)
        predicted = TARGET - JointSolution(m).cost_to_go(0, np.zeros(2, bool), m.starts)
        row = run_episode(JointPlanner(), cfg, seed)
        assert row["success"] and row["task_reward"] == pytest.approx(predicted)
        for name, policy in rules.items():
            other = run_episode(policy, cfg, seed)
            assert row["task_reward"] >= other["task_reward"] - 1e-9, (name, seed)


def test_prices_shorten_the_path_and_the_teacher_labels_its_own_best_action_zero():
    cfg = preset("paper")
    plain = [run_episode(JointPlanner(), cfg, s) for s in range(2000, 2006)]
    priced = [run_episode(JointPlanner(JointCosts(move_extra=16)), cfg, s) for s in range(2000, 2006)]
    assert sum(r["path_length"] for r in priced) < sum(r["path_length"] for r in plain)
    pool = MapPool.generate(cfg, range(2000, 2004))
    world = BatchWorld(pool, 4, schedule=range(4))
    teacher = JointTeacher(pool)
    for _ in range(30):
        values = teacher.values(world)
        assert values.max(axis=1) == pytest.approx(np.zeros(4)) and values.min() >= -8.0
        world.step(teacher.actions(world, values))


def test_a_repeated_state_prices_standing_still_at_the_worst_where_the_teacher_moves():
    """In a repeated joint state the actions that change nothing (a wait, a blocked move, an invalid
    COLLECT) are labelled -8 where the teacher's best action moves; elsewhere the labels are the teacher's."""
    cfg = preset("paper")
    pool = MapPool.generate(cfg, range(2000, 2008))
    world = BatchWorld(pool, 8, schedule=range(8))
    teacher = JointTeacher(pool)
    stalled = np.arange(8) % 2 == 0
    moved_rows = 0
    for _ in range(20):
        plain, looped = teacher.values(world), teacher.values(world, stalled=stalled)
        np.testing.assert_array_equal(looped[~stalled], plain[~stalled])
        for e in np.flatnonzero(stalled):
            best = int(np.argmax(plain[e]))
            if best != 4:  # a move, a COLLECT on the mine or the MIX (an invalid one ties with the wait, first)
                moved_rows += 1
                assert looped[e, 4] == -8.0 and looped[e, best] == 0.0
                assert (looped[e] <= plain[e]).all()
            else:
                np.testing.assert_array_equal(looped[e], plain[e])
        world.step(teacher.actions(world, plain))
    assert moved_rows > 20


def test_the_joint_planner_refuses_three_rovers_in_one_line():
    with pytest.raises(ValueError, match="2 rovers"):
        JointPlanner().check_world(preset("paper3"))
