"""Policy benchmarks (SPEC §7), JSON out: in-process decision latency at batch 1 (p50, p99)
of the shipped Rainbow policies (features + network, everything the coordinator runs per
decision: `rainbow`, the end-to-end `rainbow-e2e`, the guided `rainbow-guided`), the memory
of a fresh process that loads each and plays one episode (peak RSS; the coordinator's
share of the policy), multi-agent A* plan time per `paper` map, the BFS controller for
reference, and the shipped checkpoints' training cost (decisions and wall time until 95%
selection success, recorded by `lunarfleet train`); and `rainbow-fleet`: per decision on `paper`
(the network alone) and, on `large64`, one round of 64 decisions as its shield batches them
(every rover's crop and one forward pass of 64 rows).

    python benchmarks/bench_policies.py --out benchmarks/results/policies.json
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repo root: benchmarks.machine
from policies.registry import load_policy  # noqa: E402
from worldsim.config import VALIDATION_SEEDS, preset  # noqa: E402
from benchmarks.machine import machine as machine_info, print_and_save  # noqa: E402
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


_RSS = """
import sys
from experiments.evaluate import run_episode
from policies.registry import load_policy
from worldsim.config import preset
run_episode(load_policy(sys.argv[1]), preset("paper"), 1000)
hwm = next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmHWM:"))
print(hwm / 1024, "torch" in sys.modules, "numba" in sys.modules)
"""


def process_memory(name: str) -> dict:
    """Peak RSS (VmHWM: getrusage's maxrss keeps the parent's across exec) of a fresh Python process
    that loads the policy and plays one validation episode."""
    r = subprocess.run([sys.executable, "-c", _RSS, name], capture_output=True, text=True, timeout=300, check=True)
    rss, torch, numba = r.stdout.split()
    return {"peak_rss_mib": round(float(rss), 1), "imports_torch": torch == "True", "imports_numba": numba == "True"}


def fleet_round_latency(seeds, rounds: int) -> dict:
    """rainbow-fleet on large64 along real episodes played by the shielded policy itself: the wall time of a whole
    round, its 64 decisions (`round_*`: the batched crops, both forward passes, the shield's plan and every act),
    and of the network's part alone (`p50_ms` ...: one round's batched crops and forward pass, timed beside)."""
    policy = load_policy("rainbow-fleet")
    cfg = preset("large64")
    net, whole = [], []
    for s in seeds:
        w = World(cfg, generate(cfg, s))
        policy.reset(cfg, None, s)
        spent = 0
        for _ in range(rounds * cfg.n_rovers):
            obs = w.observe()
            if w.turn == 0:
                t = time.perf_counter_ns()
                policy.q_values(policy.tracker.features_all(obs))
                net.append(time.perf_counter_ns() - t)
                policy.tracker.visits[0] -= policy.tracker.visits[0] > 0  # undo the timed pass's visit counts
            t = time.perf_counter_ns()
            a = policy.act(obs)
            spent += time.perf_counter_ns() - t
            if w.turn == cfg.n_rovers - 1:
                whole.append(spent)
                spent = 0
            w.step(a)
    ms, round_ms = np.array(net[2:]) / 1e6, np.array(whole[2:]) / 1e6
    return {"rounds": int(len(ms)), "rovers": cfg.n_rovers, "p50_ms": float(np.median(ms)),
            "p99_ms": float(np.percentile(ms, 99)), "max_ms": float(ms.max()),
            "round_p50_ms": float(np.median(round_ms)), "round_p99_ms": float(np.percentile(round_ms, 99)),
            "round_max_ms": float(round_ms.max())}


def machine_speed() -> dict:
    """Yardsticks of this machine's speed right now (a shared VM varies ~2x between hours): a fixed
    pure-Python loop and a fixed float32 matvec of the policy's size, to read the latencies against."""
    t = time.perf_counter()
    s = 0
    for i in range(1_000_000):
        s += i
    loop_ms = (time.perf_counter() - t) * 1e3
    a, x = np.ones((256, 707), dtype=np.float32), np.ones((1, 256), dtype=np.float32)
    ts = []
    for _ in range(5000):
        t0 = time.perf_counter_ns()
        x @ a
        ts.append(time.perf_counter_ns() - t0)
    return {"python_loop_1e6_ms": round(loop_ms, 1), "matvec_256x707_p50_us": round(float(np.median(ts)) / 1e3, 2)}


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
    ap.add_argument("--repeats", type=int, default=3, help="passes over the latency maps (all decisions pooled)")
    ap.add_argument("--fleet-only", action="store_true",
                    help="only rainbow-fleet's rows (paper per decision, large64 per round) beside belief-greedy")
    args = ap.parse_args()
    seeds = list(VALIDATION_SEEDS)[: args.maps]
    if args.fleet_only:
        fleet = {"machine": {**machine_info(), "threads": 1}, "machine_speed_before": machine_speed(),
                 "targets": {"fleet_paper_decision_p50_us": 150, "fleet_large64_round_p50_ms": 5},
                 "decision": {name: decision_latency(name, seeds[:50], args.repeats)
                              for name in ("rainbow-fleet", "belief-greedy")},
                 "fleet_large64_round": fleet_round_latency([1000, 1001], rounds=40),
                 "machine_speed_after": machine_speed()}
        return print_and_save(json.dumps(fleet, indent=2), args.out)
    shipped = ["rainbow", "rainbow-e2e", "rainbow-guided"]
    out = {
        "machine": {**machine_info(), "threads": 1},
        "targets": {"fleet_paper_decision_p50_us": 150, "fleet_large64_round_p50_ms": 5, "decision_p50_us": 100, "decision_p99_us": 300, "peak_rss_mib": 120, "astar_plan_ms": 5,
                    "train_decisions_to_95": 2_000_000, "train_wall_s_to_95": 1800},
        "machine_speed_before": machine_speed(),
        "decision": {name: decision_latency(name, seeds[:50], args.repeats)
                     for name in shipped + ["rainbow-fleet", "belief-greedy"]},
        "fleet_large64_round": fleet_round_latency([1000, 1001], rounds=40),
        "memory": {name: process_memory(name) for name in shipped + ["belief-greedy"]},
        "bfs_decision": decision_latency("bfs", seeds[:20], 1),
        "astar_plan": astar_plan_time(seeds),
        "machine_speed_after": machine_speed(),
        "training": {name: {k: load_policy(name).meta["train"].get(k) for k in ("first_95", "decisions", "wall_s",
                                                                              "command", "seed")} for name in shipped},
    }
    print_and_save(json.dumps(out, indent=2), args.out)


if __name__ == "__main__":
    main()
