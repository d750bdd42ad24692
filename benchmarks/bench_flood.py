"""A flood does not stall the fleet: the same run of `bfs` on `paper` with a recording, alone and with a
peer beside it (`benchmarks/flood.py`, its own process and Zenoh session) putting 50,000 messages/s on
rover 0's keys (obs, act, share, belief: the keys rover 0 may put on under the ACL; `--secure` off)
from the first decision to the run's exit.

Per repeat, on a fresh seed: the run alone, then flooded. Reported: decisions/s (median of the repeats)
and their ratio (the target: flooded >= half of alone), whether the flooded episodes are the lone
run's, the drops each process counted, the flooder's real rate, and every process's peak RSS alone,
flooded, and flooded for `--long` times as many episodes (bounded: the long flood's peak within 10% of
the short one's). Prints one JSON object with the machine's CPU and its load before and after.

    python benchmarks/bench_flood.py --episodes 20 --repeats 3 --out benchmarks/results/flood.json
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.machine import machine, print_and_save  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run(episodes: int, seed: int, rate: float | None) -> dict:
    """One launch (flooded at `rate` messages/s when given): its rate, episodes, drops and memory."""
    port, name = free_port(), f"flood{uuid.uuid4().hex[:8]}"
    with tempfile.TemporaryDirectory(prefix="bench-flood-") as tmp:
        out = Path(tmp) / "run.json"
        cmd = [sys.executable, "-m", "lunarfleet.cli", "launch", "--preset", "paper", "--policy", "bfs",
               "--episodes", str(episodes), "--seed", str(seed), "--port", str(port), "--run", name,
               "--record", str(Path(tmp) / "run.mcap"), "--json", str(out), "--timeout", "3600", "--no-progress"]
        flooder = None
        if rate:
            flooder = subprocess.Popen([sys.executable, str(ROOT / "benchmarks" / "flood.py"), "--connect",
                                        f"tcp/127.0.0.1:{port}", "--prefix", f"lunar/{name}", "--rate", str(rate)],
                                       stdout=subprocess.PIPE, text=True)
        t0 = time.perf_counter()
        p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        flood = None
        if flooder is not None:
            try:
                flooder.terminate()
                flood = json.loads(flooder.communicate(timeout=30)[0])
            except (subprocess.TimeoutExpired, json.JSONDecodeError):
                flooder.kill()
                raise SystemExit("error: the flooder did not finish with its JSON") from None
        if not out.exists():
            raise SystemExit(f"error: {' '.join(cmd)} exited with {p.returncode} and no summary: {p.stderr[-2000:]}")
        s = json.loads(out.read_text())
        return {"exit_code": p.returncode, "episodes": s["episodes_done"], "decisions": s["decisions"],
                "success_rate": s["success_rate"], "decisions_per_s": s["decisions_per_s"], "wall_s": round(wall, 1),
                "actions": [ep["actions"] for ep in s["episodes"]], "double_applied": s["protocol"]["double_applied"],
                "dropped": {role: sum(d.values()) for role, d in s["dropped"].items()},
                "recording_ok": s.get("recording", {}).get("ok"), "rss_mib": s["processes"]["rss_mib"],
                "restarts": s["processes"]["restarts"], "flood": flood}


def strip(r: dict) -> dict:
    return {k: v for k, v in r.items() if k != "actions"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rate", type=float, default=50_000.0, help="the flood's messages per second")
    ap.add_argument("--long", type=int, default=3, help="the memory check's long flood: this many times --episodes")
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--out", help="also write the JSON here")
    args = ap.parse_args()
    load_before = os.getloadavg()
    pairs = []
    for r in range(args.repeats):
        seed = args.seed + 1000 * r
        alone, flooded = run(args.episodes, seed, None), run(args.episodes, seed, args.rate)
        pairs.append({"seed": seed, "alone": alone, "flooded": flooded,
                      "episodes_unchanged": flooded["actions"] == alone["actions"]})
    long = run(args.episodes * args.long, args.seed, args.rate)
    short = pairs[0]["flooded"]["rss_mib"]
    alone_rate = statistics.median(p["alone"]["decisions_per_s"] for p in pairs)
    flooded_rate = statistics.median(p["flooded"]["decisions_per_s"] for p in pairs)
    growth = {role: round(long["rss_mib"][role] / short[role] - 1, 3) for role in short if short[role]}
    print_and_save(json.dumps({
        "benchmark": "flood", "machine": machine(), "load_before": load_before, "load_after": os.getloadavg(),
        "command": "python benchmarks/bench_flood.py " + " ".join(sys.argv[1:]), "rate": args.rate,
        "decisions_per_s": {"alone": alone_rate, "flooded": flooded_rate, "ratio": round(flooded_rate / alone_rate, 3)},
        "slowed_by_at_most_half": flooded_rate >= alone_rate / 2,
        "episodes_unchanged": all(p["episodes_unchanged"] for p in pairs),
        "memory_growth_long_vs_short_flood": growth, "memory_bounded": all(g <= 0.10 for g in growth.values()),
        "runs": [{"seed": p["seed"], "alone": strip(p["alone"]), "flooded": strip(p["flooded"]),
                  "episodes_unchanged": p["episodes_unchanged"]} for p in pairs],
        "long_flood": strip(long)}, indent=1), args.out)


if __name__ == "__main__":
    main()
