"""Memory against run length: the peak RSS of every process of a fleet (world, coordinator, rovers,
recorder) for a short and a long run of the same fast policy, and how much the long one grew.

Each run is `lunarfleet launch --preset paper --policy bfs --episodes N --record ... --json ...`; the
launcher samples each child's RSS while it runs (its `processes.rss_mib`) and the private part of it
(`processes.rss_anon_mib`, RssAnon: without the pages of shared libraries such as Zenoh's 33 MB one, which
a process touches more of over time and which are the kernel's to share and drop). The target: a long
run's peak within 10% of the short one's for every process (a run's memory does not grow with its length).
`--max-decisions K` caps every episode at K decisions, so 10,000 episodes take minutes instead of hours.
What grows with a run's episodes grows the same however short they are; what grows with its decisions
(the slots a Zenoh ring fills, up to its 8,192) reaches its bound in such a run too; what grows with
time (the recorder's MCAP chunk index, an entry per flush) is less in a short run, so each process's
growth is also given per episode and per second of the run (`*_growth_per_episode_kib`, `*_per_s_kib`)
to extrapolate from. Also the launch command's own peak (`launch_tree_maxrss_mib`, from wait4: the
largest of the launcher and its children, the launcher where it exceeds every child's peak; it reads
the recording back at the end) and the summary's size. Prints one JSON object with the machine's CPU
and its load average before and after.

    python benchmarks/bench_memory.py --episodes 100,10000 --max-decisions 5 --out benchmarks/results/memory.json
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

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.machine import machine, print_and_save  # noqa: E402


def launch(cmd: list[str], log: Path) -> tuple[int, float]:
    """Run `cmd` (its output into `log`); its exit status and the peak RSS (MiB) of it and its children."""
    with open(log, "w") as f:
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT)
        _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    return proc.returncode, round(usage.ru_maxrss / 1024, 1)  # KiB on Linux


def run(episodes: int, policy: str, seed: int, record: bool, max_decisions: int | None) -> dict:
    """One fleet run's peak RSS per process, its wall time and what it played."""
    with tempfile.TemporaryDirectory(prefix="bench-memory-") as tmp:
        out, log = Path(tmp) / "run.json", Path(tmp) / "launch.log"
        cmd = [sys.executable, "-m", "lunarfleet.cli", "launch", "--preset", "paper", "--policy", policy,
               "--episodes", str(episodes), "--seed", str(seed), "--json", str(out), "--timeout", "7200",
               "--no-progress"]
        if max_decisions:
            cmd += ["--max-decisions", str(max_decisions)]
        if record:
            cmd += ["--record", str(Path(tmp) / "run.mcap")]
        t0 = time.perf_counter()
        rc, tree_peak = launch(cmd, log)
        wall = time.perf_counter() - t0
        if rc:
            raise SystemExit(f"error: {' '.join(cmd)} exited with {rc}: {log.read_text()[-2000:]}")
        s = json.loads(out.read_text())
        return {"episodes": s["episodes_done"], "decisions": s["decisions"], "success_rate": s["success_rate"],
                "decisions_per_s": s["decisions_per_s"], "run_wall_s": s["run_wall_s"], "wall_s": round(wall, 1),
                "summary_bytes": out.stat().st_size, "recording_bytes": s.get("recording", {}).get("bytes"),
                "recording_ok": s.get("recording", {}).get("ok"), "rss_mib": s["processes"]["rss_mib"],
                "rss_anon_mib": s["processes"]["rss_anon_mib"], "launch_tree_maxrss_mib": tree_peak}


def growth_of(runs: list[dict], field: str) -> dict[str, float]:
    """Each process's peak in the longest run against the shortest, as a fraction (0.1: 10% more)."""
    short, long = runs[0][field], runs[-1][field]
    return {role: round(long[role] / short[role] - 1, 3) for role in short if role in long and short[role]}


def slope_of(runs: list[dict], field: str, per: str) -> dict[str, float]:
    """Each process's peak growth from the shortest run to the longest, in KiB per episode or per second
    of the run (`per`: "episodes" or "run_wall_s"): what extrapolates to a longer run."""
    short, long = runs[0], runs[-1]
    span = long[per] - short[per]
    return {role: round((long[field][role] - short[field][role]) * 1024 / span, 3)
            for role in short[field] if role in long[field]} if span else {}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", default="100,1000", help="the short and the long run's episodes, comma-separated")
    ap.add_argument("--policy", default="bfs")
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--no-record", action="store_true", help="no recorder in the runs")
    ap.add_argument("--max-decisions", type=int, help="cap every episode at this many decisions (short episodes)")
    ap.add_argument("--out", help="also write the JSON here")
    args = ap.parse_args()
    lengths = [int(x) for x in args.episodes.split(",")]
    load_before = os.getloadavg()
    runs = [run(n, args.policy, args.seed, not args.no_record, args.max_decisions) for n in lengths]
    growth, anon = growth_of(runs, "rss_mib"), growth_of(runs, "rss_anon_mib")
    print_and_save(json.dumps({
        "benchmark": "memory", "machine": machine(), "load_before": load_before, "load_after": os.getloadavg(),
        "command": "python benchmarks/bench_memory.py " + " ".join(sys.argv[1:]), "policy": args.policy,
        "max_decisions": args.max_decisions, "runs": runs, "growth_long_vs_short": growth, "within_10_percent": all(g <= 0.10 for g in growth.values()),
        "anon_growth_long_vs_short": anon, "anon_within_10_percent": all(g <= 0.10 for g in anon.values()),
        "rss_growth_per_episode_kib": slope_of(runs, "rss_mib", "episodes"),
        "rss_growth_per_s_kib": slope_of(runs, "rss_mib", "run_wall_s"),
        "anon_growth_per_episode_kib": slope_of(runs, "rss_anon_mib", "episodes"),
        "anon_growth_per_s_kib": slope_of(runs, "rss_anon_mib", "run_wall_s")},
        indent=1), args.out)


if __name__ == "__main__":
    main()
