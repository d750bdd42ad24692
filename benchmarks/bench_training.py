"""Training throughput (SPEC §7: >= 5,000 decisions/s at >= 4 replayed samples per decision on 2 cores).

Each configuration is a real `policies.learned.train.train` run on `paper` maps: acting on the batch engine
(or the scalar one, for reference), n-step transitions into prioritized replay, Rainbow updates.
Figures are measured while learning (after `learning_starts`, evaluations excluded) and come from
the run's own summary: env decisions/s, updates/s, replayed samples per decision, wall time per 1e6
decisions. `side-by-side` runs two one-thread seeds at once and sums them: how this project trains
three seeds on two cores. Each figure is the median of `--repeats` runs; the load average is kept,
and so are the CPU model and flags and the precision each configuration resolved to
(`precision="auto"` is bfloat16 only on a CPU with amx_bf16 or avx512_bf16).

    python benchmarks/bench_training.py --out benchmarks/results/training.json
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the repo root: benchmarks.machine

from benchmarks.machine import machine, print_and_save  # noqa: E402
from policies.learned.rainbow import PAPER_EXPERIMENT, RainbowConfig  # noqa: E402

CONFIGS: dict[str, dict] = {
    # the shipped paper-experiment settings (batch 512, the CPU's precision, one torch thread), alone on the machine
    "paper-experiment": {},
    "paper-experiment-2threads": {"torch_threads": 2},
    # each precision forced, whatever the CPU runs natively
    "batch256-bf16-2threads": {"batch_size": 256, "precision": "bf16", "torch_threads": 2},
    "fp32-2threads": {"precision": "fp32", "torch_threads": 2},
    # the previous trainer's set-up: scalar engine, float32 learner, for the ratio
    "scalar-fp32-2threads": {"engine": "scalar", "precision": "fp32", "torch_threads": 2, "n_envs": 64,
                             "batch_size": 256, "replay_ratio": 4.0},
}


def start(name: str, decisions: int, seed: int) -> subprocess.Popen:
    """One training run in its own process (a fresh torch thread pool and memory), its summary back."""
    changes = {**CONFIGS[name], "total_decisions": decisions, "seed": seed, "n_train_maps": 200,
               "eval_every": 10 ** 9, "eval_maps": 2}
    cfg = RainbowConfig(**{**PAPER_EXPERIMENT.to_dict(), "hidden": PAPER_EXPERIMENT.hidden, **changes})
    with tempfile.TemporaryDirectory() as tmp:
        code = ("import json, sys; from pathlib import Path; from policies.learned.rainbow import RainbowConfig; "
                "from policies.learned.train import train; c = json.loads(sys.argv[1]); c['hidden'] = tuple(c['hidden']); "
                "print(json.dumps(train(RainbowConfig(**c), Path(sys.argv[2]), progress=False)))")
        env = {**os.environ, "OMP_NUM_THREADS": str(cfg.torch_threads)}
        return subprocess.Popen([sys.executable, "-c", code, json.dumps(cfg.to_dict()), tmp], env=env,
                                stdout=subprocess.PIPE, text=True)


def finish(proc) -> dict:
    out, _ = proc.communicate()
    if proc.returncode:
        raise SystemExit(f"bench_training: a training run failed (exit {proc.returncode})")
    s = json.loads(out.strip().splitlines()[-1])
    return {k: s[k] for k in ("decisions_per_s", "updates_per_s", "replayed_samples_per_decision", "precision")}


def measure(name: str, decisions: int, repeats: int) -> dict:
    runs = []
    for r in range(repeats):
        if name == "side-by-side":  # two one-thread seeds at once: their summed throughput
            a, b = (finish(p) for p in [start("paper-experiment", decisions, 1 + 2 * r),
                                        start("paper-experiment", decisions, 2 + 2 * r)])
            runs.append({"decisions_per_s": a["decisions_per_s"] + b["decisions_per_s"],
                         "updates_per_s": a["updates_per_s"] + b["updates_per_s"],
                         "replayed_samples_per_decision": a["replayed_samples_per_decision"],
                         "precision": a["precision"]})
        else:
            runs.append(finish(start(name, decisions, 1 + r)))
    med = {k: statistics.median(x[k] for x in runs) for k in runs[0] if k != "precision"}
    cfg = {**PAPER_EXPERIMENT.to_dict(), **CONFIGS.get(name, {})}
    return {**med, "wall_s_per_1e6_decisions": round(1e6 / med["decisions_per_s"], 1),
            "meets_target": med["decisions_per_s"] >= 5000 and med["replayed_samples_per_decision"] >= 4,
            "settings": {k: cfg[k] for k in ("engine", "n_envs", "batch_size", "replay_ratio", "atoms", "hidden",
                                             "precision", "torch_threads")},
            "precision_resolved": runs[0]["precision"],
            "runs": runs}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--decisions", type=int, default=150_000, help="decisions per run, 20,000 of them before learning")
    p.add_argument("--repeats", type=int, default=3, help="runs per configuration (median)")
    p.add_argument("--configs", nargs="+", default=list(CONFIGS) + ["side-by-side"],
                   choices=list(CONFIGS) + ["side-by-side"])
    p.add_argument("--out", type=Path, help="write the JSON here too")
    p.add_argument("--notes", default="", help="what the figures need beside them, e.g. the other jobs sharing the CPU")
    args = p.parse_args()
    load_before = os.getloadavg()
    results = {name: measure(name, args.decisions, args.repeats) for name in args.configs}
    out = {"benchmark": "training", "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
           "target": {"decisions_per_s": 5000, "replayed_samples_per_decision": 4},
           "decisions_per_run": args.decisions, "repeats": args.repeats, "notes": args.notes, "configs": results,
           "machine": {**machine(), "loadavg_before": load_before, "loadavg_after": os.getloadavg()}}
    print_and_save(json.dumps(out, indent=2), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
