"""Policy benchmarks (SPEC §7), JSON out: in-process decision latency at batch 1 (p50, p99)
of the shipped Rainbow policy (belief features + network, everything the coordinator runs
per decision), multi-agent A* plan time per `paper` map, the BFS controller for
reference, and the shipped checkpoint's training cost (decisions and wall time until 95%
selection success, recorded by `lunarfleet train`).

    python benchmarks/bench_policies.py --out benchmarks/results/policies.json
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from policies.registry import load_policy  # noqa: E402
from worldsim.config import VALIDATION_SEEDS, preset  # noqa: E402
from worldsim.engine import World  # noqa: E402
from worldsim.maps import generate  # noqa: E402


def decision_latency(name: str, seeds, repeats: int) -> dict:
    """Per-decision wall time of policy.act() along real episodes (the world's time excluded)."""
    policy = load_policy(name)
    cfg = preset("paper")
    times = []
    for _ in range(repeats):
        for s in seeds:
            w = World(cfg, generate(cfg, s))
            policy.reset(cfg, w.map if policy.needs_full_map else None, s)
            while not w.done:
                obs = w.observe()
                t = time.perf_counter_ns()
                a = policy.act(obs)
                times.append(time.perf_counter_ns() - t)
                w.step(a)
    us = np.array(times[100:]) / 1e3  # the first decisions warm caches and compiled kernels
    return {"decisions": int(len(us)), "p50_us": float(np.median(us)), "p90_us": float(np.percentile(us, 90)),
            "p99_us": float(np.percentile(us, 99)), "max_us": float(us.max())}


def astar_plan_time(seeds) -> dict:
    policy = load_policy("astar")
    cfg = preset("paper")
    policy.reset(cfg, generate(cfg, 2000), 2000)  # compile the Dijkstra kernel
    ms = []
    for s in seeds:
        m = generate(cfg, s)
        t = time.perf_counter()
        policy.reset(cfg, m, s)
        ms.append((time.perf_counter() - t) * 1e3)
    ms = np.array(ms)
    return {"plans": int(len(ms)), "p50_ms": float(np.median(ms)), "p90_ms": float(np.percentile(ms, 90)),
            "p99_ms": float(np.percentile(ms, 99)), "max_ms": float(ms.max())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", help="also write the JSON here")
    ap.add_argument("--maps", type=int, default=200, help="validation maps to use")
    args = ap.parse_args()
    seeds = list(VALIDATION_SEEDS)[: args.maps]
    rainbow = load_policy("rainbow")
    train = rainbow.meta["train"]
    out = {
        "machine": {"python": platform.python_version(), "processor": platform.processor() or platform.machine(),
                    "cpus": os.cpu_count(), "threads": 1},
        "targets": {"decision_p50_us": 100, "decision_p99_us": 300, "astar_plan_ms": 5,
                    "train_decisions_to_95": 2_000_000, "train_wall_s_to_95": 1800},
        "rainbow_decision": decision_latency("rainbow", seeds[:50], 1),
        "bfs_decision": decision_latency("bfs", seeds[:20], 1),
        "astar_plan": astar_plan_time(seeds),
        "rainbow_training": {"first_95_selection": train.get("first_95"), "decisions": train.get("decisions"),
                             "wall_s": train.get("wall_s"), "command": train.get("command"), "seed": train.get("seed")},
    }
    text = json.dumps(out, indent=2)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
