"""learned-mapf: its window features, its CS-PIBT shield's joint steps, the shipped net through load_policy, and
the NumPy net against the torch net it was exported from."""
from __future__ import annotations

import numpy as np
import pytest

from policies.learned.mapf_features import CHANNELS, COST_SCALE, N_FEATURES, RADIUS, SIDE, UNREACHABLE, MapfFeatures
from policies.learned.mapf_policy import LearnedMapfPolicy, MapfNet
from policies.planners.lacam import uniform_costs
from policies.registry import load_policy
from policies.features.belief import cost_to_go
from worldsim.pogema_adapter import PogemaInstance, to_map, world_config

AREA = SIDE * SIDE


def window(x: np.ndarray, agent: int, channel: str) -> np.ndarray:
    k = CHANNELS.index(channel)
    return x[agent, k * AREA:(k + 1) * AREA].reshape(SIDE, SIDE)


def random_instance(rng: np.random.Generator, h: int, w: int, n: int, density: float) -> PogemaInstance:
    """A random map and n agents in one connected part, no two on a cell or a target, no target on a start
    (our Map's rule; POGEMA allows it)."""
    while True:
        obstacles = rng.random((h, w)) < density
        free = np.flatnonzero(~obstacles)
        d = cost_to_go(uniform_costs(obstacles), np.array([divmod(int(free[0]), w)]), 1).ravel()
        part = np.flatnonzero(np.isfinite(d))
        if len(part) >= 2 * n:
            break
    starts, targets = np.split(rng.choice(part, 2 * n, replace=False), 2)
    return PogemaInstance(obstacles, np.column_stack(np.divmod(starts, w)), np.column_stack(np.divmod(targets, w)))


def test_features_shape_and_what_an_agent_sees():
    obstacles = np.zeros((14, 14), dtype=bool)
    obstacles[3, 4] = True
    feats = MapfFeatures(obstacles, np.array([[0, 0], [13, 13], [2, 4]]))
    rc = np.array([[2, 2], [12, 12], [2, 3]])
    x = feats(rc)
    assert x.shape == (3, N_FEATURES) and x.dtype == np.float32
    cost = window(x, 0, "cost")
    assert cost[RADIUS, RADIUS] == 0.0
    assert cost[RADIUS - 1, RADIUS] == pytest.approx(-1 / COST_SCALE)  # up is one step closer to (0, 0)
    assert cost[RADIUS + 1, RADIUS] == pytest.approx(1 / COST_SCALE)
    obst = window(x, 0, "obstacle")
    assert obst[: RADIUS - 2].all() and (cost[: RADIUS - 2] == UNREACHABLE).all()  # rows above the map: off it
    assert obst[RADIUS + 1, RADIUS + 2] and cost[RADIUS + 1, RADIUS + 2] == UNREACHABLE  # the obstacle at (3, 4)
    agents = window(x, 0, "agent")
    assert agents[RADIUS, RADIUS + 1] == 1 and agents.sum() == 1  # agent 2 beside it; agent 1 out of sight


def test_features_see_only_the_window():
    feats = MapfFeatures(np.zeros((16, 16), dtype=bool), np.array([[0, 0], [15, 15], [1, 1]]))
    base = feats(np.array([[1, 2], [14, 14], [3, 3]]))
    far = feats(np.array([[1, 2], [14, 9], [3, 3]]))  # agent 1 moves, still out of agent 0's window
    assert np.array_equal(base[0], far[0])
    near = feats(np.array([[1, 2], [14, 14], [3, 4]]))  # agent 2 moves inside it: only the agent channel changes
    changed = np.flatnonzero(base[0] != near[0])
    assert changed.size == 2 and (changed // AREA == CHANNELS.index("agent")).all()


def random_net(path, rng: np.random.Generator) -> None:
    from policies.learned.train_mapf import Config, save_net
    sizes = [N_FEATURES, 32, 5]
    save_net(path, [rng.normal(0, 0.3, (a, b)) for a, b in zip(sizes[:-1], sizes[1:])],
             [rng.normal(0, 0.3, b) for b in sizes[1:]], Config(hidden=(32,)))


def play(policy, inst: PogemaInstance, steps: int) -> list[list[int]]:
    """Reset the policy on the instance and play; every joint step checked for a vertex or edge conflict."""
    m = to_map(inst)
    policy.reset(world_config(m, steps), m, 0)
    h, w = inst.obstacles.shape
    cur = [int(r) * w + int(c) for r, c in inst.starts]
    seen = [cur]
    for _ in range(steps):
        nxt = policy.joint_step(cur)
        assert len(set(nxt)) == len(nxt), "two agents on one cell"
        for a, (u, v) in enumerate(zip(cur, nxt)):
            (r0, c0), (r1, c1) = divmod(u, w), divmod(v, w)
            assert abs(r0 - r1) + abs(c0 - c1) <= 1 and not inst.obstacles[r1, c1]
        where = {u: a for a, u in enumerate(cur)}
        assert not any(where.get(v, a) != a and nxt[where[v]] == u for a, (u, v) in enumerate(zip(cur, nxt))), "swap"
        cur = nxt
        seen.append(cur)
    return seen


def test_shield_never_conflicts_whatever_the_net_says(tmp_path):
    rng = np.random.default_rng(3)
    random_net(tmp_path / "net.npz", rng)
    policy = LearnedMapfPolicy(tmp_path / "net.npz")
    for _ in range(3):
        play(policy, random_instance(rng, 12, 12, 40, 0.2), 40)
    assert 0.0 <= policy.joint_stats()["shield_share"] <= 1.0


def test_learned_mapf_plays_a_generated_instance():
    rng = np.random.default_rng(11)
    inst = random_instance(rng, 18, 18, 8, 0.15)
    policy = load_policy("learned-mapf")
    seen = play(policy, inst, 128)
    w = inst.obstacles.shape[1]
    goals = [int(r) * w + int(c) for r, c in inst.targets]
    assert goals in seen, "8 agents on an open 18x18 map should all be home at once within 128 steps"


def test_numpy_net_equals_the_torch_net(tmp_path):
    torch = pytest.importorskip("torch")
    from policies.learned.train_mapf import Config, build_net, export
    torch.manual_seed(0)
    net = build_net(Config())
    with torch.no_grad():
        for p in net.parameters():
            p.copy_(p.half().float())  # the shipped file is float16: compare the same weights
    export(net, tmp_path / "net.npz", Config())
    x = np.random.default_rng(0).normal(size=(64, N_FEATURES)).astype(np.float32)
    with torch.no_grad():
        want = net(torch.from_numpy(x)).numpy()
    assert np.allclose(MapfNet(tmp_path / "net.npz")(x), want, atol=1e-4)
