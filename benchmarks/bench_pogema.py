"""Our planners on the POGEMA benchmark's own random-map instances, under POGEMA's rules and metrics, beside the
results published for the same instances (JSON out).

Instances: benchmarks/data/pogema, copies of the POGEMA benchmark's files: the 128 maps of random-maps.yaml
(validation-random-seed-000 ... -127, about 20x20) x the agent counts of random-config.yaml (8, 16, 24, 32, 48, 64),
each posed as random-config.yaml poses it, GridConfig(map=..., num_agents=n, seed=0, max_episode_steps=128,
on_target="nothing", collision_system="soft", observation_type="MAPF"): success is every agent on its target at
once, all agents move at once. CSR, ISR, SoC and makespan are POGEMA's own metric wrappers' (SoC counts 128 for
an agent off its target at the end, as in the published figures), so the means stand beside
published-random.json's, which the output quotes per agent count (LaCAM, SCRIMP, DCC, MAMBA, QMIX, ...), with
SoC_lower_bound: the mean sum of shortest paths, below which no solver's SoC can be.

Runners (--runners, comma-separated):
  lacam          policies.planners.lacam on the full map: one search, refined for --lacam-refine CPU s
                 (policies.planners.lacam_refine, LaCAM*'s anytime improvement), its plan replayed step by step
  pibt           PibtPolicy's joint rounds for simultaneous moves, full map (the same as policy:pibt)
  pogema-astar   POGEMA's bundled BatchAStarAgent, on its own 11x11 window
  policy:SPEC    any policy policies.registry.load_policy(SPEC) gives that offers
                 joint_step(cur_cells: list[int]) -> list[int] (flat cells r*W+c, one simultaneous step);
                 reset first with the adapted instance's WorldConfig and Map; skipped, saying so, without it

ms_per_step is the CPU time spent deciding per step (not POGEMA's own step; CPU, not wall, as the machine is
shared). The JSON goes to stdout (and --out), a progress bar to stderr. Needs pogema, so run it in .venv-pogema
(docs/pogema.md):

    .venv-pogema/bin/python benchmarks/bench_pogema.py --out benchmarks/results/pogema.json
    .venv-pogema/bin/python benchmarks/bench_pogema.py --maps 8 --agents 8,64 --runners lacam,policy:pibt
"""
from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import yaml  # noqa: E402
from tqdm import tqdm  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # benchmarks.machine, and the project when it is not installed
from benchmarks.machine import machine, print_and_save  # noqa: E402
from policies.features.belief import cost_to_go  # noqa: E402
from policies.planners.lacam import Lacam, LacamBudgetError, LacamParams, uniform_costs  # noqa: E402
from policies.planners.lacam_refine import RefineParams, refine  # noqa: E402
from policies.registry import check_fits, load_policy  # noqa: E402
from worldsim.pogema_adapter import PogemaInstance, from_env, pogema_actions, to_map, world_config  # noqa: E402

try:
    import pogema
    from pogema import BatchAStarAgent, GridConfig, pogema_v0
except ImportError as e:  # the adapter's message says how to make the venv
    from worldsim.pogema_adapter import POGEMA_MISSING
    raise SystemExit(POGEMA_MISSING) from e

DATA = ROOT / "benchmarks" / "data" / "pogema"
BUILTIN_RUNNERS = ("lacam", "pibt", "pogema-astar")
METRICS = ("CSR", "ISR", "SoC", "makespan", "ms_per_step")
JOINT_STATS = ("argmax_share", "shield_share")  # a learned policy's moves other than its argmax / its first choice
Act = Callable[[list, list[int]], list[int]]  # (POGEMA's observations, every agent's flat cell) -> actions


@dataclass(frozen=True)
class Suite:
    """The benchmark as random-config.yaml states it: the maps in its order, the agent counts, the env options."""

    maps: dict[str, str]
    agents: list[int]
    env: dict[str, Any]

    def grid_config(self, name: str, n: int) -> Any:
        return GridConfig(map=self.maps[name], num_agents=n, **self.env)


def load_suite(data: Path = DATA) -> Suite:
    cfg = yaml.safe_load((data / "random-config.yaml").read_text())["environment"]
    maps = yaml.safe_load((data / "random-maps.yaml").read_text())
    order = cfg["map_name"]["grid_search"]
    env = {k: cfg[k] for k in ("seed", "max_episode_steps", "on_target", "collision_system", "observation_type")}
    return Suite({name: maps[name] for name in order}, list(cfg["num_agents"]["grid_search"]), env)


def published(data: Path = DATA) -> dict[str, dict[str, dict]]:
    """Solver -> agent count (str) -> {instances, CSR, SoC}, as published for these instances."""
    return json.loads((data / "published-random.json").read_text())["results"]


def soc_lower_bound(inst: PogemaInstance) -> int:
    """Every agent's shortest path summed as POGEMA counts SoC (an agent on its target costs 1): no plan costs
    less, so it shows how far a SoC is from optimal."""
    cost = uniform_costs(inst.obstacles)
    return int(sum(max(cost_to_go(cost, t[None], 1)[tuple(s)], 1) for s, t in zip(inst.starts, inst.targets)))


def lower_bounds(suite: Suite, names: list[str], agents: list[int]) -> dict[int, float]:
    """Agent count -> the mean SoC lower bound over the instances played."""
    def bound(name: str, n: int) -> int:
        env = pogema_v0(suite.grid_config(name, n))
        env.reset()
        return soc_lower_bound(from_env(env))
    return {n: float(np.mean([bound(name, n) for name in names])) for n in agents}


def cells(env: Any, w: int) -> list[int]:
    return [int(r) * w + int(c) for r, c in env.unwrapped.get_agents_xy(ignore_borders=True)]


def width(env: Any) -> int:
    return env.unwrapped.get_obstacles(ignore_borders=True).shape[1]


def play(env: Any, obs: list, act: Act) -> dict:
    """Step the env to its end with act; POGEMA's metrics and the CPU time per step spent in act."""
    w, spent, steps = width(env), 0.0, 0
    while True:
        t = time.process_time()
        actions = act(obs, cells(env, w))
        spent += time.process_time() - t
        obs, _, term, trunc, infos = env.step(actions)
        steps += 1
        if all(term) or all(trunc):
            m = infos[0]["metrics"]
            return {"CSR": m["CSR"], "ISR": m["ISR"], "SoC": m["SoC"], "makespan": m["makespan"],
                    "ms_per_step": 1e3 * spent / steps}


def run_astar(env: Any, obs: list) -> dict:
    agent = BatchAStarAgent()
    return play(env, obs, lambda o, _: agent.act(o))


def run_lacam(env: Any, obs: list, time_limit_s: float, refine_s: float) -> dict:
    """Search once, refine the plan for refine_s CPU s (none at 0), then replay; the search and refinement CPU time
    is spread over the steps played. A search over its budget leaves every agent waiting, which POGEMA scores as
    the failure it is. plan_soc_first / plan_soc: the plan's sum of costs before and after refinement."""
    inst, w = from_env(env), width(env)
    t = time.process_time()
    extra: dict[str, Any] = {}
    try:
        lacam = Lacam(inst.obstacles, inst.starts, inst.targets, LacamParams(time_limit_s=time_limit_s))
        plan = lacam.solve().configs
        if plan:
            extra["search_s"] = time.process_time() - t
            if refine_s > 0:
                res = refine(inst.obstacles, plan, lacam.goals, lacam.pibt.dist, RefineParams(time_limit_s=refine_s))
                plan, extra["plan_soc_first"], extra["plan_soc"] = res.configs, res.soc_first, res.soc
        else:
            extra["failed"] = "no solution"
    except LacamBudgetError as e:
        plan, extra["failed"] = None, str(e)
    spent_s = time.process_time() - t
    plan = plan or [tuple(cells(env, w))]
    k = [0]

    def act(_: list, cur: list[int]) -> list[int]:
        k[0] += 1
        return pogema_actions(cur, list(plan[min(k[0], len(plan) - 1)]), w)

    out = play(env, obs, act)
    out["ms_per_step"] += 1e3 * spent_s / k[0]
    return {**out, "search_s": extra.pop("search_s", spent_s), "planner_s": spent_s, **extra}


def run_joint(env: Any, obs: list, policy: Any, spec: str) -> dict:
    """A joint_step policy on the adapted instance, full map; counts the steps where POGEMA did not make the
    moves it planned (a planner for POGEMA's rules has none)."""
    m, w = to_map(from_env(env)), width(env)
    cfg = world_config(m, env.grid_config.max_episode_steps)
    check_fits(policy, spec, cfg)
    policy.reset(cfg, m, env.grid_config.seed)
    planned: list[list[int]] = []
    refused = [0]

    def act(_: list, cur: list[int]) -> list[int]:
        refused[0] += bool(planned) and cur != planned[-1]
        planned.append(list(policy.joint_step(cur)))
        return pogema_actions(cur, planned[-1], w)

    out = {**play(env, obs, act), "refused_steps": refused[0]}
    stats = getattr(policy, "joint_stats", None)  # e.g. the share of moves a learned policy's shield changed
    return {**out, **(stats() if callable(stats) else {})}


Runner = Callable[[Any, list], dict]  # (a reset env, its first observations) -> one row


def make_runner(name: str, lacam_time_s: float, lacam_refine_s: float) -> Runner | str:
    """The runner a --runners name gives, or why it is skipped; ValueError for a policy load_policy refuses."""
    if name == "lacam":
        return lambda env, obs: run_lacam(env, obs, lacam_time_s, lacam_refine_s)
    if name == "pogema-astar":
        return run_astar
    spec = "pibt" if name == "pibt" else name.removeprefix("policy:")
    policy = load_policy(spec)
    if not callable(getattr(policy, "joint_step", None)):
        return (f"a {type(policy).__name__} has no joint_step(cur_cells) -> next_cells, so it cannot "
                "play POGEMA's simultaneous moves (it decides for one rover per turn)")
    return lambda env, obs: run_joint(env, obs, policy, spec)


def parse_runners(text: str, lacam_time_s: float, lacam_refine_s: float) -> tuple[dict[str, Runner], dict[str, str]]:
    """The runners to play and the skipped ones with why; ValueError names an unknown runner."""
    runners, skipped = {}, {}
    for name in filter(None, text.split(",")):
        if name not in BUILTIN_RUNNERS and not name.startswith("policy:"):
            raise ValueError(f"unknown runner {name!r}: choose from {', '.join(BUILTIN_RUNNERS)} or policy:SPEC")
        r = make_runner(name, lacam_time_s, lacam_refine_s)
        if isinstance(r, str):
            skipped[name] = r
        else:
            runners[name] = r
    return runners, skipped


def rounded(d: dict) -> dict:
    """Floats to 4 decimals: CPU times are not measured finer, and a row stays one short line."""
    return {k: round(v, 4) if isinstance(v, float) else v for k, v in d.items()}


def summary(rows: list[dict]) -> dict:
    """Means over the instances, as the published figures are; failures and refused moves as counts."""
    out: dict[str, Any] = {"instances": len(rows), **{k: float(np.mean([r[k] for r in rows])) for k in METRICS}}
    if "search_s" in rows[0]:
        out["search_s_max"] = max(r["search_s"] for r in rows)
        out["search_failed"] = sum("failed" in r for r in rows)
        out["planner_s_max"] = max(r["planner_s"] for r in rows)
    if "plan_soc" in rows[0]:
        out["plan_soc_first"] = float(np.mean([r.get("plan_soc_first", 0) for r in rows]))
        out["plan_soc"] = float(np.mean([r.get("plan_soc", 0) for r in rows]))
    if "refused_steps" in rows[0]:
        out["refused_steps"] = sum(r["refused_steps"] for r in rows)
    for k in JOINT_STATS:
        if k in rows[0]:
            out[k] = float(np.mean([r[k] for r in rows]))
    return rounded(out)


def run_all(suite: Suite, names: list[str], agents: list[int], runners: dict[str, Runner]) -> dict:
    """Runner -> agent count -> one row per instance; each runner gets a fresh env per instance."""
    rows: dict[str, dict[int, list[dict]]] = {r: {n: [] for n in agents} for r in runners}
    jobs = [(n, i, name) for n in agents for i, name in enumerate(names)]
    for n, i, name in tqdm(jobs, desc="instances", unit="inst", file=sys.stderr):
        for r, run in runners.items():
            env = pogema_v0(suite.grid_config(name, n))
            obs, _ = env.reset()
            rows[r][n].append(rounded({"map": i, **run(env, obs)}))
    return rows


def warm_up(suite: Suite, runners: dict[str, Runner]) -> None:
    """Play the smallest instance once untimed: numba compiles the cost-to-go kernels on first use."""
    for run in runners.values():
        env = pogema_v0(suite.grid_config(next(iter(suite.maps)), min(suite.agents)))
        run(env, env.reset()[0])


def versus_lacam(ours: dict[str, dict], pub: dict[str, dict]) -> dict[str, float]:
    """Runner -> its mean SoC over the published LaCAM's (over all 128 instances: a --maps subset is not matched)."""
    return {r: round(m["SoC"] / pub["LaCAM"]["SoC"], 4) for r, m in ours.items()} if "LaCAM" in pub else {}


def report(suite: Suite, names: list[str], agents: list[int], rows: dict, skipped: dict[str, str],
           lacam_s: tuple[float, float], wall_s: float) -> dict:
    bounds = lower_bounds(suite, names, agents)
    pub = published()
    ours = {n: {r: summary(rows[r][n]) for r in rows} for n in agents}
    pub_n = {n: {s: pub[s][str(n)] for s in pub if str(n) in pub[s]} for n in agents}
    return {
        "instances": {"data": "benchmarks/data/pogema (the POGEMA benchmark's random maps)", "maps": len(names),
                      "of_maps": len(suite.maps), "map_names": f"{names[0]} ... {names[-1]}", "agents": agents,
                      "grid_config": {"map": "random-maps.yaml[map_name]", "num_agents": "n", **suite.env}},
        "lacam_time_limit_s": lacam_s[0],
        "lacam_refine_s": lacam_s[1],
        "skipped": skipped,
        "results": {str(n): {"SoC_lower_bound": bounds[n], "ours": ours[n], "published": pub_n[n],
                             "SoC_over_published_LaCAM": versus_lacam(ours[n], pub_n[n])} for n in agents},
        "rows": {r: {str(n): rows[r][n] for n in agents} for r in rows},
        "machine": {**machine(), "pogema": pogema.__version__, "loadavg_1m": os.getloadavg()[0]},
        "wall_s": wall_s,
    }


def dumps(result: dict) -> str:
    """Indented JSON with every innermost object or list on one line, so a row is a line."""
    text = json.dumps(result, indent=1)
    return re.sub(r"([\[{])\s+([^\[\]{}]*?)\s+([\]}])", lambda m: m[1] + " ".join(m[2].split()) + m[3], text)


def main(argv: list[str] | None = None) -> None:
    suite = load_suite()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agents", default=",".join(map(str, suite.agents)),
                    help=f"agent counts, comma-separated, a subset of {suite.agents} (default: all)")
    ap.add_argument("--maps", type=int, default=len(suite.maps),
                    help=f"play the first MAPS maps only, for a quick run (default: all {len(suite.maps)})")
    ap.add_argument("--runners", default="lacam,pibt,pogema-astar",
                    help="comma-separated: lacam, pibt, pogema-astar, policy:SPEC (default: lacam,pibt,pogema-astar)")
    ap.add_argument("--lacam-time", type=float, default=10.0, help="LaCAM search limit per instance, CPU s (default 10)")
    ap.add_argument("--lacam-refine", type=float, default=1.0,
                    help="LaCAM's anytime refinement per instance after its first solution, CPU s (default 1; 0: none)")
    ap.add_argument("--out", help="write the JSON here as well")
    args = ap.parse_args(argv)
    agents = [int(x) for x in args.agents.split(",")]
    if set(agents) - set(suite.agents):
        ap.error(f"--agents {args.agents}: the benchmark has {suite.agents} only")
    if not 1 <= args.maps <= len(suite.maps):
        ap.error(f"--maps must be 1..{len(suite.maps)}")
    try:
        runners, skipped = parse_runners(args.runners, args.lacam_time, args.lacam_refine)
    except ValueError as e:
        ap.error(str(e))
    for name, why in skipped.items():
        print(f"{name}: skipped: {why}", file=sys.stderr)
    if not runners:
        ap.error("no runner left to play")
    t0 = time.time()
    warm_up(suite, runners)
    names = list(suite.maps)[:args.maps]
    rows = run_all(suite, names, agents, runners)
    print_and_save(dumps(report(suite, names, agents, rows, skipped, (args.lacam_time, args.lacam_refine),
                                time.time() - t0)), args.out)


if __name__ == "__main__":
    main()
