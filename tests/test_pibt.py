"""Many rovers (large16, large64): solvable large worlds, PIBT rounds that the cycling world can execute,
corridors that deadlock a naive follower, memory budgets that refuse instead of exhausting the machine."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from policies.planners.astar import MultiAgentAStar, step_costs
from policies.base import PlannerBudgetError
from policies.planners.pibt import BeliefPibtPolicy, Pibt, PibtPolicy
from policies.registry import default_policy, load_policy
from worldsim.config import ConfigError, WorldConfig, preset
from worldsim.engine import World
from worldsim.maps import FREE, LARGE, UNREACHABLE, MapError, bfs_distances, components, from_arrays, generate


def play(policy, cfg, world_map, seed=0):
    world = World(cfg, world_map)
    policy.reset(cfg, world_map if policy.needs_full_map else None, seed)
    while not world.done:
        world.step(policy.act(world.observe()))
    return world.metrics


@pytest.mark.parametrize("name, seeds", [("large16", range(3000, 3010)), ("large64", range(3000, 3003))])
def test_large_presets_generate_worlds_the_whole_fleet_can_finish(name, seeds):
    """Every start reaches its mine, and a zone component with a cell for every rover."""
    cfg = preset(name)
    for s in seeds:
        m = generate(cfg, s)
        label = components(m.grid)
        zone_cells = m.zone_mask() & (m.grid != LARGE)
        for i in range(cfg.n_rovers):
            assert label[tuple(m.starts[i])] == label[tuple(m.mines[i])] >= 0
            assert int((zone_cells & (label == label[tuple(m.starts[i])])).sum()) >= cfg.n_rovers


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31), st.floats(0.1, 0.6))
def test_component_labels_agree_with_bfs(seed, density):
    grid = np.where(np.random.default_rng(seed).random((9, 13)) < density, LARGE, FREE).astype(np.int8)
    label = components(grid)
    for r, c in np.argwhere(grid != LARGE)[:5]:
        reach = bfs_distances(grid, [(int(r), int(c))]) != UNREACHABLE
        assert np.array_equal(reach, label == label[r, c])


def test_a_fleet_that_cannot_fit_its_zone_is_refused_by_name():
    with pytest.raises(ConfigError, match="n_rovers=64 is invalid: must be <= 49, the cells of a mixing zone of zone_radius=3"):
        preset("large64", zone_radius=3)
    cfg = WorldConfig(height=6, width=6, n_rovers=4, zone_capacity=4, n_small=0, n_large=20, max_generation_attempts=5)
    with pytest.raises(MapError, match="no solvable map after max_generation_attempts=5"):
        generate(cfg, 0)


def corridor_map():
    """Two rovers must pass each other in a one-cell corridor with one alcove: each one's mine lies
    behind the other. A follower that treats the other rover as a wall waits forever."""
    rows = ["#########",
            "#.......#",
            "####.####",
            "#########"]
    grid = np.array([[LARGE if ch == "#" else FREE for ch in row] for row in rows], dtype=np.int8)
    cfg = WorldConfig(height=4, width=9, n_rovers=2, n_small=0, n_large=int((grid == LARGE).sum()), zone_radius=1,
                      max_decisions=400, vision_radius=2)
    m = from_arrays(grid, starts=[(1, 2), (1, 6)], mines=[(1, 7), (1, 1)], blender=(1, 4), zone_radius=1)
    return cfg, m


def test_corridor_deadlocks_the_naive_follower_and_pibt_solves_it():
    cfg, m = corridor_map()
    naive = play(load_policy("bfs"), cfg, m)
    assert not naive.success and naive.waits > 300
    for policy in (PibtPolicy(), BeliefPibtPolicy()):
        got = play(policy, cfg, m)
        assert got.success and got.crashes == 0, policy.name


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31), st.integers(2, 12), st.integers(0, 11))
def test_every_round_executes_in_turn_order_without_a_conflict(seed, n, first):
    """The joint step is one the cycling world can play: distinct cells, no swaps, and each rover's
    target is empty when its turn comes (its occupant, if any, has moved before it)."""
    rng = np.random.default_rng(seed)
    grid = np.where(rng.random((7, 7)) < 0.15, LARGE, FREE).astype(np.int8)
    free = np.flatnonzero(grid.ravel() != LARGE)
    if len(free) < n + 1:
        return
    cur = [int(x) for x in rng.choice(free, n, replace=False)]
    goals = rng.choice(free, n)
    p = Pibt(step_costs(grid), np.zeros((7, 7), dtype=bool), np.stack(np.divmod(goals, 7), axis=1))
    first %= n
    nxt = p.plan(cur, [p.mine_field(a, cur[a]) for a in range(n)], [False] * n, list(rng.random(n)), first)
    assert len(set(nxt)) == n
    assert all(v in p.nbrs[c] + (c,) for c, v in zip(cur, nxt))
    occupied = set(cur)
    for a in [(first + k) % n for k in range(n)]:
        if nxt[a] != cur[a]:
            assert nxt[a] not in occupied
            occupied.discard(cur[a])
            occupied.add(nxt[a])


@pytest.mark.parametrize("policy", ["pibt", "belief-pibt"])
def test_pibt_finishes_large16_without_a_crash(policy):
    cfg = preset("large16")
    got = play(load_policy(policy), cfg, generate(cfg, 3000), seed=3000)
    assert got.success and got.crashes == 0 and got.decisions < cfg.max_decisions // 4


def test_pibt_finishes_large64():
    cfg = preset("large64")
    got = play(PibtPolicy(), cfg, generate(cfg, 3001), seed=3001)
    assert got.success and got.crashes == 0


def test_reach_task_ends_when_every_rover_stands_on_its_target():
    cfg, m = corridor_map()
    cfg = cfg.with_(task="reach")
    got = play(PibtPolicy(), cfg, m)
    assert got.success and got.crashes == 0
    world = World(cfg, m)
    world.positions[:] = m.mines
    world.positions[0] = (1, 6)
    world.step(3)  # rover 0 steps right onto its target: now both stand on theirs
    assert world.terminated and world.metrics.success


def test_planners_refuse_past_their_memory_budget_with_a_clear_error():
    cfg = preset("large64")
    with pytest.raises(PlannerBudgetError, match=r"pibt would hold \d+ MiB for 64 rovers on 128x128, over its budget of 1 MiB"):
        PibtPolicy(memory_budget=1 << 20).check_world(cfg)
    PibtPolicy().check_world(cfg)  # the default budget (1 GiB) admits large64: ~9 MiB
    small = preset("large16")
    with pytest.raises(PlannerBudgetError, match="astar: a space-time search .* its memory budget.*use --policy pibt"):
        MultiAgentAStar(memory_budget=400 * 1000).reset(small, generate(small, 3000), 0)


def test_default_policy_is_the_best_shipped_one_that_fits():
    assert default_policy("paper", preset("paper")) == "rainbow"
    assert default_policy("paper3", preset("paper3")) == "rainbow3-e2e"
    assert default_policy("large16", preset("large16")) == "rainbow-fleet"
    assert default_policy("large64", preset("large64")) == "pibt"
    assert default_policy("paper", preset("paper", height=24)) == "pibt"  # the checkpoint does not fit: the planner
