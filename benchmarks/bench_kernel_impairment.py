"""Kernel-level impairment benchmark (SPEC §6): the real fleet in network namespaces, every
process behind its own veth link, with the kernel delaying (NFQUEUE daemon, or netem where the
kernel has it) and dropping (iptables random drop) its packets; over Zenoh on TCP, UDP and QUIC.

Per case: response time the world measures (p50/p90/p99/max), decisions/s, the kernel's drops
and TCP retransmissions, the fleet's own re-sends and duplicates. Each case is
`lunarfleet.netns.run_fleet` (= `lunarfleet netns run ...`): bfs policy, preset paper,
seeds 1000.., --episodes each.

    python benchmarks/bench_kernel_impairment.py --out benchmarks/results/kernel_impairment.json
    python benchmarks/bench_kernel_impairment.py --quick     # tcp only, one episode
Needs root, iproute2 and iptables (see docs/kernel_impairment.md); exits 3 naming what is missing.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.machine import print_and_save  # noqa: E402
from lunarfleet import netns as netns_cmd  # noqa: E402
from radio import kernel_links as netns  # noqa: E402

# (name, transport, delay_ms, loss, rto_min_ms, repeats): loss cases thrice, their p99 is a few samples
CASES: list[tuple[str, str, float, float, float | None, int]] = [
    ("tcp none", "tcp", 0, 0, None, 1),
    ("tcp delay 10ms", "tcp", 10, 0, None, 1),
    ("tcp loss 5%", "tcp", 0, 0.05, None, 3),
    ("tcp loss 10%", "tcp", 0, 0.10, None, 3),
    ("tcp loss 5% rto_min 20ms", "tcp", 0, 0.05, 20, 3),
    ("tcp loss 10% rto_min 20ms", "tcp", 0, 0.10, 20, 3),
    ("udp none", "udp", 0, 0, None, 1),
    ("udp delay 10ms", "udp", 10, 0, None, 1),
    ("udp loss 5%", "udp", 0, 0.05, None, 3),
    ("udp loss 10%", "udp", 0, 0.10, None, 3),
    ("quic none", "quic", 0, 0, None, 1),
    ("quic delay 10ms", "quic", 10, 0, None, 1),
    ("quic loss 5%", "quic", 0, 0.05, None, 3),
    ("quic loss 10%", "quic", 0, 0.10, None, 3),
]


def one(transport: str, delay_ms: float, loss: float, rto_min_ms: float | None, episodes: int,
        timeout_s: float) -> dict[str, Any]:
    s = netns_cmd.run_fleet(netns_cmd.RunOptions(policy="bfs", preset="paper", episodes=episodes, seed=1000,
                                         transport=transport, delay_ms=delay_ms, loss=loss, rto_min_ms=rto_min_ms,
                                         timeout_s=timeout_s))
    nn, r = s["netns"], s["response_us"]
    links = nn["links"].values()
    return {"success_rate": s["success_rate"], "decisions": s["decisions"],
            "decisions_per_s": round(s["decisions_per_s"], 1),
            "response_ms": {k: round(r[k] / 1e3, 2) for k in ("p50", "p90", "p99", "max")},
            "kernel": {"egress_packets": sum(m["counters"].get("egress_packets", 0) for m in links),
                       **{k: v for k, v in nn["totals"].items() if k != "partition_dropped"}},
            "fleet": {"retransmits": nn["retransmits_total"], "world_retransmits": nn["world_retransmits"],
                      "duplicates": nn["duplicates_total"]},
            "delay_via": nn["delay_via"], "wall_s": nn["wall_s"]}


def run_case(name: str, transport: str, delay_ms: float, loss: float, rto_min_ms: float | None, repeats: int,
             episodes: int, timeout_s: float) -> dict[str, Any]:
    runs, errors = [], []
    for _ in range(repeats):
        try:
            runs.append(one(transport, delay_ms, loss, rto_min_ms, episodes, timeout_s))
        except netns_cmd.RunFailed as e:
            lines = [ln for ln in str(e).splitlines() if ln.strip()]
            errors.append(" | ".join(lines[:1] + lines[-2:])[:400])  # what failed, and the log's last words
    row: dict[str, Any] = {"case": name, "transport": transport, "delay_ms": delay_ms, "loss": loss,
                           "rto_min_ms": rto_min_ms, "runs": repeats, "completed": len(runs), "errors": errors}
    if runs:
        row["median_of_completed"] = {
            "response_ms": {k: round(statistics.median(x["response_ms"][k] for x in runs), 2)
                            for k in ("p50", "p90", "p99", "max")},
            "decisions_per_s": round(statistics.median(x["decisions_per_s"] for x in runs), 1)}
        row["each"] = runs
    print(json.dumps({"case": name, "completed": f"{len(runs)}/{repeats}",
                      **row.get("median_of_completed", {}), "errors": errors}), file=sys.stderr, flush=True)
    return row


def git_state() -> dict[str, Any]:
    def git(*a: str) -> str:
        return subprocess.run(["git", *a], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    return {"commit": git("rev-parse", "HEAD"), "modified": git("status", "--porcelain", "-uno").splitlines()}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, help="write the JSON here (e.g. benchmarks/results/kernel_impairment.json)")
    p.add_argument("--episodes", type=int, default=3, help="episodes per run (seeds 1000..)")
    p.add_argument("--timeout", type=float, default=90.0, help="seconds per run")
    p.add_argument("--quick", action="store_true", help="tcp none / delay / loss 5 %%, one episode each")
    p.add_argument("--only", help="comma-separated transports to run (tcp,udp,quic)")
    args = p.parse_args()
    info = netns.probe()
    if info["missing"]:
        print("not permitted here: " + "; ".join(info["missing"]), file=sys.stderr)
        return netns_cmd.EXIT_NOT_PERMITTED
    cases = CASES[:3] if args.quick else CASES
    if args.only:
        cases = [c for c in cases if c[1] in args.only.split(",")]
    episodes = 1 if args.quick else args.episodes
    load0, t0 = os.getloadavg(), time.time()
    # a UDP run under loss that stalls never finishes: do not wait the full --timeout for it
    rows = [run_case(*c, episodes=episodes,
                     timeout_s=min(args.timeout, 60.0) if c[1] == "udp" and c[3] else args.timeout) for c in cases]
    import zenoh  # noqa: E402  (only for its version)
    out = {"bench": "kernel_impairment", "policy": "bfs", "preset": "paper", "episodes": episodes, "seed": 1000,
           "hops_per_decision": netns_cmd.HOPS_PER_DECISION,
           "how": {"delay": "egress NFQUEUE + radio.kernel_links delay daemon" if not info["netem"] else "netem",
                   "loss": "iptables statistic random DROP at the receiver's ingress, per sender link",
                   "filter": info["filter"]},
           "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "loadavg_before": load0,
                       "loadavg_after": os.getloadavg(), "python": platform.python_version(),
                       "zenoh": getattr(zenoh, "__version__", "?"), "probe_notes": info["notes"]},
           "git": git_state(), "wall_s": round(time.time() - t0, 1),
           "command": " ".join([Path(sys.executable).name] + sys.argv), "cases": rows}
    print_and_save(json.dumps(out, indent=1), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
