"""`lunarfleet experiment`: what communication does to the fleet, as a sweep.

A grid of link impairments (delay x jitter x loss x burst x copies) — every point runs the same
K maps (seeds SEED..SEED+K-1) with the same policy through the real multi-process
fleet (`lunarfleet launch`), split over --parallel fleets side by side, each under its
own key prefix and port. Per point it reports success rate, path length, decisions/s,
response-time percentiles against the physical floor (4 one-way hops x delay), and
what the protocol did (re-sends, duplicates, stale drops, safe stops, actions applied
against decisions made). Writes points.csv, points.json (with every response sample),
points.md and plots into --out; --replot redraws them from points.json. With --ray ADDRESS
every (point, shard) is a Ray task instead, its fleet on one node of a cluster (docs/cluster.md).

    lunarfleet experiment --policy rainbow --episodes 10 --parallel 4 \\
        --delay 0,10ms,20ms --jitter 0 --loss 0,0.05,0.1 --copies 1,2 --out docs/results/sweep
"""
from __future__ import annotations

import argparse
import csv
import itertools
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from policies.registry import default_policy, known_policies
from radio.cli_types import non_negative_int, positive_float, positive_int, positive_s
from radio.impairment import ImpairmentError, LinkSpec, parse_duration
from radio.lifecycle import add_subcommand
from worldsim.config import preset
from worldsim.server import summarize_us

HOPS = 4  # world->rover->coordinator->rover->world: one-way hops per decision


@dataclass(frozen=True)
class Point:
    delay: str
    jitter: str
    loss: float
    burst: str  # "" or "p,r[,h]"
    copies: int = 1

    @property
    def label(self) -> str:
        b = f" burst {self.burst}" if self.burst else ""
        c = f" x{self.copies}" if self.copies > 1 else ""
        return f"d={self.delay} j={self.jitter} loss={self.loss:g}{b}{c}"

    def floor_ms(self) -> float:
        return HOPS * parse_duration(self.delay) * 1e3

    def flags(self) -> list[str]:
        out = ["--delay", self.delay, "--jitter", self.jitter, "--loss", str(self.loss), "--copies", str(self.copies)]
        return out + (["--burst", self.burst] if self.burst else [])


def grid(args: argparse.Namespace) -> list[Point]:
    """The sweep's points; ImpairmentError names a bad value before anything runs."""
    split = lambda text: [t.strip() for t in text.split(";" if ";" in text else ",") if t.strip()]  # noqa: E731
    delays, jitters = split(args.delay), split(args.jitter)
    losses = [float(x) for x in split(args.loss)]
    bursts = [b if b != "none" else "" for b in (args.burst.split(";") if args.burst else ["none"])]
    copies = [int(c) for c in split(args.copies)]
    if min(copies) < 1:
        raise ValueError("--copies values must be >= 1")
    points = [Point(d, j, l, b, c) for c, d, j, l, b in itertools.product(copies, delays, jitters, losses, bursts)]
    for p in points:  # validate now: parse every setting as the launcher will
        LinkSpec(delay_s=parse_duration(p.delay, "--delay"), jitter_s=parse_duration(p.jitter, "--jitter"), loss=p.loss)
        if p.burst and len(p.burst.split(",")) not in (2, 3):
            raise ImpairmentError(f"--burst {p.burst!r}: expected 'p,r' or 'p,r,h' per point, ';' between points")
    return points


def shards(k: int, parallel: int, seed: int, most: int) -> list[tuple[int, int]]:
    """(first seed, episodes) per fleet run: enough runs to keep `parallel` fleets busy, none
    longer than `most` episodes (so the progress bar moves; each run costs a fleet start)."""
    n = max(min(parallel, k), -(-k // most))
    sizes = [k // n + (1 if i < k % n else 0) for i in range(n)]
    starts = np.cumsum([0] + sizes[:-1])
    return [(seed + int(s), z) for s, z in zip(starts, sizes)]


def run_shard(args: argparse.Namespace, point: Point, seed: int, episodes: int, out: Path,
              preexec_fn: Callable[[], None] | None = None) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "lunarfleet.cli", "launch", "--policy", args.policy, "--preset", args.preset,
           "--episodes", str(episodes), "--seed", str(seed), "--json", str(out), "--impair-seed", str(args.impair_seed),
           "--timeout", str(args.timeout), "--start-timeout", "300",  # fleets start side by side: slow on few cores
           *point.flags(), *args.launch_arg]
    if args.hold_s:
        cmd += ["--hold-s", str(args.hold_s)]
    r = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ, OMP_NUM_THREADS="1"),
                       preexec_fn=preexec_fn)
    if r.returncode != 0 or not out.exists():
        return {"error": f"launch exited {r.returncode}: {(r.stdout + r.stderr)[-2000:]}", "seed": seed,
                "episodes": episodes}
    return json.loads(out.read_text())


def run_shard_on_node(args: argparse.Namespace, point: Point, seed: int, episodes: int) -> dict[str, Any]:
    """One Ray task: the fleet on the node it landed on, its summary back; the fleet dies with the
    task's worker (a node that dies leaves no fleet behind to compete with the retry)."""
    from lunarfleet.launch import _die_with_parent

    with tempfile.TemporaryDirectory(prefix="lunarfleet-shard-") as tmp:
        return run_shard(args, point, seed, episodes, Path(tmp) / "summary.json", preexec_fn=_die_with_parent)


def fleet_processes(args: argparse.Namespace) -> int:
    """The processes one fleet runs (world, coordinator, rovers, recorder and router where asked):
    the CPUs it keeps busy, so a Ray node never gets more fleets than it has cores."""
    from lunarfleet.launch import configure_parser as launch_parser

    p = argparse.ArgumentParser(add_help=False)
    launch_parser(p)
    la, _ = p.parse_known_args(args.launch_arg)
    rovers = la.rovers or preset(args.preset).n_rovers
    return rovers + 2 + bool(la.record) + (la.topology == "router")


def run_on_ray(args: argparse.Namespace, points: list[Point],
               plan: list[tuple[int, int]]) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Every (point, shard) as one Ray task, all submitted at once; the rows as a local run makes them."""
    from experiments.cluster import Outcome, Shard, connect, fit_cpus, run_shards

    t0 = time.perf_counter()
    ray = connect(args.ray)
    try:
        connect_s = time.perf_counter() - t0
        cpus, note = fit_cpus(ray, args.ray_cpus_per_fleet or fleet_processes(args))
        if note:
            print(note, file=sys.stderr)
        jobs = [Shard((k, i), (args, point, s, n), n)
                for k, point in enumerate(points) for i, (s, n) in enumerate(plan)]

        def report_error(o: Outcome) -> None:
            err = o.error or (o.value or {}).get("error")
            if err:
                tqdm.write(f"{points[o.key[0]].label} shard {o.key[1]} on {o.node or '?'}: {err[-600:]}")

        outcomes, report = run_shards(ray, run_shard_on_node, jobs, cpus, retries=args.ray_retries,
                                      progress=not args.no_progress, desc="experiment", unit="episode",
                                      on_done=report_error)
        report.connect_s = connect_s
        report.failed = sum(bool(o.error or "error" in o.value) for o in outcomes)  # fleets that failed count too
    finally:
        ray.shutdown()
    rows = []
    for k, point in enumerate(points):
        parts = []
        for o in outcomes[k * len(plan):(k + 1) * len(plan)]:
            seed, n = plan[o.key[1]]
            part = o.value if o.error is None else {"error": o.error, "seed": seed, "episodes": n}
            if "error" in part:
                part = {**part, "error": f"on {o.node or '?'}: {part['error']}"}
            parts.append(part)
        rows.append(combine(point, parts))
    return rows, report.to_dict()


def combine(point: Point, parts: list[dict[str, Any]]) -> dict[str, Any]:
    """One point's row from its fleets' summaries."""
    ok = [p for p in parts if "error" not in p]
    eps = [ep for p in ok for ep in p["episodes"]]
    samples = [x for p in ok for x in p["response_samples_us"]]
    decisions = sum(p["decisions"] for p in ok)
    proto = [p["protocol"] for p in ok]
    total = lambda name: sum(sum(pr[name].values()) if isinstance(pr[name], dict) else pr[name] for pr in proto)  # noqa: E731
    r = summarize_us(samples)
    floor = point.floor_ms()
    planned = sum(p["episodes"] for p in parts if "error" in p) + len(eps)
    return {
        "delay": point.delay, "jitter": point.jitter, "loss": point.loss, "burst": point.burst or None,
        "copies": point.copies,
        "episodes": len(eps), "episodes_planned": planned, "fleet_errors": [p["error"] for p in parts if "error" in p],
        "success_rate": sum(ep["metrics"]["success"] for ep in eps) / planned if planned else 0.0,
        "path_mean": float(np.mean([ep["metrics"]["path_length"] for ep in eps])) if eps else None,
        "decisions": decisions,
        # fleets run side by side: each fleet's own rate, summed, is the point's throughput per fleet x fleets
        "decisions_per_s_per_fleet": float(np.median([p["decisions_per_s"] for p in ok])) if ok else 0.0,
        "response_ms": {k: (v / 1e3 if k != "n" else v) for k, v in r.items()},
        "floor_ms": floor, "overhead_p50_ms": (r["p50"] / 1e3 - floor) if r.get("n") else None,
        "retransmits": total("retransmits"), "duplicates": total("duplicates"), "stale_dropped": total("stale_dropped"),
        "safe_stops": total("safe_stops"), "applied": total("applied"),
        "double_applied": total("double_applied"), "impaired": _sum_dicts([pr["impaired"] for pr in proto]),
        "response_samples_us": samples,
    }


def _sum_dicts(ds: list[dict[str, int]]) -> dict[str, int]:
    out: dict[str, int] = {}
    for d in ds:
        for k, v in d.items():
            out[k] = out.get(k, 0) + v
    return dict(sorted(out.items()))


CSV_FIELDS = ["delay", "jitter", "loss", "burst", "copies", "episodes", "episodes_planned", "success_rate", "path_mean",
              "decisions", "decisions_per_s_per_fleet", "p50_ms", "p90_ms", "p99_ms", "max_ms", "floor_ms",
              "overhead_p50_ms", "retransmits", "duplicates", "stale_dropped", "safe_stops", "applied",
              "double_applied"]


def write_outputs(rows: list[dict[str, Any]], meta: dict[str, Any], out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "points.csv", "w", newline="") as f:
        w = csv.DictWriter(f, CSV_FIELDS)
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k) for k in CSV_FIELDS} | {f"{q}_ms": r["response_ms"].get(q) for q in
                                                            ("p50", "p90", "p99", "max")})
    # the samples too (--replot draws from this file alone), one line per point
    text = json.dumps({**meta, "points": [{**r, "response_samples_us": None} for r in rows]}, indent=1)
    for r in rows:
        text = text.replace('"response_samples_us": null', '"response_samples_us": ' + json.dumps(r["response_samples_us"]), 1)
    (out / "points.json").write_text(text)
    return [out / "points.csv", out / "points.json", table(rows, out)] + plot(rows, out)


def plot(rows: list[dict[str, Any]], out: Path) -> list[Path]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    copies = sorted({r["copies"] for r in rows})
    groups = [[r for r in rows if r["copies"] == c] for c in copies]
    width = max(6.0, 0.6 * max(len(g) for g in groups) + 1.5)
    fig, axes = plt.subplots(len(groups), 1, figsize=(width, 3.6 * len(groups)), squeeze=False, sharey=True)
    for ax, c, g in zip(axes[:, 0], copies, groups):
        labels = [f"{r['delay']}/{r['jitter']}\nloss {r['loss']:g}" + (f"\nburst {r['burst']}" if r["burst"] else "")
                  for r in g]
        data = [np.asarray(r["response_samples_us"]) / 1e3 for r in g]
        ax.boxplot([d if d.size else [np.nan] for d in data], whis=(1, 99), showfliers=False)
        ax.scatter(range(1, len(g) + 1), [r["floor_ms"] for r in g], marker="_", s=300, color="red",
                   label=f"floor: {HOPS} hops x delay", zorder=3)
        ax.set_yscale("symlog", linthresh=1)
        ax.set_xticks(range(1, len(g) + 1), labels, fontsize=7)
        ax.set_ylabel("response (ms)")
        ax.set_title(f"{'1 copy' if c == 1 else f'{c} copies'} of each message: box quartiles, whiskers p1-p99",
                     fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    axes[0, 0].legend(loc="upper left", fontsize=8)
    fig.suptitle("Response time per point (delay/jitter per hop, loss per message)")
    fig.tight_layout()
    paths.append(out / "response_per_point.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(1, 5, figsize=(20, 3.8))
    losses = sorted({r["loss"] for r in rows})
    for loss, copies in itertools.product(losses, sorted({r["copies"] for r in rows})):
        sel = sorted([r for r in rows if r["loss"] == loss and r["copies"] == copies and not r["burst"]],
                     key=lambda r: parse_duration(r["delay"]))
        if not sel:
            continue
        x = [parse_duration(r["delay"]) * 1e3 for r in sel]
        for ax, key, f in ((axes[0], "success_rate", lambda r: 100 * r["success_rate"]),
                           (axes[1], "path", lambda r: r["path_mean"]),
                           (axes[2], "dps", lambda r: r["decisions_per_s_per_fleet"]),
                           (axes[3], "p99", lambda r: r["response_ms"].get("p99", np.nan)),
                           (axes[4], "stops", lambda r: r["safe_stops"] / max(r["episodes"], 1))):
            ax.plot(x, [f(r) for r in sel], "o-" if copies == 1 else "s--",
                    label=f"loss {loss:g}" + (f", {copies} copies" if copies > 1 else ""))
    for ax, title in zip(axes, ("success (%)", "path length (mean)", "decisions/s (per fleet)",
                                "response p99 (ms)", "safe stops per episode")):
        ax.set_xlabel("one-way delay per hop (ms)")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[0].set_ylim(0, 105)
    axes[2].set_yscale("log")
    axes[3].set_yscale("log")
    axes[0].legend()
    fig.tight_layout()
    paths.append(out / "metrics_vs_delay.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    return paths


def text_table(rows: list[dict[str, Any]]) -> str:
    """The sweep for the terminal: one aligned row per point under a header row."""
    head = ("delay", "jitter", "loss", "burst", "copies", "success", "episodes", "path", "dec/s", "p50 ms", "floor ms",
            "p99 ms", "re-sent", "safe stops", "twice")
    body = [(str(r["delay"]), str(r["jitter"]), f"{r['loss']:g}", str(r["burst"] or "-"), str(r["copies"]),
             f"{100 * r['success_rate']:.1f}%", f"{r['episodes']}/{r['episodes_planned']}", f"{r['path_mean'] or 0:.2f}",
             f"{r['decisions_per_s_per_fleet']:.1f}", f"{r['response_ms'].get('p50', 0):.1f}", f"{r['floor_ms']:.0f}",
             f"{r['response_ms'].get('p99', 0):.1f}", str(r["retransmits"]), str(r["safe_stops"]),
             str(r["double_applied"])) for r in rows]
    widths = [max(len(x) for x in col) for col in zip(head, *body)]
    return "\n".join("  ".join(x.rjust(w) for x, w in zip(row, widths)) for row in [head, *body])


def table(rows: list[dict[str, Any]], out: Path) -> Path:
    """points.md: the sweep as a Markdown table, for the docs."""
    lines = ["| delay | jitter | loss | burst | copies | success | path | decisions/s per fleet | response p50 (ms) "
             "| p99 | floor | p50 - floor | re-sent | safe stops | applied / decided |",
             "|" + " --- |" * 15]
    for r in rows:
        rm = r["response_ms"]
        lines.append(f"| {r['delay']} | {r['jitter']} | {r['loss']:g} | {r['burst'] or '-'} | {r['copies']} "
                     f"| {100 * r['success_rate']:.1f}% ({r['episodes']}/{r['episodes_planned']}) "
                     f"| {r['path_mean']:.2f} | {r['decisions_per_s_per_fleet']:.1f} | {rm.get('p50', 0):.1f} "
                     f"| {rm.get('p99', 0):.1f} | {r['floor_ms']:.0f} | {r['overhead_p50_ms']:.1f} | {r['retransmits']} "
                     f"| {r['safe_stops']} | {r['applied']} / {r['decisions']} |")
    (out / "points.md").write_text("\n".join(lines) + "\n")
    return out / "points.md"


def replot(out: Path) -> list[Path]:
    """Draw the plots and the table again from a sweep's points.json (e.g. after changing the plot code)."""
    rows = json.loads((out / "points.json").read_text())["points"]
    return [table(rows, out)] + plot(rows, out)


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--policy", help="policy (default: the preset's best shipped policy, as launch chooses it; "
                                    f"known: {', '.join(known_policies())})")
    p.add_argument("--preset", default="paper", help="the world (worldsim/config.py)")
    p.add_argument("--episodes", type=positive_int, default=10, help="K episodes per point (the same maps at every point)")
    p.add_argument("--seed", type=non_negative_int, default=1000, help="maps SEED..SEED+K-1 (1000.. is the validation suite)")
    p.add_argument("--delay", default="0,10ms,20ms", help="comma-separated one-way delays per hop")
    p.add_argument("--jitter", default="0", help="comma-separated jitters")
    p.add_argument("--loss", default="0,0.05,0.1", help="comma-separated loss probabilities")
    p.add_argument("--burst", help="';'-separated Gilbert-Elliott settings p,r[,h] or 'none', e.g. 'none;0.02,0.25'")
    p.add_argument("--copies", default="1", help="comma-separated protocol redundancy settings (launch --copies)")
    p.add_argument("--parallel", type=positive_int, default=4, help="fleets side by side per point")
    p.add_argument("--shard-episodes", type=positive_int, default=5, help="most episodes per fleet run")
    p.add_argument("--impair-seed", type=non_negative_int, default=0, help="the links' seed (the same at every point)")
    p.add_argument("--hold-s", type=positive_s, help="rovers' safe-stop timeout (default: the rover's)")
    p.add_argument("--timeout", type=positive_s, default=3600.0, help="per fleet")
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
        points = grid(args)
        if args.policy is None:
            args.policy = default_policy(args.preset, preset(args.preset))
    except (ImpairmentError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if min(args.episodes, args.parallel, args.shard_episodes) < 1:
        print("error: --episodes, --parallel and --shard-episodes must be >= 1", file=sys.stderr)
        return 2
    plan = shards(args.episodes, args.parallel, args.seed, args.shard_episodes)
    t0 = time.perf_counter()
    rows = []
    cluster = None
    if args.ray is not None:
        from experiments.cluster import ClusterError
        try:
            rows, cluster = run_on_ray(args, points, plan)
        except ClusterError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    else:
        with tempfile.TemporaryDirectory(prefix="lunarfleet-experiment-") as tmp, \
                tqdm(total=len(points) * args.episodes, unit="episode", disable=args.no_progress) as bar:
            for k, point in enumerate(points):
                bar.set_description(point.label)
                with ThreadPoolExecutor(args.parallel) as pool:
                    futs = {pool.submit(run_shard, args, point, s, n, Path(tmp) / f"p{k}s{i}.json"): n
                            for i, (s, n) in enumerate(plan)}
                    parts = []
                    for f in as_completed(futs):
                        parts.append(f.result())
                        bar.update(futs[f])
                rows.append(combine(point, parts))
                for err in rows[-1]["fleet_errors"]:
                    tqdm.write(f"{point.label}: {err[-600:]}")
    meta = {"command": shlex.join(["lunarfleet", *sys.argv[1:]]),  # also when run as python -m lunarfleet.cli
            "policy": args.policy, "preset": args.preset, "episodes_per_point": args.episodes, "seed": args.seed,
            "parallel": args.parallel, "impair_seed": args.impair_seed, "hops": HOPS,
            "wall_s": round(time.perf_counter() - t0, 1), "cpu_count": os.cpu_count()}
    if cluster:  # where the shards ran, how many were retried
        meta["ray"] = cluster
        print(cluster["summary"], file=sys.stderr if args.json else sys.stdout)
    files = write_outputs(rows, meta, args.out)
    if args.json:
        print(json.dumps([{k: v for k, v in r.items() if k != "response_samples_us"} for r in rows], indent=1))
    else:
        print(text_table(rows))
        print("wrote " + ", ".join(str(f) for f in files))
    return 0 if all(not r["fleet_errors"] for r in rows) else 1
