"""The batch engine and the scalar engine agree bit for bit (SPEC §7: the batch engine is for training,
the scalar one reads like the rules; training is only worth anything if both are the same world).

Every env of a BatchWorld is shadowed by an engine.World on the same map and driven with the same
actions — a full-map controller (greedy descent of BFS distances, like policies/planners/bfs.py but cheap
enough to call thousands of times) mixed with random actions and a rover that chases the others,
so that collect, zone entry, mix, crashes, blocked moves, waits, invalid actions and truncation all
happen — and after every decision states, rewards (==), done flags, observations, visions and
metrics must be equal.
"""
from __future__ import annotations

import copy
from collections import Counter

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from worldsim.batch import BatchWorld, MapPool, episode_metrics
from worldsim.config import WorldConfig, preset
from worldsim.engine import MOVE_DELTAS, N_ACTIONS, Action, Event, InvalidActionError, World
from worldsim.maps import LARGE, bfs_distances
from worldsim.observation import flatten


def distance_fields(w: World) -> list[np.ndarray]:
    """BFS distances to mine i (index i) and to the free zone cells (index N)."""
    m = w.map
    zone = [tuple(p) for p in np.argwhere(m.zone_mask() & (m.grid != LARGE))]
    return [bfs_distances(m.grid, [tuple(p)]) for p in m.mines] + [bfs_distances(m.grid, zone)]


def descend(w: World, dist: list[np.ndarray]) -> int:
    """Collect, mix or wait when that is right, else a free move down the distance field to the target."""
    i = w.turn
    here = w.positions[i]
    if not w.carrying[i]:
        if (here == w.map.mines[i]).all():
            return int(Action.COLLECT)
        d = dist[i]
    else:
        if w.carrying.all() and all(w.zone[tuple(p)] for p in w.positions):
            return int(Action.MIX)
        if w.zone[tuple(here)]:
            return int(Action.WAIT)
        d = dist[-1]
    others = {tuple(p) for j, p in enumerate(w.positions) if j != i}
    for a in range(4):
        r, c = here + MOVE_DELTAS[a]
        if 0 <= r < d.shape[0] and 0 <= c < d.shape[1] and 0 <= d[r, c] < d[tuple(here)] and (r, c) not in others:
            return a
    return int(Action.WAIT)


def chase(w: World) -> int:
    """A move toward the nearest other rover: crashes into it once adjacent."""
    i = w.turn
    others = [p for j, p in enumerate(w.positions) if j != i]
    if not others:
        return int(Action.WAIT)
    d = min(others, key=lambda p: int(np.abs(p - w.positions[i]).sum())) - w.positions[i]
    if abs(d[0]) >= abs(d[1]):
        return int(Action.DOWN if d[0] > 0 else Action.UP)
    return int(Action.RIGHT if d[1] > 0 else Action.LEFT)


def drive(cfg: WorldConfig, map_seeds: list[int], eps: list[float], seed: int, decisions: int,
          chasers: int = 0) -> Counter:
    """Run both engines side by side, assert agreement after every decision; return what happened.

    Env b takes a random action with probability eps[b], else the `descend` controller's; the
    first `chasers` envs use `chase` instead.
    """
    pool = MapPool.generate(cfg, map_seeds)
    n_envs = len(eps)
    batch = BatchWorld(pool, n_envs, seed=seed)
    rng = np.random.default_rng(seed)
    fields: dict[int, list[np.ndarray]] = {}
    worlds: list[World] = []

    def start(b: int) -> None:
        m = int(batch.map_ids[b])
        w = World(cfg, pool.maps[m])
        fields.setdefault(m, distance_fields(w))
        if b < len(worlds):
            worlds[b] = w
        else:
            worlds.append(w)

    for b in range(n_envs):
        start(b)
    seen: Counter = Counter()
    for _ in range(decisions):
        obs = batch.observe()
        visions = batch.visions()
        actions = np.zeros(n_envs, dtype=np.int64)
        for b, w in enumerate(worlds):
            o = w.observe()
            assert o.dtype == obs.dtype == np.float32
            assert np.array_equal(o, obs[b])
            assert np.array_equal(o, flatten(w.visions(), w.positions, w.map.blender, w.map.mines, w.carrying,
                                             w.turn, w.map.shape))
            assert np.array_equal(visions[b], w.visions())
            if rng.random() < eps[b]:
                actions[b] = rng.integers(N_ACTIONS)
            else:
                actions[b] = chase(w) if b < chasers else descend(w, fields[int(batch.map_ids[b])])
        rewards, terminated, truncated, info = batch.step(actions)
        assert rewards.dtype == np.float64
        finished = dict(zip(info["env_ids"].tolist(), episode_metrics(info["metrics"])))
        assert set(finished) == set(np.flatnonzero(terminated | truncated).tolist())
        for b in range(n_envs):
            w = worlds[b]
            res = w.step(int(actions[b]))
            seen[res.event] += 1
            seen["entered_zone"] += res.entered_zone
            assert res.reward == rewards[b]
            assert (res.terminated, res.truncated) == (terminated[b], truncated[b])
            if w.done:
                seen["success" if w.metrics.success else "truncated"] += 1
                assert finished[b] == w.metrics
                k = info["env_ids"].tolist().index(b)
                assert info["map_ids"][k] == pool.maps.index(w.map)
                assert np.array_equal(info["final_obs"][k], w.observe())
                start(b)
                w = worlds[b]
            assert np.array_equal(batch.positions[b], w.positions)
            assert np.array_equal(batch.carrying[b], w.carrying)
            assert np.array_equal(batch.arrived[b], w.arrived)
            assert (batch.turn[b], batch.t[b]) == (w.turn, w.t)
            running = {name: v[b].item() for name, v in batch.metrics.items()}
            assert running == w.metrics.__dict__
    return seen


@pytest.mark.parametrize("preset_name", ["paper", "paper3"])
@pytest.mark.parametrize("mode", ["paper", "potential", "none"])
def test_engines_agree(preset_name: str, mode: str) -> None:
    seen = drive(preset(preset_name, shaping=mode, max_decisions=120), map_seeds=list(range(300, 308)),
                 eps=[0.3, 0.0, 0.0, 0.05, 0.1, 0.2, 0.5, 1.0], seed=7, decisions=400, chasers=1)
    for event in Event:
        assert seen[event] > 0, f"no {event.name} happened: the test would not check it"
    assert seen["success"] > 0 and seen["truncated"] > 0 and seen["entered_zone"] > 0


@settings(max_examples=8, deadline=None)
@given(preset_name=st.sampled_from(["paper", "paper3"]), mode=st.sampled_from(["paper", "potential", "none"]),
       first_map=st.integers(0, 10_000), seed=st.integers(0, 2**31 - 1),
       eps=st.lists(st.sampled_from([0.0, 0.1, 0.3, 1.0]), min_size=1, max_size=4),
       max_decisions=st.integers(1, 90))
def test_engines_agree_property(preset_name: str, mode: str, first_map: int, seed: int, eps: list[float],
                                max_decisions: int) -> None:
    drive(preset(preset_name, shaping=mode, max_decisions=max_decisions),
          map_seeds=[first_map, first_map + 1, first_map + 2], eps=eps, seed=seed, decisions=120, chasers=seed % 2)


@pytest.mark.parametrize("cfg", [
    WorldConfig(height=9, width=14, n_rovers=1, zone_capacity=1, n_small=20, n_large=8, vision_radius=2,
                shaping="potential", max_decisions=60),
    WorldConfig(height=16, width=11, n_rovers=4, zone_capacity=9, n_small=25, n_large=10, vision_radius=6,
                zone_radius=1, shaping="paper", max_decisions=150),
    WorldConfig(height=24, width=24, n_rovers=3, zone_capacity=3, zone_radius=2, vision_radius=3, shaping="potential",
                shaping_gamma=0.9, max_decisions=200),
], ids=["1-rover-9x14-r2", "4-rovers-16x11-r6", "3-rovers-zone2"])
def test_engines_agree_other_configs(cfg: WorldConfig) -> None:
    drive(cfg, map_seeds=[1, 2, 3], eps=[0.3, 0.0, 0.1, 1.0], seed=3, decisions=150, chasers=1)


def test_reset_on_given_maps_and_schedule() -> None:
    cfg = preset("paper")
    pool = MapPool.generate(cfg, [11, 12, 13])
    batch = BatchWorld(pool, 4, schedule=[2, 0])
    assert batch.map_ids.tolist() == [2, 0, 2, 0]
    batch.step(np.full(4, 1))
    batch.reset([3, 1], map_ids=[1, 2])
    assert batch.map_ids.tolist() == [2, 2, 2, 1]
    for b, m in enumerate(batch.map_ids):
        w = World(cfg, pool.maps[m])
        if b in (1, 3):
            assert np.array_equal(batch.observe()[b], w.observe())
            assert batch.t[b] == 0 and batch.turn[b] == 0


@pytest.mark.parametrize("bad", [[0, 7], [-1, 0], [0.0, 1.0], [0], [[0, 1]]])
def test_invalid_actions_raise(bad: list) -> None:
    cfg = preset("paper")
    batch = BatchWorld(MapPool.generate(cfg, [5]), 2)
    before = batch.observe().copy(), batch.positions.copy(), batch.t.copy()
    with pytest.raises(InvalidActionError):
        batch.step(np.array(bad))
    assert np.array_equal(batch.observe(), before[0]) and np.array_equal(batch.positions, before[1])
    assert np.array_equal(batch.t, before[2])
    world = World(cfg, batch.pool.maps[0])
    for a in (7, -1, 1.0, "up"):
        with pytest.raises(InvalidActionError):
            world.step(a)  # type: ignore[arg-type]
    assert world.t == 0


def test_copied_batch_world_runs_on_identically() -> None:
    batch = BatchWorld(MapPool.generate(preset("paper"), [21, 22]), 8, seed=2)
    rng = np.random.default_rng(2)
    for _ in range(30):
        batch.step(rng.integers(N_ACTIONS, size=8))
    twin = copy.deepcopy(batch)
    for _ in range(200):
        actions = rng.integers(N_ACTIONS, size=8)
        (r1, te1, tr1, _), (r2, te2, tr2, _) = batch.step(actions), twin.step(actions)
        assert np.array_equal(r1, r2) and np.array_equal(te1, te2) and np.array_equal(tr1, tr2)
        assert np.array_equal(batch.observe(), twin.observe()) and np.array_equal(batch.positions, twin.positions)
