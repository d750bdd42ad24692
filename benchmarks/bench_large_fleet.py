"""A real fleet on the large presets: one OS process per rover (64 on large64), the default policy.

Runs `lunarfleet launch --preset P --episodes K --json ...` per preset and prints one JSON object:
success, wall time per episode, decisions/s, response p50/p99 and peak memory per process kind.

    python benchmarks/bench_large_fleet.py --out benchmarks/results/large_fleet.json
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def run(preset: str, episodes: int, seed: int, timeout: float) -> dict:
    with tempfile.TemporaryDirectory(prefix="bench-large-") as tmp:
        out = Path(tmp) / "run.json"
        cmd = [sys.executable, "-m", "lunarfleet.cli", "launch", "--preset", preset, "--episodes", str(episodes),
               "--seed", str(seed), "--timeout", str(timeout), "--json", str(out)]
        t = time.perf_counter()
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout + 120)
        wall = time.perf_counter() - t
        if r.returncode != 0 or not out.exists():
            return {"preset": preset, "error": f"launch exited {r.returncode}", "tail": (r.stdout + r.stderr)[-2000:]}
        d = json.loads(out.read_text())
    eps = d["episodes"]
    return {"preset": preset, "policy": d["policy"], "n_rovers": d["n_rovers"], "episodes": len(eps),
            "success_rate": d["success_rate"], "decisions": d["decisions"], "decisions_per_s": d["decisions_per_s"],
            "launch_wall_s": round(wall, 1), "run_wall_s": d["run_wall_s"],
            "episode_wall_s": [round(e["wall_ms"] / 1e3, 1) for e in eps],
            "episode_decisions": [e["metrics"]["decisions"] for e in eps],
            "response_us": {k: d["response_us"][k] for k in ("p50", "p90", "p99", "max")},
            "hops_us_p50": {k: v.get("p50") for k, v in d["response_parts_us"].items()} if d.get("response_parts_us") else None,
            "rss_mib": d["processes"]["rss_mib"], "processes": d["n_rovers"] + 3,
            "protocol": {k: d["protocol"][k] for k in ("safe_stops", "applied", "double_applied")},
            "command": "lunarfleet launch " + " ".join(cmd[4:-2])}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--presets", default="large16,large64")
    p.add_argument("--episodes", type=int, default=2, help="episodes per preset (maps SEED, SEED+1, ...)")
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--timeout", type=float, default=1800.0, help="per launch, seconds")
    p.add_argument("--out", type=Path, help="also write the JSON here")
    a = p.parse_args()
    res = {"cpus": os.cpu_count(), "runs": [run(x, a.episodes, a.seed, a.timeout) for x in a.presets.split(",")]}
    text = json.dumps(res, indent=1)
    print(text)
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(text + "\n")
    return 0 if all("error" not in r for r in res["runs"]) else 1


if __name__ == "__main__":
    sys.exit(main())
