"""A real fleet on the large presets: one OS process per rover (64 on large64), the default policy.

Runs `lunarfleet launch --preset P --episodes K --json ...` per preset (and per `--modes`) and prints
one JSON object: success, wall time per episode, decisions/s, response p50/p99, stale decisions, peak
memory per process kind and the time to start and stop the processes, with the machine it ran on and
its load around each launch; a launch that fails is a row with its error (counted in `medians`).

    python benchmarks/bench_large_fleet.py --out benchmarks/results/large_fleet.json
    python benchmarks/bench_large_fleet.py --presets large64,large16 --policy rainbow-fleet --episodes 1 \
        --modes centralized,decentralized --max-decisions 3000 --out benchmarks/results/large_fleet_modes.json
                                 # one policy deciding centrally, then on board each rover process (--repeats 3:
                                 # each launch three times in turn, medians in `medians`)
    python benchmarks/bench_large_fleet.py --presets large64 --episodes 1 --loss 0.1 \
        --out benchmarks/results/large_fleet_loss.json          # 64 rover processes, 10% loss on every link
    python benchmarks/bench_large_fleet.py --presets large64 --episodes 1 --loss 0.1 --max-decisions 3000 \
        --rto-min-ms 50,5 --out benchmarks/results/large_fleet_loss_floor.json   # the re-send timeout's floor
    python benchmarks/bench_large_fleet.py --presets large64 --episodes 1 --loss 0.1 --max-decisions 3000 \
        --seeds 1000,2000,3000 --out benchmarks/results/large_fleet_loss_maps.json  # three maps, their medians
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
sys.path.insert(0, str(ROOT))

from benchmarks.machine import machine, print_and_save  # noqa: E402


def run(preset: str, episodes: int, seed: int, timeout: float, mode: str | None = None,
        policy: str | None = None, max_decisions: int | None = None, extra: list[str] = ()) -> dict:
    with tempfile.TemporaryDirectory(prefix="bench-large-") as tmp:
        out = Path(tmp) / "run.json"
        cmd = [sys.executable, "-m", "lunarfleet.cli", "launch", "--preset", preset, "--episodes", str(episodes),
               "--seed", str(seed), "--timeout", str(timeout)]
        cmd += (["--mode", mode] if mode else []) + (["--policy", policy] if policy else [])
        cmd += (["--max-decisions", str(max_decisions)] if max_decisions else []) + list(extra) + ["--json", str(out)]
        load = [round(x, 2) for x in os.getloadavg()]
        t = time.perf_counter()
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout + 120)
        wall = time.perf_counter() - t
        load_after = [round(x, 2) for x in os.getloadavg()]
        if r.returncode != 0 or not out.exists():
            return {"preset": preset, "mode": mode, "error": f"launch exited {r.returncode}",
                    "launch_wall_s": round(wall, 1), "loadavg_before": load, "tail": (r.stdout + r.stderr)[-2000:]}
        d = json.loads(out.read_text())
    eps = d["episodes"]
    return {"preset": preset, "mode": d.get("mode", "centralized"), "policy": d["policy"], "n_rovers": d["n_rovers"],
            "episodes": len(eps),
            "success_rate": d["success_rate"], "decisions": d["decisions"], "decisions_per_s": d["decisions_per_s"],
            "launch_wall_s": round(wall, 1), "run_wall_s": d["run_wall_s"],
            # starting every process and stopping them: launch's wall time less the run's
            "start_stop_s": round(wall - d["run_wall_s"], 1), "loadavg_before": load, "loadavg_after": load_after,
            "episode_wall_s": [round(e["wall_ms"] / 1e3, 1) for e in eps],
            "episode_decisions": [e["metrics"]["decisions"] for e in eps],
            "response_us": {k: d["response_us"][k] for k in ("p50", "p90", "p99", "max")},
            "hops_us_p50": {k: v.get("p50") for k, v in d["response_parts_us"].items()} if d.get("response_parts_us") else None,
            "rss_mib": d["processes"]["rss_mib"], "processes": d["n_rovers"] + 3,
            "protocol": {k: d["protocol"].get(k) for k in ("safe_stops", "applied", "double_applied", "stale_decisions")},
            "resends": d["protocol"]["retransmits"], "impaired": d["protocol"]["impaired"],
            "command": "lunarfleet launch " + " ".join(cmd[4:-2])}


def medians(runs: list[dict]) -> list[dict]:
    """Per preset and mode: the median over its launches of rate, response, rover memory and start time, and how
    many launches failed."""
    out = []
    for preset, mode in dict.fromkeys((r["preset"], r.get("mode")) for r in runs):
        mine = [r for r in runs if (r["preset"], r.get("mode")) == (preset, mode)]
        ok = [r for r in mine if "error" not in r]
        med = lambda f: statistics.median(f(r) for r in ok) if ok else None  # noqa: E731
        out.append({"preset": preset, "mode": mode, "launches": len(mine), "failed": len(mine) - len(ok),
                    "decisions_per_s": med(lambda r: r["decisions_per_s"]),
                    "response_p50_us": med(lambda r: r["response_us"]["p50"]),
                    "response_p99_us": med(lambda r: r["response_us"]["p99"]),
                    "rover_rss_mean_mib": med(lambda r: r["rss_mib"]["rover_mean"]),
                    "rover_rss_max_mib": med(lambda r: r["rss_mib"]["rover_max"]),
                    "start_stop_s": med(lambda r: r["start_stop_s"])})
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--presets", default="large16,large64")
    p.add_argument("--episodes", type=int, default=2, help="episodes per preset (maps SEED, SEED+1, ...)")
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--seeds", help="comma-separated first maps, one launch each (overrides --seed; medians over them)")
    p.add_argument("--timeout", type=float, default=1800.0, help="per launch, seconds")
    p.add_argument("--modes", help="comma-separated launch --mode values, each run per preset (default: launch's)")
    p.add_argument("--policy", help="launch --policy (default: each preset's)")
    p.add_argument("--max-decisions", type=int, help="launch --max-decisions: cap each episode (default: the preset's)")
    p.add_argument("--topology", choices=("peer", "router"), help="launch --topology (default: launch's, peer)")
    p.add_argument("--loss", help="launch --loss: every link drops this share of its messages")
    p.add_argument("--rto-min-ms", help="launch --rto-min-ms: the re-send timeout's floor, comma-separated values "
                                        "each run (default: launch's)")
    p.add_argument("--repeats", type=int, default=1, help="launches per preset and mode, run in turn (medians in "
                                                          "`medians`)")
    p.add_argument("--out", type=Path, help="also write the JSON here")
    a = p.parse_args()
    modes = a.modes.split(",") if a.modes else [None]
    before = os.getloadavg()
    loss = (["--loss", a.loss] if a.loss else []) + (["--topology", a.topology] if a.topology else [])
    floors = [["--rto-min-ms", f] for f in a.rto_min_ms.split(",")] if a.rto_min_ms else [[]]
    seeds = [int(x) for x in a.seeds.split(",")] if a.seeds else [a.seed]
    runs = [run(x, a.episodes, seed, a.timeout, m, a.policy, a.max_decisions, loss + floor)
            for _ in range(a.repeats) for seed in seeds for x in a.presets.split(",") for m in modes
            for floor in floors]
    res = {"command": "python benchmarks/bench_large_fleet.py " + " ".join(sys.argv[1:]),
           "machine": {**machine(), "loadavg_1_5_15_before": [round(x, 2) for x in before],
                                    "loadavg_1_5_15_after": [round(x, 2) for x in os.getloadavg()]}, "cpus": os.cpu_count(),
           "medians": medians(runs), "runs": runs}
    print_and_save(json.dumps(res, indent=1), a.out)
    return 0 if all("error" not in r for r in res["runs"]) else 1


if __name__ == "__main__":
    sys.exit(main())
