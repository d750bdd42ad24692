"""Our planners and POGEMA's bundled baseline on the same POGEMA instances, POGEMA's rules judging (JSON out).

Instances are POGEMA's own random maps (GridConfig: size 20, density 0.3, one seed per instance) in its
MAPF mode as its benchmark sets it (on_target="nothing": success is every agent on its target at once;
collision_system="soft": simultaneous moves; max_episode_steps=128; obs_radius 5). Per instance:

  pogema-astar   POGEMA's BatchAStarAgent (partial observation: its own obs_radius window), stepping the env
  pibt           our PibtPolicy's joint rounds for simultaneous moves (full map), stepping the same env
  lacam          policies.planners.lacam (full map): one search, its plan replayed step by step in the same env
  cycling-pibt   our cycling World (one rover per decision) on the adapted instance, PibtPolicy, for reference

Success (CSR), ISR, sum of costs and makespan are POGEMA's metric wrappers' for the three env runs, and
the same definitions in rounds for the cycling world. Needs pogema, so run it in .venv-pogema:

    .venv-pogema/bin/python benchmarks/bench_pogema.py --out benchmarks/results/pogema.json
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from typing import Any, Callable

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from policies.planners.lacam import Lacam, LacamBudgetError, LacamParams  # noqa: E402
from policies.planners.pibt import PibtPolicy  # noqa: E402
from worldsim.engine import World  # noqa: E402
from worldsim.pogema_adapter import from_env, from_map, pogema_actions, to_map, world_config  # noqa: E402

try:
    from pogema import BatchAStarAgent, GridConfig, pogema_v0
except ImportError as e:  # the adapter's message says how to make the venv
    from worldsim.pogema_adapter import POGEMA_MISSING
    raise SystemExit(POGEMA_MISSING) from e

RUNNERS = ("pogema-astar", "pibt", "lacam", "cycling-pibt")


def make_env(n: int, seed: int, size: int, density: float, steps: int) -> Any:
    return pogema_v0(GridConfig(size=size, density=density, num_agents=n, seed=seed, on_target="nothing",
                                max_episode_steps=steps, obs_radius=5, collision_system="soft",
                                observation_type="MAPF"))


def cells(env: Any, w: int) -> list[int]:
    return [int(r) * w + int(c) for r, c in env.unwrapped.get_agents_xy(ignore_borders=True)]


def play(env: Any, obs: list, act: Callable[[list, list[int]], list[int]], w: int) -> dict:
    """Step the env to its end with act(obs, cells) -> actions; POGEMA's metrics and the deciding CPU time per step
    (CPU, not wall, time: the machine is shared, and POGEMA's own step is not counted)."""
    spent, steps = 0.0, 0
    while True:
        t = time.process_time()
        actions = act(obs, cells(env, w))
        spent += time.process_time() - t
        obs, _, term, trunc, infos = env.step(actions)
        steps += 1
        if all(term) or all(trunc):
            m = infos[0]["metrics"]
            return {"success": m["CSR"], "isr": m["ISR"], "soc": m["SoC"], "makespan": m["makespan"],
                    "ms_per_step": 1e3 * spent / steps}


def run_astar(env: Any, obs: list, w: int) -> dict:
    agent = BatchAStarAgent()
    return play(env, obs, lambda o, _: agent.act(o), w)


def run_pibt(env: Any, obs: list, w: int, seed: int) -> dict:
    """PibtPolicy's own joint round (its priorities, stall yielding and costs) with first=None: simultaneous."""
    m = to_map(from_env(env))
    cfg = world_config(m, env.grid_config.max_episode_steps)
    policy = PibtPolicy()
    policy.reset(cfg, m, seed)
    off_plan = [0]
    planned: list[list[int]] = []

    def act(_: list, cur: list[int]) -> list[int]:
        if planned and cur != planned[-1]:
            off_plan[0] += 1  # POGEMA refused a move we planned
        planned.append(policy.joint_step(cur))
        return pogema_actions(cur, planned[-1], w)

    return {**play(env, obs, act, w), "refused_steps": off_plan[0]}


def run_lacam(env: Any, obs: list, w: int, seed: int, time_limit_s: float) -> dict:
    """Search once, then replay; the search time is spread over the steps played (and given whole)."""
    inst = from_env(env)
    t = time.process_time()
    try:
        res = Lacam(inst.obstacles, inst.starts, inst.targets, LacamParams(time_limit_s=time_limit_s, seed=seed)).solve()
        plan, note = res.configs, None
    except LacamBudgetError as e:
        plan, note = None, str(e)
    search_s = time.process_time() - t
    if plan is None:  # no plan in budget: everyone waits, and POGEMA scores that
        plan = [tuple(cells(env, w))]
    k = [0]

    def act(_: list, cur: list[int]) -> list[int]:
        i = min(k[0] + 1, len(plan) - 1)
        k[0] += 1
        return pogema_actions(cur, list(plan[i]), w)

    out = play(env, obs, act, w)
    out["ms_per_step"] += 1e3 * search_s / max(k[0], 1)
    out.update(search_s=search_s, **({"failed": note} if note else {}))
    return out


def run_cycling(env: Any, seed: int) -> dict:
    """The adapted instance in our cycling World (N decisions a round), PibtPolicy, POGEMA's metrics in rounds."""
    m = to_map(from_env(env))
    assert from_map(m).same_as(from_env(env)), "the adapter did not round-trip this instance"
    cfg = world_config(m, env.grid_config.max_episode_steps)
    world, policy = World(cfg, m), PibtPolicy()
    policy.reset(cfg, m, seed)
    spent = 0.0
    while not world.done:
        obs = world.observe()
        t = time.process_time()
        a = policy.act(obs)
        spent += time.process_time() - t
        world.step(a)
    n = cfg.n_rovers
    traj = np.stack(world.trajectory)  # positions after each decision, the start first
    on_goal = np.all(traj == m.mines[None], axis=2)  # (decisions + 1, N)
    rounds = -(-world.t // n)
    arrival = []  # the round from which each rover stays on its target (all rounds if it is off it at the end)
    for i in range(n):
        off = np.flatnonzero(~on_goal[:, i])
        k = int(off[-1]) + 1 if off.size else 0
        arrival.append(max(-(-k // n), 1) if k < len(traj) else rounds)
    return {"success": float(world.metrics.success), "isr": float(on_goal[-1].mean()),
            "soc": int(sum(arrival)), "makespan": int(max(arrival)),
            "ms_per_step": 1e3 * spent / max(rounds, 1)}


def pogema_summary(rows: list[dict]) -> dict:
    keys = ("success", "isr", "soc", "makespan", "ms_per_step")
    out: dict[str, Any] = {"instances": len(rows)}
    out.update({k: float(np.mean([r[k] for r in rows])) for k in keys})
    solved = [r for r in rows if r["success"] == 1.0]
    out["soc_solved"] = float(np.mean([r["soc"] for r in solved])) if solved else None
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agents", default="8,16,32,64", help="agent counts, comma-separated (default 8,16,32,64)")
    ap.add_argument("--seeds", type=int, default=10, help="instances per agent count: POGEMA seeds 0..SEEDS-1")
    ap.add_argument("--size", type=int, default=20, help="map side (default 20)")
    ap.add_argument("--density", type=float, default=0.3, help="obstacle density (default 0.3)")
    ap.add_argument("--steps", type=int, default=128, help="max_episode_steps (POGEMA's MAPF benchmark: 128)")
    ap.add_argument("--lacam-time", type=float, default=10.0, help="LaCAM search limit per instance, CPU s (default 10)")
    ap.add_argument("--runners", default=",".join(RUNNERS), help=f"subset of {','.join(RUNNERS)}")
    ap.add_argument("--out", help="write the JSON here as well")
    args = ap.parse_args()
    agents = [int(x) for x in args.agents.split(",")]
    runners = [r for r in args.runners.split(",") if r]
    unknown = set(runners) - set(RUNNERS)
    if unknown:
        ap.error(f"unknown runners {sorted(unknown)}: choose from {RUNNERS}")
    rows: dict[str, dict[int, list[dict]]] = {r: {n: [] for n in agents} for r in runners}
    t0 = time.time()
    warm = make_env(2, 0, args.size, args.density, args.steps)  # numba compiles the cost-to-go kernel once
    warm.reset()
    run_cycling(warm, 0)
    jobs = [(n, s) for n in agents for s in range(args.seeds)]
    for n, seed in tqdm(jobs, desc="instances", file=sys.stderr):
        for r in runners:
            env = make_env(n, seed, args.size, args.density, args.steps)
            obs, _ = env.reset()
            w = env.unwrapped.get_obstacles(ignore_borders=True).shape[1]
            if r == "pogema-astar":
                row = run_astar(env, obs, w)
            elif r == "pibt":
                row = run_pibt(env, obs, w, seed)
            elif r == "lacam":
                row = run_lacam(env, obs, w, seed, args.lacam_time)
            else:
                row = run_cycling(env, seed)
            rows[r][n].append({"seed": seed, **row})
    import pogema
    result = {
        "instances": {"generator": "pogema GridConfig", "size": args.size, "density": args.density,
                      "on_target": "nothing", "collision_system": "soft", "obs_radius": 5,
                      "max_episode_steps": args.steps, "seeds": list(range(args.seeds)), "agents": agents},
        "lacam_time_limit_s": args.lacam_time,
        "summary": {r: {str(n): pogema_summary(rows[r][n]) for n in agents} for r in runners},
        "rows": {r: {str(n): rows[r][n] for n in agents} for r in runners},
        "machine": {"python": platform.python_version(), "pogema": pogema.__version__, "cpus": os.cpu_count(),
                    "loadavg_1m": os.getloadavg()[0]},
        "wall_s": time.time() - t0,
    }
    text = json.dumps(result, indent=1)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
