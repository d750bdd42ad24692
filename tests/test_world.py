"""Rules, configuration, maps and the APF heuristic of the scalar engine."""
import math

import numpy as np
import pytest

from worldsim import apf
from worldsim.config import VALIDATION_SEEDS, ConfigError, WorldConfig, preset
from worldsim.engine import Action, Event, InvalidActionError, Phase, World, replay, replay_steps
from worldsim.maps import LARGE, SMALL, MapError, from_arrays, generate

PINNED_HASHES = {("paper", 0): "1f843a4e688468ec", ("paper", 1000): "32e48706fb676388",
                 ("paper3", 1): "5a5ad7a230bfb729", ("large16", 0): "aeafaba57f2cc1db"}


@pytest.mark.parametrize("key", sorted(PINNED_HASHES))
def test_map_hash_pinned(key):
    name, seed = key
    assert generate(preset(name), seed).hash() == PINNED_HASHES[key]


def test_presets_have_paper_counts_and_density():
    p = preset("paper")
    assert (p.height, p.width, p.n_rovers, p.n_small, p.n_large, p.vision_radius) == (20, 20, 2, 56, 24, 4)
    m = generate(p, 5)
    assert (m.grid == SMALL).sum() == 56 and (m.grid == LARGE).sum() == 24
    for name in ("large16", "large64"):
        c = preset(name)
        assert abs((c.n_small + c.n_large) / c.n_cells - 0.2) < 1e-3 and abs(c.n_small / (c.n_small + c.n_large) - 0.7) < 1e-2


def test_validation_suite_all_solvable_and_distinct():
    cfg = preset("paper")
    maps = [generate(cfg, s) for s in VALIDATION_SEEDS]
    assert len({m.hash() for m in maps}) == 200
    for m in maps:
        assert m.unreachable() == []
        cells = {tuple(p) for p in np.concatenate([m.starts, m.mines, m.blender[None]])}
        assert len(cells) == 5 and all(m.grid[c] == 0 for c in cells)


def test_impossible_config_fails_after_bounded_retries():
    cfg = WorldConfig(height=5, width=5, n_small=0, n_large=19, max_generation_attempts=20)
    with pytest.raises(MapError, match="max_generation_attempts=20"):
        generate(cfg, 0)


@pytest.mark.parametrize("changes, field", [
    ({"height": 0}, "height"), ({"width": -3}, "width"), ({"n_small": 500}, "n_small"),
    ({"vision_radius": 0}, "vision_radius"), ({"zone_capacity": 1}, "zone_capacity"),
    ({"shaping": "magic"}, "shaping"), ({"n_rovers": 0}, "n_rovers"), ({"max_decisions": 0}, "max_decisions"),
])
def test_bad_config_names_the_field(changes, field):
    with pytest.raises(ConfigError, match=field):
        WorldConfig(**changes)


def test_unknown_preset_lists_known():
    with pytest.raises(ConfigError, match="paper3"):
        preset("nope")


def corridor_world(shaping="none", **cfg_changes):
    """A 5x7 hand-made map: rover 0 at (2,0), mine 0 at (2,2); rover 1 at (0,6), mine 1 at (0,4);
    blender at (3,5). Small obstacle at (2,1), large at (1,0)."""
    grid = np.zeros((5, 7), dtype=np.int8)
    grid[2, 1] = SMALL
    grid[1, 0] = LARGE
    m = from_arrays(grid, starts=[(2, 0), (0, 6)], mines=[(2, 2), (0, 4)], blender=(3, 5))
    cfg = WorldConfig(height=5, width=7, n_small=1, n_large=1, shaping=shaping, **cfg_changes)
    return World(cfg, m)


def test_rules_table_rewards_and_events():
    w = corridor_world()
    rw = w.cfg.rewards
    res = w.step(Action.UP)  # rover 0 into the large obstacle
    assert (res.event, res.reward, tuple(w.positions[0])) == (Event.BLOCKED, rw.blocked, (2, 0))
    res = w.step(Action.UP)  # rover 1 off the map
    assert (res.event, res.reward) == (Event.BLOCKED, rw.blocked)
    res = w.step(Action.RIGHT)  # rover 0 onto the small obstacle
    assert (res.event, res.reward, tuple(w.positions[0])) == (Event.MOVED_SMALL, rw.move_small, (2, 1))
    res = w.step(Action.COLLECT)  # rover 1 not on its mine
    assert (res.event, res.reward) == (Event.INVALID, rw.invalid)
    res = w.step(Action.RIGHT)  # rover 0 onto its mine (free cell)
    assert (res.event, res.reward) == (Event.MOVED, rw.move_free)
    res = w.step(Action.WAIT)
    assert (res.event, res.reward) == (Event.WAITED, rw.wait)
    assert w.phase(0) == Phase.TO_MINE
    res = w.step(Action.COLLECT)
    assert (res.event, res.reward, bool(w.carrying[0])) == (Event.COLLECTED, rw.collect, True)
    assert w.phase(0) == Phase.CARRYING
    res = w.step(Action.MIX)  # rover 1: not everyone in the zone
    assert (res.event, res.reward) == (Event.INVALID, rw.invalid)
    m = w.metrics
    assert (m.blocked, m.small_crossings, m.path_length, m.waits, m.invalid, m.decisions) == (2, 1, 2, 1, 2, 8)
    assert m.task_reward == pytest.approx(2 * rw.blocked + rw.move_small + rw.move_free + rw.wait + rw.collect + 2 * rw.invalid)
    assert w.metrics.near_large == 2  # rover 0 at (2,0) after its first decision, and at (2,1): (1,0) is a diagonal neighbour


def test_crash_zone_bonus_mix_and_arrival_spread():
    w = corridor_world()
    rw = w.cfg.rewards
    w.positions[:] = [(2, 4), (2, 3)]  # neighbours on row 2
    res = w.step(Action.LEFT)  # rover 0 into rover 1
    assert (res.event, res.reward, w.metrics.crashes) == (Event.CRASH, rw.crash, 1)
    w.carrying[:] = True
    w.step(Action.UP)  # rover 1 (2,3) -> (1,3): outside the zone
    res = w.step(Action.RIGHT)  # rover 0 (2,4) -> (2,5): enters the zone carrying
    assert res.entered_zone and res.reward == rw.move_free + rw.enter_zone and w.phase(0) == Phase.IN_ZONE
    w.step(Action.RIGHT)  # rover 1 -> (1,4)
    res = w.step(Action.WAIT)  # rover 0 in the zone again: no second bonus
    assert not res.entered_zone and res.reward == rw.wait
    res = w.step(Action.DOWN)  # rover 1 -> (2,4): enters
    assert res.entered_zone
    assert w.metrics.arrival_spread == 3
    res = w.step(Action.MIX)
    assert res.terminated and res.reward == rw.mix and w.metrics.success and w.phase(1) == Phase.DONE
    with pytest.raises(RuntimeError):
        w.step(Action.WAIT)


def test_turns_cycle_and_limit_truncates():
    w = corridor_world(max_decisions=5)
    turns = []
    while not w.done:
        turns.append(w.turn)
        res = w.step(Action.WAIT)
    assert turns == [0, 1, 0, 1, 0] and res.truncated and not res.terminated and not w.metrics.success


@pytest.mark.parametrize("bad", [7, -1, 2.5, "up", None])
def test_invalid_action_is_an_error(bad):
    with pytest.raises(InvalidActionError):
        corridor_world().step(bad)


# ---- APF: values computed by hand from Eqs. 14-21 ----------------------------------------

def test_apf_equations_by_hand():
    c = apf.APF
    # Eq. 15 one large obstacle at q = 1: K_l (1/D_l - 1/1) / 1 = 4 * (0.5 - 1) = -2
    assert apf.repulsive_gain(1.0, c.k_large, c.d_large) == pytest.approx(-2.0)
    # at q = sqrt(2): 4 * (0.5 - 1/sqrt2) / 2
    assert apf.repulsive_gain(math.sqrt(2), c.k_large, c.d_large) == pytest.approx(4 * (0.5 - 1 / math.sqrt(2)) / 2)
    assert apf.repulsive_gain(2.0, c.k_large, c.d_large) == 0.0  # q = D: out of range (strict <)
    # Eq. 17 small, q = 2: 1 * (1/3 - 1/2) / 4
    assert apf.repulsive_gain(2.0, c.k_small, c.d_small) == pytest.approx((1 / 3 - 1 / 2) / 4)
    # Eq. 14 potential at q = 1: 0.5 * 4 * (1 - 0.5)^2 = 0.5
    assert apf.repulsive_potential(1.0, c.k_large, c.d_large) == pytest.approx(0.5)
    assert apf.repulsive_potential(0.0, c.k_large, c.d_large) == pytest.approx(0.5)  # q clamped to Q_MIN = 1
    # Eq. 20: far 0.5 K q^2; near D K q - 0.5 K D^2, continuous at q = D
    assert apf.attractive_potential(10.0, c.k_target, c.d_target) == pytest.approx(0.5 * 0.02 * 100)
    assert apf.attractive_potential(1.0, c.k_target, c.d_target) == pytest.approx(3 * 0.02 - 0.5 * 0.02 * 9)
    assert apf.attractive_potential(3.0 - 1e-9, c.k_target, c.d_target) == pytest.approx(apf.attractive_potential(3.0, c.k_target, c.d_target))
    # Eq. 21 with the progress sign
    assert apf.attractive_gain(10.0, c.k_target, c.d_target) == pytest.approx(-0.2)
    assert apf.attractive_gain(1.0, c.k_target, c.d_target) == pytest.approx(-0.06)


def test_paper_fields_on_hand_made_map():
    w = corridor_world("paper")
    f, c = w.fields, apf.APF_PAPER
    assert (c.k_target, c.d_target) == (0.4, 1.0)
    # cell (2,0): large at (1,0) q=1; small at (2,1) q=1
    expect_static = c.alpha_large * -2.0 + c.alpha_small * (1 / 3 - 1)
    assert f.static[2, 0] == pytest.approx(expect_static)
    # target of rover 0 is mine 0 at (2,2): distance 2 >= D_t -> -K_t q (far); on the mine -K_t D_t
    assert f.target[0, 2, 0] == pytest.approx(c.alpha_target * -0.4 * 2)
    assert f.target[0, 2, 2] == pytest.approx(c.alpha_target * -0.4 * 1.0)
    # zone target from (0,0): nearest zone cell (2,4): dist sqrt(4+16)
    assert f.target[2, 0, 0] == pytest.approx(c.alpha_target * -0.4 * math.hypot(2, 4))
    # one cell of progress outweighs one adjacent large obstacle (the point of these K, D)
    assert c.alpha_target * c.k_target > -c.alpha_large * apf.repulsive_gain(1.0, c.k_large, c.d_large)
    # rover term: other rover at offset (0,1), q = 1: alpha_r * -2
    assert f.rover[4 + 0, 6 + 1] == pytest.approx(c.alpha_rover * -2.0)
    # first reward: rover 0 waits at (2,0); rover 1 at (0,6) is far: h = static + target
    res = w.step(Action.WAIT)
    assert res.reward == pytest.approx(-2.0 + expect_static + c.alpha_target * -0.4 * 2)


def test_rover_term_off_inside_zone():
    w = corridor_world("paper")
    w.positions[:] = [(3, 4), (3, 5)]  # both in the zone, adjacent
    assert w._rover_term(0) == 0.0
    w.positions[:] = [(1, 2), (1, 3)]  # adjacent outside the zone
    assert w._rover_term(0) == pytest.approx(apf.APF.alpha_rover * -2.0)


@pytest.mark.parametrize("seed", [3, 1001, 2002])
def test_potential_shaping_telescopes(seed):
    """Over any trajectory, sum_t gamma^t F_t = gamma^T Phi(s_T) - Phi(s_0)."""
    cfg = preset("paper", shaping="potential", shaping_gamma=0.97)
    none = World(cfg.with_(shaping="none"), generate(cfg, seed))
    w = World(cfg, none.map)
    rng = np.random.default_rng(seed)
    phi0, disc, g = w.potential(), 0.0, 1.0
    for _ in range(300):
        a = int(rng.integers(7))
        f = w.step(a).reward - none.step(a).reward
        disc += g * f
        g *= cfg.shaping_gamma
        if w.done:
            break
    assert disc == pytest.approx(g * w.potential() - phi0, abs=1e-9)


def test_potential_target_is_geodesic():
    """Behind a wall of large obstacles the geodesic potential differs from the straight-line one."""
    grid = np.zeros((7, 7), dtype=np.int8)
    grid[1:6, 3] = LARGE
    m = from_arrays(grid, starts=[(3, 0), (6, 6)], mines=[(3, 6), (0, 0)], blender=(6, 1))
    w = World(WorldConfig(height=7, width=7, n_small=0, n_large=5, shaping="potential"), m)
    c = apf.APF
    geo = 3 + 3 + 3 + 3  # (3,0)->(0,0)->... around the wall: BFS steps to (3,6)
    from worldsim.maps import bfs_distances
    assert bfs_distances(grid, [(3, 6)])[3, 0] == geo
    assert w.fields.target[0, 3, 0] == pytest.approx(-c.alpha_target * 0.5 * c.k_target * geo**2)


def test_replay_is_the_episode_played():
    """Evaluation, the report, launch and replay --verify re-simulate recorded actions instead of
    keeping states: the replay must reproduce the episode exactly and show each state its action met."""
    cfg, rng = preset("paper"), np.random.default_rng(3)
    played = World.from_seed(cfg, 1000)
    actions, turns = [], []
    while not played.done:
        turns.append(played.turn)
        actions.append(int(rng.integers(7)))
        played.step(actions[-1])
    world = replay(cfg, 1000, actions)
    assert world.metrics.key() == played.metrics.key() and world.done
    assert np.array_equal(np.stack(world.trajectory), np.stack(played.trajectory))
    fresh = World.from_seed(cfg, 1000)
    seen = [(a, turn, res.rover) for a, turn, res in replay_steps(fresh, actions + [4, 4], lambda w: w.turn)]
    assert seen == [(a, t, t) for a, t in zip(actions, turns)]  # and nothing after the episode's end
