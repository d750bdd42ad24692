"""`lunarfleet experiment`: what communication does to the fleet, as a sweep.

A grid of link faults (delay x jitter x loss x burst x outage: radio.impairment.FAULTS' axes),
redundancy (copies) and fleet modes (--mode
centralized,decentralized: the coordinator or every rover runs the policy) — every point runs the same
K maps (seeds SEED..SEED+K-1) with the same policy through the real multi-process
fleet (`lunarfleet launch`), split over --parallel fleets side by side, each under its
own key prefix and port. Per point it reports success rate, path length, decisions/s,
response-time percentiles against the physical floor (the mode's one-way hops x delay: 4
centralized, 3 decentralized), stale decisions (decentralized: taken without every share), and
what the protocol did (re-sends, duplicates, stale drops, safe stops, actions applied
against decisions made). Writes points.csv, points.json (with every response sample),
points.md and plots into --out; --replot redraws them from points.json. With --ray ADDRESS
every (point, shard) is a Ray task instead, its fleet on one node of a cluster (docs/cluster.md).

    lunarfleet experiment --policy rainbow --episodes 10 --parallel 4 \\
        --delay 0,10ms,20ms --jitter 0 --loss 0,0.05,0.1 --copies 1,2 --out docs/results/sweep
    lunarfleet experiment --policy rainbow-e2e --mode centralized,decentralized --delay 0,20ms --loss 0,0.1 \\
        --out docs/results/faults/modes
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from functools import partial
from pathlib import Path
from typing import Any

from experiments.sweep import (HOPS, Axis, Fleets, Point, grid, replot, run_local, run_on_ray, shards, text_table,
                               write_outputs)
from policies.registry import default_policy, known_policies
from radio.cli_types import non_negative_int, positive_float, positive_int, positive_s
from radio.impairment import FAULTS, ImpairmentError, impairment_from, parse_duration
from radio.lifecycle import add_subcommand, die_with_parent
from radio.run_flags import DECENTRALIZED, FLEET_MODES
from worldsim.config import PRESETS, preset


# the experiment's fault axes: the fault table's swept entries, each read as launch reads it
AXES = tuple(Axis(f.point, f.flag, f.sweep, f.help, f.parse or str, f.repeat, f.commas or f.repeat)
             for f in FAULTS if f.point)


def link_delay_s(point: Point) -> float:
    """The point's settings read as the launcher reads them (ImpairmentError names a bad one); its delay in s."""
    if point.kill_every:
        parse_duration(point.kill_every, "--kill-every")
    given = point.given()
    return impairment_from(argparse.Namespace(**{f.dest: given[f.point] for f in FAULTS if f.point in given})) \
        .default.delay_s


def run_shard(args: argparse.Namespace, point: Point, seed: int, episodes: int, out: Path) -> dict[str, Any]:
    """One fleet (`lunarfleet launch`) at `point` for maps seed..seed+episodes-1; its summary, or why it failed.
    The launch dies with the experiment (or the Ray worker) that started it, its fleet with it: an
    experiment killed mid-run leaves no fleet running."""
    cmd = [sys.executable, "-m", "lunarfleet.cli", "launch", "--policy", args.policy, "--preset", args.preset,
           "--episodes", str(episodes), "--seed", str(seed), "--json", str(out), "--impair-seed", str(args.impair_seed),
           "--timeout", str(args.timeout), "--start-timeout", "300",  # fleets start side by side: slow on few cores
           *point.flags(), *args.launch_arg]
    if args.hold_s:
        cmd += ["--hold-s", str(args.hold_s)]
    r = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ, OMP_NUM_THREADS="1"),
                       preexec_fn=die_with_parent)
    if r.returncode != 0 or not out.exists():
        return {"error": f"launch exited {r.returncode}: {(r.stdout + r.stderr)[-2000:]}", "seed": seed,
                "episodes": episodes}
    return json.loads(out.read_text())


def run_shard_on_node(args: argparse.Namespace, point: Point, seed: int, episodes: int) -> dict[str, Any]:
    """One Ray task: the fleet on the node it landed on, its summary back; the fleet dies with the
    task's worker (a node that dies leaves no fleet behind to compete with the retry)."""
    with tempfile.TemporaryDirectory(prefix="lunarfleet-shard-") as tmp:
        return run_shard(args, point, seed, episodes, Path(tmp) / "summary.json")


def fleet_processes(args: argparse.Namespace) -> int:
    """The processes one fleet runs (world, coordinator, rovers, recorder and router where asked):
    the CPUs it keeps busy, so a Ray node never gets more fleets than it has cores."""
    from lunarfleet.launcher import configure_parser as launch_parser

    p = argparse.ArgumentParser(add_help=False)
    launch_parser(p)
    la, _ = p.parse_known_args(args.launch_arg)
    rovers = la.rovers or preset(args.preset).n_rovers
    return rovers + 2 + bool(la.record) + (la.topology == "router")


def show_progress(args: argparse.Namespace) -> bool:
    """A bar on a terminal only: piped output gets no carriage returns."""
    return not args.no_progress and sys.stderr.isatty()


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--policy", help="policy (default: the preset's best shipped policy, as launch chooses it; "
                                    f"known: {', '.join(known_policies())})")
    p.add_argument("--preset", default="paper", choices=sorted(PRESETS), help="the world (worldsim/config.py)")
    p.add_argument("--episodes", type=positive_int, default=10, help="K episodes per point (the same maps at every point)")
    p.add_argument("--seed", type=non_negative_int, default=1000, help="maps SEED..SEED+K-1 (1000.. is the validation suite)")
    for a in AXES:
        p.add_argument(a.flag, dest=a.name, default=a.default, metavar="LIST",
                       help=("';'-separated" if a.semicolons else "comma-separated") + f" values of launch {a.flag}"
                            + (" (one point's several ','-separated)" if a.repeat else "") + f", or 'none': {a.help}")
    p.add_argument("--copies", default="1", help="comma-separated protocol redundancy settings (launch --copies)")
    p.add_argument("--kill-every", default="none", metavar="LIST",
                   help="comma-separated chaos settings: 'none' or a duration, e.g. none,2s (launch --kill-every with "
                        "--restart-on-crash: a random restartable process SIGKILLed about that often)")
    p.add_argument("--mode", default="centralized", metavar="LIST",
                   help=f"comma-separated fleet modes ({', '.join(FLEET_MODES)}; launch --mode): who runs the policy")
    p.add_argument("--parallel", type=positive_int, default=4, help="fleets side by side per point")
    p.add_argument("--shard-episodes", type=positive_int, default=5, help="most episodes per fleet run")
    p.add_argument("--impair-seed", type=non_negative_int, default=0, help="the links' seed (the same at every point)")
    p.add_argument("--hold-s", type=positive_s, metavar="DURATION",
                   help="rovers' safe-stop timeout, e.g. 500ms (a bare number is seconds; default: the rover's, 0.5 s)")
    p.add_argument("--timeout", type=positive_s, default=3600.0, metavar="DURATION",
                   help="each fleet's limit, e.g. 30min (a bare number is seconds)")
    p.add_argument("--launch-arg", action="append", default=[], metavar="ARG", help="extra argument for launch")
    p.add_argument("--out", type=Path, required=True, help="directory for points.csv, points.json and the plots")
    p.add_argument("--replot", action="store_true", help="only draw the plots again from OUT/points.json")
    p.add_argument("--json", action="store_true", help="print the points as JSON on stdout")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    g = p.add_argument_group("Ray cluster", "every (point, shard) a Ray task: its fleet on one node (docs/cluster.md)")
    g.add_argument("--ray", nargs="?", const="", metavar="ADDRESS",
                   help="run the shards on a Ray cluster (bare: RAY_ADDRESS, else the cluster `ray start` began on "
                        "this machine, else a local one); needs the ray extra; --parallel is then unused")
    g.add_argument("--ray-cpus-per-fleet", type=positive_float, metavar="N",
                   help="CPUs each fleet declares (default: its process count, capped to the largest node)")
    g.add_argument("--ray-retries", type=non_negative_int, default=3, metavar="N",
                   help="resubmissions of a shard whose node or worker died (its own failures are not retried)")
    p.set_defaults(func=run)


def register(sub: argparse._SubParsersAction) -> None:
    add_subcommand(sub, "experiment", "sweep link impairments through the real fleet; CSV, JSON, plots",
                   __doc__, configure_parser)


def run(args: argparse.Namespace) -> int:
    if args.replot:
        print("wrote " + ", ".join(str(f) for f in replot(args.out)))
        return 0
    try:
        points = grid(args, AXES, link_delay_s)
        if args.policy is None:
            args.policy = default_policy(args.preset, preset(args.preset))
        if any(p.mode == DECENTRALIZED for p in points):  # a policy refused on board would fail every shard
            from lunarfleet.launcher import check_policy_fits
            check_policy_fits(args.policy, preset(args.preset), DECENTRALIZED)
    except (ImpairmentError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if min(args.episodes, args.parallel, args.shard_episodes) < 1:
        print("error: --episodes, --parallel and --shard-episodes must be >= 1", file=sys.stderr)
        return 2
    plan = shards(args.episodes, args.parallel, args.seed, args.shard_episodes)
    fleets = Fleets(partial(run_shard, args), partial(run_shard_on_node, args))
    t0 = time.perf_counter()
    cluster = None
    if args.ray is not None:
        from experiments.cluster import ClusterError
        try:
            rows, cluster = run_on_ray(args.ray, points, plan, fleets, args.ray_cpus_per_fleet or fleet_processes(args),
                                       args.ray_retries, show_progress(args))
        except ClusterError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    else:
        rows = run_local(points, plan, fleets, args.parallel, show_progress(args))
    meta = {"command": shlex.join(["lunarfleet", *sys.argv[1:]]),  # also when run as python -m lunarfleet.cli
            "policy": args.policy, "preset": args.preset, "episodes_per_point": args.episodes, "seed": args.seed,
            "parallel": args.parallel, "impair_seed": args.impair_seed, "hops": HOPS,
            "wall_s": round(time.perf_counter() - t0, 1), "cpu_count": os.cpu_count()}
    if cluster:  # where the shards ran, how many were retried
        meta["ray"] = cluster
        print(cluster["summary"], file=sys.stderr if args.json else sys.stdout)
    files = write_outputs(rows, meta, args.out)
    if args.json:
        print(json.dumps([{k: v for k, v in r.items() if k != "response_hist_us"} for r in rows], indent=1))
    else:
        print(text_table(rows))
        print("wrote " + ", ".join(str(f) for f in files))
    return 0 if all(not r["fleet_errors"] for r in rows) else 1
