"""Evaluation on the map suites: `lunarfleet eval`.

Any policy, by name or checkpoint, plays each map of the suite in the scalar engine;
the world computes the metrics, the evaluator only times the policy: calculating
duration = wall time of all the policy's work in the episode (its planning included),
responding duration = wall time until its first action exists (the paper's Fig. 20).
"""
from __future__ import annotations

import argparse
import json
import math
import platform
import re
import resource
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from worldsim.config import PRESETS, SELECTION_SEEDS, VALIDATION_SEEDS, preset
from worldsim.engine import World, replay_steps
from worldsim.knowledge import blender_guard
from worldsim.maps import generate
from worldsim.metrics import Metric, pool_over, shown_in

from policies.base import Policy, PolicyError, checked_act, checked_reset, default_policy_timeout, timeout_text, warm_up
from experiments.cluster import ClusterError
from experiments.paper import TABLE6
from policies.registry import PLANNER, check_fits, conform, default_policy, defaults_text, known_policies, load_policy

SUITES = {"validation": VALIDATION_SEEDS, "selection": SELECTION_SEEDS}
_DURATION = re.compile(r"\s*((?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*(us|ms|s|min)?\s*", re.IGNORECASE | re.ASCII)
_SECONDS = {"us": 1e-6, "ms": 1e-3, "s": 1.0, "min": 60.0}


def run_episode(policy: Policy, cfg, seed: int, timeout_s: float | None = None, blender_sync: bool = False) -> dict:
    """One map played to its end in this process: the one in-process episode loop, behind eval's
    rows and the reference a fleet's episodes are checked against (`blender_sync`: every action
    through the blender guard, as the coordinator and the rovers apply it in a fleet by default).
    A failure of the policy (a decision slower than `timeout_s` included) is a PolicyError naming
    the map seed and the decision."""
    world = World(cfg, generate(cfg, seed))
    try:
        return _played(policy, cfg, world, seed, timeout_s, blender_sync)
    except PolicyError as e:
        raise PolicyError(f"map seed {seed}, decision {world.t}: {e}") from None


def _played(policy: Policy, cfg, world: World, seed: int, timeout_s: float | None, blender_sync: bool) -> dict:
    t0 = time.perf_counter()
    checked_reset(policy, cfg, world.map if policy.needs_full_map else None, seed)
    calc = time.perf_counter() - t0
    first_action_s = None
    act_times = []
    actions = []
    while not world.done:
        obs = world.observe()
        t = time.perf_counter()
        a = checked_act(policy, obs, timeout_s)
        dt = time.perf_counter() - t
        act_times.append(dt)
        calc += dt
        if first_action_s is None:
            first_action_s = calc
        if blender_sync:
            a, _ = blender_guard(a, world.turn, world.positions, world.carrying, world.map.blender, cfg.zone_radius)
        actions.append(int(a))
        world.step(a)
    m = {**world.metrics.to_dict(), **(policy.episode_stats() if hasattr(policy, "episode_stats") else {})}
    # responding: a planner's first action needs its whole plan; a reactive policy answers per decision
    responding = first_action_s if policy.needs_full_map else statistics.median(act_times)
    return {"seed": seed, "map_hash": world.map.hash(), **m, "calculating_ms": calc * 1e3,
            "responding_ms": responding * 1e3, "decision_p50_ms": statistics.median(act_times) * 1e3,
            "actions": actions}


def agreement(rows: list[dict], cfg, others: list[str]) -> dict[str, dict]:
    """Share of the evaluated policy's decisions on which each of `others` picks the same action.

    Replays every episode of `rows` (its recorded actions) and asks each other policy, fed the
    same observation stream from the same seed, what it would do in each state the evaluated
    policy met: a learned policy that agrees ~100% with a hand-written one is that policy.
    """
    out = {}
    for name in others:
        other = load_policy(name)
        same = total = episodes_identical = 0
        for r in rows:
            world = World.from_seed(cfg, r["seed"])
            other.reset(cfg, world.map if other.needs_full_map else None, r["seed"])
            hits = sum(chosen == a for a, chosen, _ in
                       replay_steps(world, r["actions"], lambda w: int(other.act(w.observe()))))
            same, total = same + hits, total + len(r["actions"])
            episodes_identical += hits == len(r["actions"])
        out[name] = {"decisions": total, "same_action": same, "rate": same / total if total else float("nan"),
                     "episodes_identical": episodes_identical, "episodes": len(rows)}
    return out


def table6_summary(rows: list[dict], n_rovers: int) -> dict:
    """Every pooled metric of worldsim.metrics.METRICS (success over every episode, Table 6's path rows
    mean (std) over the successful ones), and what a policy's own stall breaker did."""
    out = {"episodes": len(rows), **pool_over(rows, n_rovers)}
    if rows and "stall_fires" in rows[0]:
        decisions = sum(len(r["actions"]) for r in rows)
        out["stall_breaker"] = {"fires": sum(r["stall_fires"] for r in rows),
                                "changed_action": sum(r["stall_changed"] for r in rows), "decisions": decisions}
    return out


def play(policy: Policy, cfg, seeds, progress: bool = False, desc: str = "",
         timeout_s: float | None = None) -> list[dict]:
    """The maps in order, after one untimed throwaway decision on the first (compiled kernels,
    caches), as the fleet's coordinator warms up: a failure there names that map, one the user chose."""
    seeds = [int(s) for s in seeds]
    try:
        warm_up(policy, cfg, seeds[0])
    except PolicyError as e:
        raise PolicyError(f"map seed {seeds[0]}, decision 0: {e}") from None
    return [run_episode(policy, cfg, s, timeout_s) for s in tqdm(seeds, desc=desc, disable=not progress)]


def play_block(policy_name: str, preset_name: str, seeds: list[int], timeout_s: float | None) -> dict:
    """One Ray task of `eval --ray`: a block of maps, played as a local eval plays them."""
    cfg = preset(preset_name)
    rows = play(load_policy(policy_name), cfg, seeds, timeout_s=timeout_s)
    return {"rows": rows, "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def play_on_ray(policy_name: str, preset_name: str, seeds, address: str, block: int, progress: bool,
                timeout_s: float | None) -> tuple[list[dict], dict]:
    """The maps in blocks of `block`, one Ray task (1 CPU) each; the rows in seed order, and where they ran."""
    from experiments.cluster import Shard, connect, fit_cpus, run_shards

    t0 = time.perf_counter()
    ray = connect(address)
    try:
        connect_s = time.perf_counter() - t0
        seeds = [int(s) for s in seeds]
        jobs = [Shard(seeds[i], (policy_name, preset_name, seeds[i:i + block], timeout_s), len(seeds[i:i + block]))
                for i in range(0, len(seeds), block)]
        outcomes, report = run_shards(ray, play_block, jobs, fit_cpus(ray, 1.0)[0], progress=progress,
                                      desc=f"eval {policy_name}", unit="map")
    finally:
        ray.shutdown()
    failed = [o for o in outcomes if o.error]
    if failed:
        raise ClusterError(f"the maps from seed {failed[0].key} (shard on {failed[0].node or '?'}): {failed[0].error}")
    report.connect_s = connect_s
    info = report.to_dict() | {"peak_rss_mib_per_shard": max(o.value["peak_rss_mib"] for o in outcomes)}
    return [r for o in outcomes for r in o.value["rows"]], info


def evaluate(policy_name: str | Policy, preset_name: str, seeds, progress: bool = True, agree_with: list[str] = (),
             ray: str | None = None, ray_block: int = 20, policy_timeout_s: float | None = None) -> dict:
    """The evaluation of a policy (its name, or the object itself); with `ray` (an address, "" for
    Ray's default) the maps run as Ray tasks, which load the policy by its name. A decision slower
    than `policy_timeout_s` (None: the world's default, `policies.base.default_policy_timeout`) ends it with a
    PolicyError naming the map and the decision."""
    cfg = preset(preset_name)
    if policy_timeout_s is None:
        policy_timeout_s = default_policy_timeout(cfg)
    if isinstance(policy_name, str):
        policy = load_policy(policy_name)
    else:
        policy = conform(policy_name, type(policy_name).__name__)
        policy_name = policy.name
        if ray is not None:
            raise ValueError("--ray plays a policy by its name: give a name, module:Class or file.py:Class")
    check_fits(policy, policy_name, cfg)
    if ray is None:
        rows, cluster = play(policy, cfg, seeds, progress, f"eval {policy_name}", policy_timeout_s), None
    else:
        rows, cluster = play_on_ray(policy_name, preset_name, seeds, ray, ray_block, progress, policy_timeout_s)
    summary = table6_summary(rows, cfg.n_rovers)
    if rows and "round_ms_max" in rows[0]:  # a planner's work per decision round, over every episode
        summary["round_ms_p50"] = float(np.median([r["round_ms_p50"] for r in rows]))
        summary["round_ms_p99"] = float(np.median([r["round_ms_p99"] for r in rows]))
        summary["round_ms_max"] = float(max(r["round_ms_max"] for r in rows))
    summary["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # the whole eval process
    out = {"policy": policy_name, "policy_name": policy.name, "preset": preset_name,
           "seeds": [int(seeds[0]), int(seeds[-1])], "summary": summary, "episodes": rows,
           "machine": {"python": platform.python_version(), "processor": platform.processor() or platform.machine()}}
    if agree_with:
        out["agreement"] = agreement(rows, cfg, list(agree_with))
    if cluster:
        out["ray"] = cluster
    return out


def _table6_cell(m: Metric, v) -> str:
    if v is None:
        return "—"
    if m.pooled == "share":
        return f"{100 * v:.1f}%"
    return f"{v[0]:.2f} ({v[1]:.2f})" if m.pooled == "mean_std" else f"{v:.1f}"


def format_table(results: list[dict], with_paper: bool = True) -> str:
    """One row per metric the table "table6" shows, one column per evaluation and, with `with_paper`, per
    Table 6 column; a row the paper has no figure for only where an evaluation has it (older JSONs may not)."""
    cols = [r["policy"] for r in results] + (list(TABLE6) if with_paper else [])
    lines = ["| metric | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for m in shown_in("table6"):
        vals = [r["summary"].get(m.key) for r in results] + ([TABLE6[p].get(m.name) for p in TABLE6] if with_paper else [])
        if m.paper or any(v is not None for v in vals):
            lines.append(f"| {m.key} | " + " | ".join(_table6_cell(m, v) for v in vals) + " |")
    return "\n".join(lines)


def parse_seeds(text: str) -> range:
    try:
        a, b = (int(x) for x in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--seeds {text!r}: expected A:B (B exclusive), e.g. 1000:1200") from None
    if b <= a or a < 0:
        raise argparse.ArgumentTypeError(f"--seeds {text!r}: need 0 <= A < B")
    return range(a, b)


def parse_timeout(text: str) -> float:
    """Seconds from a duration in launch's syntax ('10' or '10s', '500ms', '300us', '1min'): radio's
    parser is out of this layer's reach (tests/test_layout.py), and tests/test_console.py holds every
    time flag to the one syntax."""
    m = _DURATION.fullmatch(text)
    if m is None:
        raise argparse.ArgumentTypeError(f"{text!r} is not a duration: use e.g. 500ms or 10s")
    value = float(m[1]) * _SECONDS[(m[2] or "s").lower()]
    if not 0 < value < math.inf:
        raise argparse.ArgumentTypeError(f"{text!r}: must be a duration > 0")
    return value


def seeds_of(args: argparse.Namespace) -> range:
    """The maps: --seeds A:B; --episodes N from --seed S, as launch plays them (episode k on map seed
    S + k; launch's defaults, 1 episode from 1000); else the suite. Two of these at once: ValueError."""
    picks = [f"--suite {args.suite}"] if args.suite else []
    if args.seeds is not None:
        picks.append(f"--seeds {args.seeds.start}:{args.seeds.stop}")
    by_count = args.episodes is not None or args.seed is not None
    if by_count:
        picks.append(" ".join(f"{flag} {v}" for flag, v in (("--episodes", args.episodes), ("--seed", args.seed))
                              if v is not None))
    if len(picks) > 1:
        raise ValueError(f"{' and '.join(picks)} each choose the maps: give one of --suite, --seeds A:B, "
                         "--episodes N [--seed S]")
    if args.seeds is not None:
        return args.seeds
    if not by_count:
        return SUITES[args.suite or "validation"]
    n = 1 if args.episodes is None else args.episodes
    start = VALIDATION_SEEDS.start if args.seed is None else args.seed
    if n < 1 or start < 0:
        raise ValueError(f"--episodes {n} --seed {start}: need N >= 1 and S >= 0")
    return range(start, start + n)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="evaluate a policy on a map suite and print a Table-6-style summary",
                       description=__doc__)
    p.add_argument("--policy", help=f"a name ({', '.join(known_policies())}) or a checkpoint path (default: the "
                                    f"preset's best shipped policy, {defaults_text()}, else {PLANNER})")
    p.add_argument("--suite", choices=sorted(SUITES),
                   help="the map seeds: validation (1000-1199, for reporting; the default) or selection (2000-2199, "
                        "for tuning)")
    p.add_argument("--seeds", type=parse_seeds, help="map seeds A:B instead of the suite")
    p.add_argument("--episodes", type=int, metavar="N",
                   help="N maps instead of the suite, the ones `launch --episodes N --seed S` plays: map seeds S..S+N-1")
    p.add_argument("--seed", type=int, metavar="S", help="the first map seed of --episodes (default 1000, as launch)")
    p.add_argument("--preset", default="paper", choices=sorted(PRESETS), help="the world (worldsim/config.py)")
    p.add_argument("--json", type=Path, help="write the summary and one row per episode here")
    p.add_argument("--agree-with", default="", metavar="P1,P2",
                   help="hand-written policies to compare with, decision by decision, on the evaluated policy's own "
                        "trajectories (e.g. belief-greedy,window-planner,apf-descent)")
    p.add_argument("--policy-timeout", type=parse_timeout, default=None, metavar="DURATION",
                   help="a decision that takes the policy longer than this ends the run with one line naming the "
                        f"policy, the map seed and the decision (default, as launch: {timeout_text()}; far above "
                        "the slowest shipped policy's worst decision; a reset is not timed)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (there is one on a terminal only)")
    p.add_argument("--ray", nargs="?", const="", metavar="ADDRESS",
                   help="play the maps as Ray tasks, in blocks of --ray-block (bare: RAY_ADDRESS, else the cluster "
                        "`ray start` began on this machine, else a local one); needs the ray extra (docs/cluster.md)")
    p.add_argument("--ray-block", type=int, default=20, metavar="N", help="maps per Ray task")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        seeds = seeds_of(args)
        others = [x for x in args.agree_with.split(",") if x]
        unknown = [x for x in others if x not in known_policies()]
        if unknown:
            raise ValueError(f"--agree-with {','.join(unknown)}: unknown policies; known: {known_policies()}")
        if args.ray_block < 1:
            raise ValueError(f"--ray-block {args.ray_block}: must be >= 1")
        if args.policy is None:
            args.policy = default_policy(args.preset, preset(args.preset))
        # a bar on a terminal only: piped output gets no carriage returns (as launch draws its own)
        res = evaluate(args.policy, args.preset, seeds, progress=not args.no_progress and sys.stderr.isatty(),
                       agree_with=others, ray=args.ray, ray_block=args.ray_block, policy_timeout_s=args.policy_timeout)
    except (ValueError, FileNotFoundError, ClusterError) as e:
        print(f"lunarfleet eval: {e}", file=sys.stderr)
        return 2
    res["suite"] = next((name for name, suite in SUITES.items() if suite == seeds), None)
    print(format_table([res], with_paper=args.preset == "paper"))
    if "ray" in res:
        print(res["ray"]["summary"])
    for name, a in res.get("agreement", {}).items():
        print(f"agreement with {name}: {100 * a['rate']:.2f}% of {a['decisions']} decisions; "
              f"{a['episodes_identical']} of {a['episodes']} episodes identical action for action")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(res, indent=1))
        print(f"wrote {args.json}")
    return 0
