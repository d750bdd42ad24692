"""rainbow-fleet: its NumPy inference equals the training network on recorded observations of 2, 3, 16 and
64 rovers; a round's batched features equal each rover's own; other layouts are refused in one line; the
shipped network plays paper alone and large16 under its shield."""
from __future__ import annotations

import copy
import subprocess
import sys

import numpy as np
import pytest

from policies.features.ego import EgoTracker
from policies.learned.fleet_policy import FleetPolicy
from policies.registry import SHIPPED_DIR
from worldsim.config import preset
from worldsim.engine import World
from worldsim.maps import generate
from worldsim.observation import centralized_layout

torch = pytest.importorskip("torch")

from policies import checkpoint  # noqa: E402
from policies.learned.fleet import FleetConfig, train  # noqa: E402
from policies.learned.rainbow import RainbowNet, expected_q  # noqa: E402


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A real (small) DAgger run in two kinds of world, exported as the fleet would load it."""
    out = tmp_path_factory.mktemp("fleet")
    cfg = FleetConfig(worlds=("paper", "mid6"), envs=(16, 2), maps=(8, 2), total_decisions=3000, learning_starts=1000,
                      eval_every=10**9, eval_maps=2, dataset=5000, batch_size=64)
    train(cfg, out, progress=False)
    checkpoint.export(out / "last.pt", out / "fleet.npz")
    return out


def _recorded(policy: FleetPolicy, preset_name: str, decisions: int) -> list[np.ndarray]:
    """Observations of one episode start, played by the policy itself."""
    cfg = preset(preset_name)
    world = World(cfg, generate(cfg, 7000))
    policy.reset(cfg, None, 7000)
    obs, seen = world.observe(), []
    for _ in range(decisions):
        seen.append(obs.copy())
        world.step(policy.act(obs))
        obs = world.observe()
    return seen


@pytest.mark.parametrize("preset_name", ["paper", "paper3", "large16", "large64"])
def test_numpy_inference_equals_the_training_network(trained, preset_name):
    ck = checkpoint.load(trained / "last.pt")
    rc = ck["rainbow_config"]
    net = RainbowNet(ck["obs_size"], 7, tuple(rc["hidden"]), rc["atoms"], 0.0)
    net.load_state_dict(ck["state_dict"])
    net.eval()
    support = torch.linspace(rc["v_min"], rc["v_max"], rc["atoms"])
    policy = FleetPolicy(trained / "fleet.npz")
    cfg = preset(preset_name)
    observations = _recorded(policy, preset_name, 3 * cfg.n_rovers)
    tracker = EgoTracker(cfg, 1, layout="fleet")
    for k, obs in enumerate(observations):
        feats = tracker.features_all(obs) if k % cfg.n_rovers == 0 else tracker.features(obs[None])
        with torch.no_grad():
            want = expected_q(net(torch.from_numpy(feats)), support).numpy()
        np.testing.assert_allclose(policy.q_values(feats), want, rtol=1e-4, atol=1e-4)
        tracker.record_actions(obs[None], np.argmax(want[:1], 1))


@pytest.mark.parametrize("preset_name", ["paper3", "large16"])
def test_a_rounds_batched_features_equal_each_rovers_own(preset_name):
    """At a round's start, features_all's row i is the crop rover i would get deciding in that state."""
    cfg = preset(preset_name)
    turn = {name: sl for name, sl, _ in centralized_layout(cfg)}["turn"]
    world = World(cfg, generate(cfg, 7001))
    one, batched = EgoTracker(cfg, 1, layout="fleet"), EgoTracker(cfg, 1, layout="fleet")
    rng = np.random.default_rng(0)
    obs = world.observe()
    for _ in range(3):
        round_feats = batched.features_all(obs)
        for i in range(cfg.n_rovers):
            as_i = obs.copy()
            as_i[turn] = np.eye(cfg.n_rovers)[i]
            np.testing.assert_array_equal(copy.deepcopy(one).features(as_i[None])[0], round_feats[i])
        for _ in range(cfg.n_rovers):
            one.features(obs[None])
            a = np.array([rng.integers(5)])
            one.record_actions(obs[None], a)
            batched.record_actions(obs[None], a)
            world.step(int(a[0]))
            obs = world.observe()


def test_other_layouts_are_refused_in_one_line(tmp_path, trained):
    from policies.checkpoint import CheckpointError
    with pytest.raises(CheckpointError, match="fleet layout.*train-fleet"):
        FleetPolicy(SHIPPED_DIR / "rainbow_paper_e2e.npz")
    ck = checkpoint.load(trained / "fleet.npz")
    ck["rainbow_config"]["ego_radius"] = 5
    checkpoint.save_npz(tmp_path / "radius5.npz", ck)
    with pytest.raises(CheckpointError, match="crop radius 5"):
        FleetPolicy(tmp_path / "radius5.npz")
    res = subprocess.run([sys.executable, "-m", "lunarfleet.cli", "launch", "--policy", str(tmp_path / "radius5.npz"),
                          "--episodes", "1"], capture_output=True, text=True, timeout=60)
    assert res.returncode != 0 and "crop radius 5" in res.stderr and "Traceback" not in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


def _play(policy, preset_name: str, seed: int, **overrides):
    cfg = preset(preset_name, **overrides)
    world = World(cfg, generate(cfg, seed))
    policy.reset(cfg, None, seed)
    obs = world.observe()
    while not world.done:
        world.step(policy.act(obs))
        obs = world.observe()
    return world, policy.episode_stats()


def test_shipped_network_plays_paper_alone():
    policy = FleetPolicy(SHIPPED_DIR / "rainbow_fleet.npz")
    world, stats = _play(policy, "paper", 7002)
    assert world.metrics.success and world.metrics.crashes == 0
    assert stats == {}  # no shield on two rovers


def test_the_shield_never_lets_a_rover_crash_on_large16():
    """Every move the shield lets through is into a free cell; the fleet gets on (most rovers arrive within
    4,000 decisions, a sixth of an episode's limit); the share it changed is counted."""
    policy = FleetPolicy(SHIPPED_DIR / "rainbow_fleet.npz")
    world, stats = _play(policy, "large16", 7003, max_decisions=4000)
    assert world.metrics.crashes == 0 and world.metrics.blocked == 0
    assert world.arrived.sum() >= world.cfg.n_rovers // 2
    assert stats["shield_decisions"] == world.metrics.decisions and 0 < stats["shield_changed"] < world.metrics.decisions


def test_joint_step_plays_pogemas_simultaneous_moves_without_a_conflict():
    """On a reach-task instance (POGEMA's rules, no pogema needed) every round is legal for simultaneous moves —
    each rover stays or steps to a free neighbour, no two end on one cell, no two swap — and the fleet gets on."""
    from worldsim.pogema_adapter import PogemaInstance, to_map, world_config

    rng = np.random.default_rng(3)
    obstacles = rng.random((12, 12)) < 0.15
    free = np.argwhere(~obstacles)
    picks = rng.choice(len(free), 16, replace=False)
    m = to_map(PogemaInstance(obstacles, free[picks[:8]], free[picks[8:]], "test"))
    cfg = world_config(m, 64)
    policy = FleetPolicy(SHIPPED_DIR / "rainbow_fleet.npz")
    policy.reset(cfg, m, 0)
    w = cfg.width
    cur = [int(r) * w + int(c) for r, c in m.starts]
    goal = [int(r) * w + int(c) for r, c in m.mines]
    for _ in range(64):
        nxt = policy.joint_step(cur)
        assert len(set(nxt)) == len(nxt)
        for a, (c, v) in enumerate(zip(cur, nxt)):
            assert v == c or (abs(v - c) in (1, w) and not obstacles[divmod(v, w)]), (a, c, v)
            assert not (v != c and v in cur and nxt[cur.index(v)] == c), "a swap"
        cur = nxt
    assert sum(c == g for c, g in zip(cur, goal)) >= 6
    assert policy.episode_stats()["shield_decisions"] == 64 * 8


def test_a_decision_taken_on_stale_positions_is_replanned_at_the_next_turn():
    """On board, a rover that decided before every share came in (a stale decision) planned the round from
    a wrong position of another rover; at that rover's turn its true position replans the round, a legal move."""
    policy = FleetPolicy(SHIPPED_DIR / "rainbow_fleet.npz")
    cfg = preset("large16")
    world = World(cfg, generate(cfg, 7004))
    policy.reset(cfg, None, 7004)
    stale = world.observe().copy()
    pos = {name: sl for name, sl, _ in centralized_layout(cfg)}["rover_pos"]
    stale[pos.start + 2:pos.start + 4] = 0.0  # rover 1 where a rover that has no share of it puts it: cell (0, 0)
    world.step(policy.act(stale))
    a = policy.act(world.observe())  # rover 1's turn, from where it really is
    assert 0 <= a < 7
    world.step(a)
    assert world.metrics.crashes == 0
