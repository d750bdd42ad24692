"""The end-to-end policy's observation (policies.features.ego): the coordinator's one-row path equals the
trainer's vectorised path, and the crop shows what the rovers have seen of the real map."""
import numpy as np
import pytest

from policies.features.ego import EGO_CHANNELS, EGO_RADIUS, EGO_SCALARS, EgoTracker, ego_size, scalar_names
from policies.learned.vec import BatchVecWorlds
from worldsim.config import preset
from worldsim.observation import centralized_layout
from worldsim.engine import Action, World
from worldsim.maps import generate

SIDE = 2 * EGO_RADIUS + 1
AREA = SIDE * SIDE


@pytest.mark.parametrize("preset_name,layout", [("paper", "ego"), ("paper3", "ego"), ("paper", "fleet-stall")])
def test_one_row_path_equals_the_vectorised_path(preset_name, layout):
    """The fleet builds features one decision at a time, training 256 envs at once: along random
    episodes (rovers carry, meet and episodes reset) both give the same floats."""
    cfg = preset(preset_name, shaping="potential")
    n_envs = 6
    vec = BatchVecWorlds(cfg, list(range(100_000, 100_040)), n_envs, 0)
    batch, single = EgoTracker(cfg, n_envs, layout=layout), EgoTracker(cfg, n_envs, layout=layout)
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
    assert resets > 0 and want.shape == (n_envs, ego_size(layout=layout))


def test_stall_counts_grow_while_the_fleet_stands_still():
    """The fleet-stall layout's counts keep growing through a stand-off long after the visit count
    saturates, and the fleet's count restarts as soon as any rover moves."""
    cfg = preset("paper", shaping="potential")
    vec = BatchVecWorlds(cfg, [100_000], 1, 0)
    tracker = EgoTracker(cfg, 1, layout="fleet-stall")
    names = scalar_names("fleet-stall")
    at = {k: len(EGO_CHANNELS) * AREA + names.index(k) for k in ("visits_here", "visits_here_log", "fleet_still_log")}
    obs, rows = vec.observe(), []
    for _ in range(60):  # everyone waits
        rows.append(tracker.features(obs)[0])
        tracker.record_actions(obs, np.array([int(Action.WAIT)]))
        obs = vec.step(np.array([int(Action.WAIT)])).obs
    rows = np.array(rows)
    assert rows[-1, at["visits_here"]] == rows[20, at["visits_here"]] == 2.0  # saturated
    assert np.all(np.diff(rows[:, at["fleet_still_log"]]) > 0)
    assert rows[-1, at["visits_here_log"]] > rows[20, at["visits_here_log"]]
    pos = {name: sl for name, sl, _ in centralized_layout(cfg)}["rover_pos"]
    for a in (0, 1, 2, 3, 0, 1, 2, 3):  # try the moves until a rover changes cell
        tracker.record_actions(obs, np.array([a]))
        before, obs = obs, vec.step(np.array([a])).obs
        still = tracker.features(obs)[0][at["fleet_still_log"]]
        if (obs[0, pos] != before[0, pos]).any():
            assert still == 0.0
            break
        assert still > rows[-1, at["fleet_still_log"]]
    else:
        pytest.fail("no rover could move")
