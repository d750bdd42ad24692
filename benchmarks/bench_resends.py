"""Re-sends against real losses: how many commands and visions a fleet re-sends per decision, on
clean links beside busy processes (where every re-send is spurious: nothing was lost, an answer was
only late) and on lossy ones (where re-sends repair losses and a timer that backs off too far slows
the fleet), with decisions/s and response p50/p99.

Each run is a `lunarfleet launch` (real processes, real Zenoh sessions) of `--episodes` episodes on
its own maps (seeds `--seeds`), beside `--busy` processes spinning at normal priority for the run's
length (as `tests/test_under_load.py` loads the machine: two, on a 2-core machine, leave the fleet
about half the CPU). The figure is the median over the seeds. `--roots` runs the same cases from
other checkouts of the project (`git archive REV | tar -x -C DIR`), interleaved run by run so that
each sees the same load, e.g. the re-send timer before and after a change. Target on clean links:
re-sent commands and visions under 1% of decisions.

    python benchmarks/bench_resends.py --episodes 30 --out benchmarks/results/resends.json   # clean, 2 busy
    mkdir /tmp/tree-REV && git archive REV | tar -x -C /tmp/tree-REV                        # an older timer
    python benchmarks/bench_resends.py --busy 0 --links="--loss 0.1" --episodes 10 --roots /tmp/tree-REV,. \\
        --out benchmarks/results/resends_loss.json                                  # 10% loss, before/after
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.machine import machine, print_and_save  # noqa: E402

BUSY = "while True: pass"
RESENT = {"vision": ("vision",), "command": ("cmd", "cmd-on-report")}  # what a re-send counter counts, by kind
TARGET_SHARE = 0.01  # re-sent commands and visions per decision, clean links


def revision(root: Path) -> str:
    """The checkout's commit (a `git archive` copy has none: its folder names it)."""
    r = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    return r.stdout.strip() if r.returncode == 0 and Path(root, ".git").exists() else str(root)


def one(root: Path, policy: str, episodes: int, seed: int, links: list[str], busy: int) -> dict:
    """One launch from `root`, beside `busy` spinning processes: its re-sends per decision and its speed."""
    hogs = [subprocess.Popen([sys.executable, "-c", BUSY]) for _ in range(busy)]
    try:
        with tempfile.TemporaryDirectory(prefix="bench-resends-") as tmp:
            out = Path(tmp) / "run.json"
            cmd = [sys.executable, "-m", "lunarfleet.cli", "launch", "--policy", policy, "--episodes", str(episodes),
                   "--seed", str(seed), "--no-progress", *links, "--json", str(out)]
            env = {**os.environ, "PYTHONPATH": str(root)}  # its own code, not this checkout's editable install
            r = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True, timeout=1800)
            if r.returncode != 0 or not out.exists():
                return {"seed": seed, "error": f"launch exited {r.returncode}", "tail": (r.stdout + r.stderr)[-1500:]}
            d = json.loads(out.read_text())
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    re = d["protocol"]["retransmits"]
    resent = {kind: sum(re.get(k, 0) for k in keys) for kind, keys in RESENT.items()}
    spurious = {role: {k.split(":", 1)[1]: v for k, v in c.get("sent", {}).items() if k.startswith("spurious:")}
                for role, c in d["stats"].items()}
    return {"seed": seed, "decisions": d["decisions"], "success_rate": d["success_rate"],
            "decisions_per_s": d["decisions_per_s"], "response_us": {k: d["response_us"][k] for k in ("p50", "p99")},
            "resent": resent, "resent_share": round(sum(resent.values()) / d["decisions"], 5),
            "retransmits": re, "spurious": {r: s for r, s in spurious.items() if s},
            "duplicates": d["protocol"]["duplicates"], "double_applied": d["protocol"]["double_applied"]}


def median_of(runs: list[dict]) -> dict:
    ok = [r for r in runs if "error" not in r]
    if not ok:
        return {"error": "every run failed"}
    med = lambda f: statistics.median(f(r) for r in ok)  # noqa: E731
    return {"runs_ok": len(ok), "resent_share": med(lambda r: r["resent_share"]),
            "resent_vision_per_decision": round(med(lambda r: r["resent"]["vision"] / r["decisions"]), 5),
            "resent_command_per_decision": round(med(lambda r: r["resent"]["command"] / r["decisions"]), 5),
            "decisions_per_s": med(lambda r: r["decisions_per_s"]),
            "response_p50_us": med(lambda r: r["response_us"]["p50"]),
            "response_p99_us": med(lambda r: r["response_us"]["p99"])}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", default="bfs")
    p.add_argument("--episodes", type=int, default=30, help="episodes per run")
    p.add_argument("--seeds", default="1000,2000,3000", help="one run per seed (its maps: SEED, SEED+1, ...)")
    p.add_argument("--busy", type=int, default=2, help="processes spinning beside each run")
    p.add_argument("--links", default="", help="launch's link flags, one string (e.g. '--loss 0.1'); default clean")
    p.add_argument("--roots", default=str(ROOT), help="comma-separated checkouts to run from, interleaved")
    p.add_argument("--out", type=Path, help="also write the JSON here")
    a = p.parse_args()
    roots = [Path(r).resolve() for r in a.roots.split(",")]
    if missing := [str(r) for r in roots if not (r / "lunarfleet" / "cli.py").exists()]:
        p.error(f"not a checkout of this project: {', '.join(missing)}")
    links, seeds = shlex.split(a.links), [int(s) for s in a.seeds.split(",")]
    before, t0 = os.getloadavg(), time.monotonic()
    runs: dict[Path, list[dict]] = {r: [] for r in roots}
    for seed in seeds:
        for root in roots:
            runs[root].append(one(root, a.policy, a.episodes, seed, links, a.busy))
            print(json.dumps({"root": str(root), **{k: runs[root][-1].get(k) for k in
                              ("seed", "error", "resent_share", "decisions_per_s", "response_us")}}),
                  file=sys.stderr, flush=True)
    res = {"command": "python benchmarks/bench_resends.py " + shlex.join(sys.argv[1:]),
           "machine": {**machine(), "loadavg_1_5_15_before": [round(x, 2) for x in before],
                       "loadavg_1_5_15_after": [round(x, 2) for x in os.getloadavg()]},
           "wall_s": round(time.monotonic() - t0), "policy": a.policy, "episodes_per_run": a.episodes,
           "busy_processes": a.busy, "links": links or "clean", "target_resent_share_clean": TARGET_SHARE,
           "cases": [{"root": str(root), "revision": revision(root), "median": median_of(rs), "runs": rs}
                     for root, rs in runs.items()]}
    print_and_save(json.dumps(res, indent=1), a.out)
    return 0 if all("error" not in r for rs in runs.values() for r in rs) else 1


if __name__ == "__main__":
    sys.exit(main())
