"""The same `lunarfleet experiment` sweep on this machine (--parallel P) and on a local Ray cluster
(a head and one worker node here, ray.cluster_utils, 4 logical CPUs each: two 4-process fleets at
once, as --parallel 2), alternated over --repeats; wall times side by side, medians, the ratio and
Ray's overhead per shard. On 2 cores the cluster cannot be faster: what it measures is what Ray
adds (connecting, scheduling, shipping arguments and summaries, a worker per task).

    python benchmarks/bench_ray.py --out benchmarks/results/ray.json
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the repo root: benchmarks.machine

from benchmarks.machine import print_and_save  # noqa: E402

SAME = ("success_rate", "path_mean", "applied", "decisions", "episodes")


def experiment(sweep: list[str], extra: list[str], timeout: float) -> dict:
    with tempfile.TemporaryDirectory(prefix="bench-ray-") as tmp:
        cmd = [sys.executable, "-m", "lunarfleet.cli", "experiment", *sweep, *extra, "--no-progress", "--json",
               "--out", tmp]
        t = time.perf_counter()
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
        wall = time.perf_counter() - t
        if r.returncode != 0:
            raise SystemExit(f"experiment exited {r.returncode}: {(r.stdout + r.stderr)[-2000:]}")
        d = json.loads((Path(tmp) / "points.json").read_text())
    return {"wall_s": round(wall, 2), "metrics": [{k: p[k] for k in SAME} for p in d["points"]], "ray": d.get("ray")}


def gaps(spans: list[list]) -> list[float]:
    """Per node, the time between one shard's end and the next one's start."""
    out = []
    for node in {n for n, _, _ in spans}:
        mine = sorted((a, b) for n, a, b in spans if n == node)
        out += [max(0.0, a2 - b1) for (_, b1), (a2, _) in zip(mine, mine[1:])]
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=4, help="episodes per point (one per shard)")
    p.add_argument("--delay", default="0,3ms")
    p.add_argument("--loss", default="0.05")
    p.add_argument("--parallel", type=int, default=2)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--timeout", type=float, default=900.0, help="per experiment, seconds")
    p.add_argument("--out", type=Path, help="also write the JSON here")
    a = p.parse_args()
    from ray.cluster_utils import Cluster

    sweep = ["--policy", "bfs", "--episodes", str(a.episodes), "--shard-episodes", "1", "--delay", a.delay,
             "--loss", a.loss]
    load_start = os.getloadavg()[0]
    t = time.perf_counter()
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 4})
    cluster.add_node(num_cpus=4)
    cluster.wait_for_nodes()
    cluster_start_s = time.perf_counter() - t
    local, ray = [], []
    try:
        for _ in range(a.repeats):  # alternated, so a change in the machine's load hits both alike
            local.append(experiment(sweep, ["--parallel", str(a.parallel)], a.timeout))
            ray.append(experiment(sweep, ["--ray", cluster.address], a.timeout))
    finally:
        cluster.shutdown()
    shards = ray[0]["ray"]["shards"]
    med_local = statistics.median(r["wall_s"] for r in local)
    med_ray = statistics.median(r["wall_s"] for r in ray)
    res = {
        "cpus": os.cpu_count(), "loadavg_1min_start_end": [round(load_start, 2), round(os.getloadavg()[0], 2)],
        "command": "lunarfleet experiment " + " ".join(sweep) + " [--parallel P | --ray ADDRESS]",
        "cluster": "ray.cluster_utils: head + 1 worker node on this machine, num_cpus=4 each",
        "cluster_start_s": round(cluster_start_s, 2), "shards": shards, "repeats": a.repeats,
        "local_wall_s": [r["wall_s"] for r in local], "ray_wall_s": [r["wall_s"] for r in ray],
        "median_local_s": med_local, "median_ray_s": med_ray, "ratio_ray_over_local": round(med_ray / med_local, 3),
        # all of it, spread over the shards: the driver's fixed costs (import ray, connect, a worker
        # process per node and job) included
        "overhead_s_per_shard_all_in": round((med_ray - med_local) / shards, 3),
        # what Ray adds per shard once running: a shard's end to the next one's start on the same node
        # (each node holds one 4-CPU fleet at a time here)
        "dispatch_gap_s_median": round(statistics.median(g for r in ray for g in gaps(r["ray"]["spans"])), 3),
        "dispatch_gap_s_max": round(max(g for r in ray for g in gaps(r["ray"]["spans"])), 3),
        "first_shard_start_s": [round(min(a for _, a, _ in r["ray"]["spans"]), 2) for r in ray],
        "ray_connect_s": [r["ray"]["connect_s"] for r in ray],
        # the driver outside the shards: process start to submission, and the outputs
        "ray_fixed_s": [round(r["wall_s"] - r["ray"]["wall_s"], 2) for r in ray],
        "ray_task_s_mean": [round(r["ray"]["task_s_sum"] / shards, 2) for r in ray],
        "ray_nodes": [r["ray"]["nodes"] for r in ray], "ray_retried": [r["ray"]["retried"] for r in ray],
        "same_metrics": all(r["metrics"] == local[0]["metrics"] for r in local + ray),
    }
    print_and_save(json.dumps(res, indent=1), a.out)
    return 0 if res["same_metrics"] else 1


if __name__ == "__main__":
    sys.exit(main())
