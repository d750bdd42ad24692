"""World engine throughput (SPEC §7): batch decisions/s at 64/256/1024/4096 envs and one scalar World.

A decision is one env's `step` plus its observation (vision windows included) under `paper`
shaping, with uniform random actions. One thread: the BLAS/OpenMP pools are pinned to 1 before
numpy loads. Each figure is the median of several repeats; rates are given per wall second (the
figure SPEC compares) and per CPU second of this process (less sensitive to other load on a
shared machine).

    python benchmarks/bench_world.py --out benchmarks/results/world.json
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import datetime  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the repo root: benchmarks.machine

from benchmarks.machine import machine as host, print_and_save  # noqa: E402
from worldsim.batch import BatchWorld, MapPool  # noqa: E402
from worldsim.config import preset  # noqa: E402
from worldsim.engine import World  # noqa: E402

SPEC_TARGETS = {"batch_1024_envs_decisions_per_s": 1_000_000, "single_env_decisions_per_s": 50_000}
POOL_SEEDS = range(10_000, 10_064)  # training-style seeds: outside the validation and selection suites


def timed(run: Callable[[], int], repeats: int) -> dict:
    """Median decisions/s over `repeats` runs of `run` (which returns the decisions it made), after a warm-up."""
    run()
    wall, cpu = [], []
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        n = run()
        w1, c1 = time.perf_counter(), time.process_time()
        wall.append(n / (w1 - w0))
        cpu.append(n / max(c1 - c0, 1e-9))
    return {"decisions_per_s": round(statistics.median(wall)), "cpu_decisions_per_s": round(statistics.median(cpu)),
            "best_decisions_per_s": round(max(wall)), "repeats_decisions_per_s": [round(x) for x in wall]}


def bench_batch(pool: MapPool, n_envs: int, steps: int, repeats: int, actions: str = "random",
                observe: str = "view") -> dict:
    """step + observe for `steps` vector steps; observe 'view' (the engine's buffer) or 'out' (copied out)."""
    bw = BatchWorld(pool, n_envs, seed=0)
    rng = np.random.default_rng(0)
    acts = rng.integers(0, 7 if actions == "random" else 4, size=(steps, n_envs))
    out = np.empty_like(bw.observe())

    def run() -> int:
        for k in range(steps):
            bw.step(acts[k])
            obs = bw.observe(out) if observe == "out" else bw.observe()
        assert obs.shape == out.shape
        return steps * n_envs

    return {"n_envs": n_envs, "actions": actions, "observe": observe, **timed(run, repeats)}


def bench_scalar(decisions: int, repeats: int) -> dict:
    """World.step + World.observe() per decision, resetting on done."""
    world = World.from_seed(preset("paper"), POOL_SEEDS[0])
    acts = np.random.default_rng(0).integers(0, 7, size=decisions).tolist()

    def run() -> int:
        for a in acts:
            world.step(a)
            world.observe()
            if world.done:
                world.reset()
        return decisions

    return {"actions": "random", **timed(run, repeats)}


def machine() -> dict:
    return {**host(), "numpy": np.__version__, "load_average_at_start": [round(x, 2) for x in os.getloadavg()],
            "threads": 1, "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, help="also write the JSON here")
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    info = machine()
    cfg = preset("paper")
    t0 = time.perf_counter()
    pool = MapPool.generate(cfg, POOL_SEEDS)
    pool_s = time.perf_counter() - t0
    batch = {str(n): bench_batch(pool, n, steps=max(20, 200_000 // n), repeats=args.repeats)
             for n in (64, 256, 1024, 4096)}
    variants = {
        "observe_out_copy": bench_batch(pool, 1024, 200, args.repeats, observe="out"),
        "moves_only": bench_batch(pool, 1024, 200, args.repeats, actions="moves"),
        "potential_shaping": bench_batch(MapPool.generate(preset("paper", shaping="potential"), POOL_SEEDS[:16]),
                                         1024, 200, args.repeats),
    }
    scalar = bench_scalar(10_000, args.repeats)
    info["load_average_at_end"] = [round(x, 2) for x in os.getloadavg()]

    def meets(key: str) -> dict[str, bool]:
        return {"batch_1024_envs": batch["1024"][key] >= SPEC_TARGETS["batch_1024_envs_decisions_per_s"],
                "single_env": scalar[key] >= SPEC_TARGETS["single_env_decisions_per_s"]}

    result = {
        "benchmark": "world",
        "spec_targets": SPEC_TARGETS,
        "meets_targets": meets("decisions_per_s"),
        "meets_targets_per_cpu_second": meets("cpu_decisions_per_s"),
        "machine": info,
        "settings": {"preset": "paper", "shaping": "paper", "observation": "centralized (Eq. 12 + turn, visions "
                     "included)", "pool_maps": len(pool), "pool_build_ms_per_map": round(pool_s / len(pool) * 1e3, 2),
                     "pool_window_table_mb": round(pool.windows.nbytes / 2**20, 1), "repeats": args.repeats,
                     "batch_observe": "observe() returns the engine's read-only buffer (no copy); "
                                      "variant observe_out_copy copies it into a caller's buffer each step"},
        "batch": batch,
        "batch_1024_variants": variants,
        "single_env": scalar,
    }
    print_and_save(json.dumps(result, indent=2), args.out)


if __name__ == "__main__":
    main()
