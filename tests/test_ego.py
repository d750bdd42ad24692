"""The end-to-end policy's observation (policies.features.ego): the coordinator's one-row path equals the
trainer's vectorised path, and the crop shows what the rovers have seen of the real map."""
import numpy as np
import pytest

from policies.features.ego import EGO_CHANNELS, EGO_RADIUS, EGO_SCALARS, EgoTracker, ego_size
from policies.learned.vec import BatchVecWorlds
from worldsim.config import preset
from worldsim.engine import World
from worldsim.maps import generate

SIDE = 2 * EGO_RADIUS + 1
AREA = SIDE * SIDE


@pytest.mark.parametrize("preset_name", ["paper", "paper3"])
def test_one_row_path_equals_the_vectorised_path(preset_name):
    """The fleet builds features one decision at a time, training 256 envs at once: along random
    episodes (rovers carry, meet and episodes reset) both give the same floats."""
    cfg = preset(preset_name, shaping="potential")
    n_envs = 6
    vec = BatchVecWorlds(cfg, list(range(100_000, 100_040)), n_envs, 0)
    batch, single = EgoTracker(cfg, n_envs), EgoTracker(cfg, n_envs)
    rng = np.random.default_rng(0)
    obs = vec.observe()
    resets = 0
    for _ in range(1500):
        want = batch.features(obs)
        got = np.concatenate([single.features(obs[e:e + 1], np.array([e])) for e in range(n_envs)])
        np.testing.assert_array_equal(got, want)
        a = rng.integers(0, 7, size=n_envs)
        batch.record_actions(obs, a)
        single.record_actions(obs, a)
        st = vec.step(a)
        done = np.flatnonzero(st.terminated | st.truncated)
        batch.reset(done)
        single.reset(done)
        resets += len(done)
        obs = st.obs
    assert resets > 0 and want.shape == (n_envs, ego_size())


def test_crop_shows_the_seen_map_and_the_target():
    """Terrain in the crop equals the true map wherever a rover has seen it, unknown elsewhere;
    the target channel marks the acting rover's mine; the layout does not depend on N."""
    cfg = preset("paper")
    world = World(cfg, generate(cfg, 1000))
    tracker = EgoTracker(cfg, 1)
    seen = np.zeros(world.map.grid.shape, dtype=bool)
    r = cfg.vision_radius
    rng = np.random.default_rng(1)
    for _ in range(40):
        for j in range(cfg.n_rovers):
            pr, pc = world.positions[j]
            seen[max(pr - r, 0):pr + r + 1, max(pc - r, 0):pc + r + 1] = True
        f = tracker.features(world.observe()[None])[0]
        grid = f[:7 * AREA].reshape(7, SIDE, SIDE)
        i = world.turn
        me = world.positions[i]
        for a in range(SIDE):
            for c in range(SIDE):
                y, x = me[0] + a - EGO_RADIUS, me[1] + c - EGO_RADIUS
                if not (0 <= y < cfg.height and 0 <= x < cfg.width):
                    assert grid[EGO_CHANNELS.index("off_map"), a, c] == 1
                elif seen[y, x]:
                    assert grid[EGO_CHANNELS.index("large"), a, c] == (world.map.grid[y, x] == 2)
                    assert grid[EGO_CHANNELS.index("small"), a, c] == (world.map.grid[y, x] == 1)
                else:
                    assert grid[EGO_CHANNELS.index("unknown"), a, c] == 1
        mine = world.map.mines[i] - me + EGO_RADIUS
        if not world.carrying[i] and (0 <= mine).all() and (mine < SIDE).all():
            assert grid[EGO_CHANNELS.index("target"), mine[0], mine[1]] == 1
        assert f[7 * AREA + EGO_SCALARS.index("target_dr")] == pytest.approx(
            (world.map.mines[i][0] - me[0]) / cfg.height if not world.carrying[i] else (world.map.blender[0] - me[0]) / cfg.height)
        a = int(rng.integers(0, 4))
        tracker.record_actions(world.observe()[None], np.array([a]))
        world.step(a)
    assert ego_size() == EgoTracker(preset("paper3"), 1).obs_size
