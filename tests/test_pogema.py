"""The POGEMA adapter: our Map <-> POGEMA's instance, without pogema and through the real pogema.

pogema 1.4 pins gymnasium 0.28 and this package needs gymnasium >= 1.0, so the real round trip runs
in a separate interpreter: `.venv-pogema` at the repository root where it exists (docs/pogema.md),
else a throwaway venv with what docs/pogema.md installs there, from the package registry (once per session).
The benchmark's shipped POGEMA instances are checked here too, and played once through benchmarks/bench_pogema.py.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import subprocess
import sys
import venv
from pathlib import Path

import numpy as np
import pytest

from worldsim.config import WorldConfig
from worldsim.engine import Action, World
from worldsim.maps import SMALL, MapError, generate
from worldsim.pogema_adapter import (POGEMA_ACTION, POGEMA_MOVES, PogemaInstance, from_map, pogema_actions, to_map,
                                     world_config, zone_radius_for)

ROOT = Path(__file__).resolve().parents[1]
POGEMA_VENV = ("pogema==1.4.0", "numba", "msgpack", "tqdm", "pyyaml")  # docs/pogema.md's venv
BENCH_DATA = ROOT / "benchmarks" / "data" / "pogema"


def _reach_map(n: int, seed: int):
    cfg = WorldConfig(height=12, width=15, n_rovers=n, n_small=0, n_large=40, task="reach", zone_radius=1,
                      zone_capacity=n)
    return generate(cfg, seed)


def test_map_round_trips_through_plain_arrays():
    m = _reach_map(6, 3)
    inst = from_map(m)
    assert inst.obstacles.shape == (12, 15) and inst.n_agents == 6
    back = to_map(inst)
    assert np.array_equal(back.grid, m.grid) and np.array_equal(back.starts, m.starts)
    assert np.array_equal(back.mines, m.mines)
    assert from_map(back).same_as(inst)
    # the blender (inert in reach mode) lands on a free cell that is no start or target
    b = tuple(back.blender)
    assert back.grid[b] == 0 and b not in {tuple(p) for p in np.concatenate([m.starts, m.mines])}


def test_adapted_world_runs_the_reach_task():
    inst = PogemaInstance(np.zeros((4, 5), dtype=bool), [[0, 0], [3, 4]], [[0, 1], [3, 3]])
    m = to_map(inst)
    w = World(world_config(m, max_rounds=5), m)
    w.step(int(Action.RIGHT))  # rover 0 onto its target
    assert not w.done
    res = w.step(int(Action.LEFT))  # rover 1 onto its target: every rover on its own target ends it
    assert res.terminated and w.metrics.success


def test_refusals_name_the_problem():
    m = _reach_map(3, 1)
    grid = m.grid.copy()
    grid[tuple(m.blender)] = SMALL
    with pytest.raises(MapError, match="small obstacles"):
        from_map(type(m)(grid, m.starts, m.mines, m.blender))
    walled = PogemaInstance(np.array([[0, 1, 0], [0, 1, 0], [0, 1, 0]], dtype=bool), [[0, 0]], [[0, 2]])
    with pytest.raises(MapError, match="cannot reach"):
        to_map(walled)


def test_zone_radius_holds_the_fleet_and_actions_map_to_moves():
    for n in (1, 8, 9, 10, 64, 81, 82):
        r = zone_radius_for(n)
        assert (2 * r + 1) ** 2 >= n > (2 * r - 1) ** 2 or r == 0
    w = 7
    cur, nxt = [8, 8, 8, 8, 8], [1, 15, 7, 9, 8]
    acts = pogema_actions(cur, nxt, w)
    assert acts == [POGEMA_ACTION[a] for a in (Action.UP, Action.DOWN, Action.LEFT, Action.RIGHT, Action.WAIT)]
    for a, b, act in zip(cur, nxt, acts):
        dr, dc = POGEMA_MOVES[act]
        assert b == a + dr * w + dc
    with pytest.raises(ValueError, match="not one step apart"):
        pogema_actions([0], [2], w)


# ---- through the real pogema ----------------------------------------------------------------
# Runs in an interpreter that has pogema: POGEMA generates instances, the adapter turns each into our
# Map and back, and POGEMA poses the result again as a GridConfig: the same obstacles, starts and targets.
ROUND_TRIP = r"""
import numpy as np
from pogema import GridConfig, pogema_v0
from worldsim.pogema_adapter import POGEMA_MOVES, from_env, from_map, grid_config, pogema_actions, to_map

assert [tuple(m) for m in GridConfig().MOVES] == list(POGEMA_MOVES)
for n, seed in ((8, 0), (32, 1), (64, 2)):
    env = pogema_v0(GridConfig(size=20, density=0.3, num_agents=n, seed=seed, on_target="nothing",
                               max_episode_steps=128, obs_radius=5, collision_system="soft"))
    env.reset()
    inst = from_env(env)
    assert inst.n_agents == n and inst.obstacles.shape == (20, 20)
    m = to_map(inst)
    assert m.n_rovers == n and (m.grid == 2).sum() == inst.obstacles.sum()
    again = from_map(m)
    assert again.same_as(inst)
    env2 = pogema_v0(grid_config(again, on_target="nothing", max_episode_steps=128, collision_system="soft"))
    env2.reset()
    assert from_env(env2).same_as(inst), "POGEMA poses the adapted instance differently"
    # an adapted move is POGEMA's move: agent 0 steps to a free neighbour (or waits) in both envs
    r, c = (int(x) for x in inst.starts[0])
    free = [(r + dr, c + dc) for dr, dc in POGEMA_MOVES[1:] if 0 <= r + dr < 20 and 0 <= c + dc < 20
            and not inst.obstacles[r + dr, c + dc] and [r + dr, c + dc] not in inst.starts.tolist()]
    to = free[0] if free else (r, c)
    acts = pogema_actions([r * 20 + c] + [0] * (n - 1), [to[0] * 20 + to[1]] + [0] * (n - 1), 20)
    env2.step(acts)
    assert tuple(env2.unwrapped.get_agents_xy(ignore_borders=True)[0]) == to
print("round trip ok")
"""


def _run_with(python: str) -> None:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    out = subprocess.run([python, "-c", ROUND_TRIP], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and "round trip ok" in out.stdout, out.stdout + out.stderr


@pytest.fixture(scope="session")
def pogema_python(tmp_path_factory) -> str:
    """An interpreter with pogema: this one, the repository's .venv-pogema, or a fresh venv from the registry."""
    try:
        import pogema  # noqa: F401
        return sys.executable
    except ImportError:
        pass
    local = ROOT / ".venv-pogema" / "bin" / "python"
    if local.exists():
        return str(local)
    target = tmp_path_factory.mktemp("venv-pogema")
    venv.create(target, with_pip=True)
    python = str(target / "bin" / "python")
    pip = subprocess.run([python, "-m", "pip", "install", "-q", *POGEMA_VENV], capture_output=True, text=True,
                         timeout=240)
    if pip.returncode != 0:
        pytest.skip(f"could not install {' '.join(POGEMA_VENV)} from the package registry into a throwaway venv "
                    f"({pip.stderr.strip()[-300:]}); create .venv-pogema as docs/pogema.md says")
    return python


def test_real_pogema_instance_round_trips(pogema_python):
    _run_with(pogema_python)


def test_shipped_benchmark_data_is_the_pogema_benchmarks():
    """The copies in benchmarks/data/pogema hash as their README says (the files of shared/data/pogema)."""
    listed = dict(re.findall(r"^- (\S+) ([0-9a-f]{64})$", (BENCH_DATA / "README.md").read_text(), re.M))
    assert sorted(listed) == ["LICENSE", "published-random.json", "random-config.yaml", "random-maps.yaml"]
    for name, digest in listed.items():
        assert hashlib.sha256((BENCH_DATA / name).read_bytes()).hexdigest() == digest, name
    pub = json.loads((BENCH_DATA / "published-random.json").read_text())["results"]
    assert all(sorted(map(int, per)) == [8, 16, 24, 32, 48, 64] for per in pub.values()) and "LaCAM" in pub


def test_benchmark_plays_a_pogema_instance(pogema_python):
    """One shipped instance through the benchmark: LaCAM solves it, PIBT's planned moves are POGEMA's, the
    published figures stand beside ours, and a policy without joint_step is skipped, saying why."""
    cmd = [pogema_python, "benchmarks/bench_pogema.py", "--maps", "1", "--agents", "8",
           "--runners", "lacam,pibt,pogema-astar,policy:rainbow"]
    out = subprocess.run(cmd, cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    res = json.loads(out.stdout)["results"]["8"]
    assert res["ours"]["lacam"]["CSR"] == 1.0 and res["ours"]["pibt"]["refused_steps"] == 0
    assert res["ours"]["lacam"]["plan_soc"] <= res["ours"]["lacam"]["plan_soc_first"]  # refinement keeps the best
    assert set(res["SoC_over_published_LaCAM"]) == set(res["ours"])
    assert set(res["ours"]) == {"lacam", "pibt", "pogema-astar"} and res["published"]["LaCAM"]["instances"] == 128
    assert "policy:rainbow: skipped: a RainbowPolicy has no joint_step" in out.stderr
