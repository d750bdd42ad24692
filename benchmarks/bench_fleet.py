"""Fleet benchmark (SPEC §7): response time and decisions/s of the real multi-process fleet on
loopback, where the time goes, and how both grow with the number of rover processes.

Every case is a `lunarfleet launch` run (real processes, real Zenoh sessions). Policies:

- `bfs`: the full-map BFS controller, end to end (its ~1 ms of Python per decision shows).
- `playback`: the same BFS actions computed in process at reset and played back, so each
  decision costs the policy ~nothing: the fleet's own overhead (transport, wire, assembly).
- `randomwalk`: seeded random moves, for the scale runs (64x64 and 128x128 BFS in Python
  would measure the planner, not the fleet); episodes are capped at --max-decisions.

    python benchmarks/bench_fleet.py --out benchmarks/results/fleet.json   # a few minutes
    python benchmarks/bench_fleet.py --quick                               # smoke run
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from coordinator.coordinator import run_in_process  # noqa: E402
from policies.bfs import GreedyBFSPolicy  # noqa: E402
from worldsim.config import WorldConfig  # noqa: E402


class PlaybackPolicy:
    """BFS actions computed in process at reset, then played back: policy compute ~0."""

    name = "playback"
    needs_full_map = True

    def reset(self, cfg: WorldConfig, world_map, seed: int) -> None:
        self.actions = iter(run_in_process(GreedyBFSPolicy(), cfg, [seed])[0]["actions"])

    def act(self, obs: np.ndarray) -> int:
        return next(self.actions)


class RandomWalkPolicy:
    """Seeded uniform moves: a map-blind policy that costs ~nothing."""

    name = "randomwalk"
    needs_full_map = False

    def reset(self, cfg: WorldConfig, world_map, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def act(self, obs: np.ndarray) -> int:
        return int(self.rng.integers(0, 4))


POLICY = {"bfs": "bfs", "playback": "benchmarks.bench_fleet:PlaybackPolicy",
          "randomwalk": "benchmarks.bench_fleet:RandomWalkPolicy"}


def launch(name: str, preset: str, policy: str, episodes: int, extra: list[str], record: bool,
           timeout: float) -> dict:
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "s.json"
        cmd = [sys.executable, "-m", "lunarfleet.cli", "launch", "--preset", preset, "--policy", POLICY[policy],
               "--episodes", str(episodes), "--json", str(out), "--timeout", str(timeout)] + extra
        if record:
            cmd += ["--record", str(Path(d) / "r.mcap")]
        t0 = time.perf_counter()
        r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout + 120)
        if r.returncode != 0:
            return {"case": name, "error": (r.stdout + r.stderr)[-2000:]}
        s = json.loads(out.read_text())
    result = {"case": name, "preset": preset, "policy": policy, "n_rovers": s["n_rovers"], "record": record,
              "episodes": len(s["episodes"]), "success_rate": s["success_rate"], "decisions": s["decisions"],
              "decisions_per_s": s["decisions_per_s"], "response_us": s["response_us"],
              "response_parts_us": {k: {q: v.get(q) for q in ("p50", "p99")} for k, v in s["response_parts_us"].items()},
              "dropped": s["dropped"], "rss_mib": s["processes"]["rss_mib"],
              "launch_wall_s": round(time.perf_counter() - t0, 1)}
    if record:
        result["recording_ok"] = s["recording"]["ok"]
    print(json.dumps(result), file=sys.stderr, flush=True)
    return result


def repeated(repeats: int, *case, timeout: float) -> dict:
    """A case run `repeats` times: the first run's details, every run's headline, their medians
    (this machine is shared, so single runs vary)."""
    runs = [launch(*case, timeout=timeout) for _ in range(repeats)]
    ok = [r for r in runs if "error" not in r]
    if not ok:
        return runs[0]
    heads = [{"response_p50_us": r["response_us"]["p50"], "response_p99_us": r["response_us"]["p99"],
              "decisions_per_s": r["decisions_per_s"]} for r in ok]
    out = dict(ok[0], runs=heads)
    out["median_of_runs"] = {k: float(np.median([h[k] for h in heads])) for k in heads[0]}
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="small runs only (smoke test)")
    p.add_argument("--out", type=Path, help="also write the JSON here")
    p.add_argument("--scale-decisions", type=int, default=1500, help="decision cap of each scale episode")
    p.add_argument("--repeats", type=int, default=3, help="runs of each 2-rover paper case")
    args = p.parse_args()
    eps = 2 if args.quick else 20
    cases = [
        ("paper-bfs", "paper", "bfs", eps, [], False),
        ("paper-playback", "paper", "playback", eps, [], False),
        ("paper-playback-recorded", "paper", "playback", eps, [], True),
        ("paper-playback-router", "paper", "playback", eps, ["--topology", "router"], False),
    ]
    scale = [(2, "paper"), (16, "large16")] if args.quick else [(2, "paper"), (16, "large16"), (64, "large64")]
    cap = 300 if args.quick else args.scale_decisions
    for n, preset in scale:
        cases.append((f"scale-{n}", preset, "randomwalk", 1, ["--max-decisions", str(cap)], False))
    load_before = os.getloadavg()
    t0 = time.perf_counter()
    repeats = 1 if args.quick else args.repeats
    results = [repeated(repeats if c[1] == "paper" and not c[0].startswith("scale") else 1, *c, timeout=900)
               for c in cases]
    load = os.getloadavg()
    out = {"benchmark": "fleet over Zenoh on loopback (SPEC §7)", "command": " ".join(["python"] + sys.argv),
           "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                       "loadavg_1_5_15_before": [round(x, 2) for x in load_before],
                       "loadavg_1_5_15_after": [round(x, 2) for x in load],
                       "note": "shared 2-core VM: loadavg_1_5_15_before tells whether other jobs ran; the 64-rover case loads the machine by itself"},
           "targets": {"response_p50_us": 1000, "response_p99_us": 3000, "decisions_per_s_2_rovers": 1000},
           "wall_s": round(time.perf_counter() - t0, 1), "cases": results,
           "scale": [{"n_rovers": r.get("n_rovers"), "rover_rss_mib_mean": r.get("rss_mib", {}).get("rover_mean"),
                      "response_p50_us": r.get("response_us", {}).get("p50"),
                      "response_p99_us": r.get("response_us", {}).get("p99"),
                      "decisions_per_s": r.get("decisions_per_s")} for r in results if r["case"].startswith("scale")]}
    text = json.dumps(out, indent=1)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
