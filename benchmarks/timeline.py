"""Where a decision's time goes: one `lunarfleet launch` per mode with LUNARFLEET_TIMELINE set
(radio/timeline.py: every process marks the phase boundaries of the decision path on the host's
one monotonic clock), the marks joined by decision id, and each decision from the world taking
one act to taking the next split into its in-process phases and its hops (from the sender's put
call, the put's own cost included, to the next process taking the message from Zenoh: a put can
hand a message over before it returns, so its end bounds nothing). Medians per phase, in us, beside a bare relay of the same hops (benchmarks/relay.py).

Centralized (4 hops): world applies and encodes the visions | vision hop | the reporting rover
decodes and encodes its report | report hop | the coordinator assembles, runs the policy, encodes
the command | command hop | the rover encodes the act | act hop.
Decentralized (3 hops): world | vision hop to the rover that moved | it encodes its share | share
hop | the rover on turn assembles, runs the policy, encodes its act | act hop. (The rover on turn takes
its own vision off the critical path, while the mover's share is on its way.)

    python benchmarks/timeline.py --out benchmarks/results/timeline.json   # paper, rainbow-e2e, both modes
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.machine import machine, print_and_save  # noqa: E402
from benchmarks.relay import relay  # noqa: E402
from experiments.sweep import HOPS  # noqa: E402  (one-way hops of a decision, by launch --mode)
from radio.timeline import ENV  # noqa: E402

POLICIES = {"randomwalk": "benchmarks.bench_fleet:RandomWalkPolicy"}
# (phase, from (process, mark, decision offset), to (...)): process "mover" is the rover that moved at D-1,
# "turn" the rover deciding D, "reporter" the rover whose report completed D at the coordinator
PHASES = {
    "centralized": [
        ("world: decode, apply", ("world", "act_in", -1), ("world", "applied", -1)),
        ("world: journal the event, encode visions", ("world", "applied", -1), ("world", "visions_put", 0)),
        ("hop: vision", ("world", "visions_put", 0), ("reporter", "vision_in", 0)),
        ("rover: decode, encode report", ("reporter", "vision_in", 0), ("reporter", "obs_put", 0)),
        ("hop: report", ("reporter", "obs_put", 0), ("coordinator", "obs_in", 0)),
        ("coordinator: decode, assemble", ("coordinator", "obs_in", 0), ("coordinator", "policy_start", 0)),
        ("coordinator: policy", ("coordinator", "policy_start", 0), ("coordinator", "policy_end", 0)),
        ("coordinator: guard, encode command", ("coordinator", "policy_end", 0), ("coordinator", "cmd_put", 0)),
        ("hop: command", ("coordinator", "cmd_put", 0), ("turn", "cmd_in", 0)),
        ("rover: decode, encode act", ("turn", "cmd_in", 0), ("turn", "act_put", 0)),
        ("hop: act", ("turn", "act_put", 0), ("world", "act_in", 0))],
    "decentralized": [
        ("world: decode, apply", ("world", "act_in", -1), ("world", "applied", -1)),
        ("world: journal the event, encode visions", ("world", "applied", -1), ("world", "visions_put", 0)),
        ("hop: vision", ("world", "visions_put", 0), ("mover", "vision_in", 0)),
        ("mover: decode, encode share", ("mover", "vision_in", 0), ("mover", "share_put", 0)),
        ("hop: share", ("mover", "share_put", 0), ("turn", "share_in", 0)),
        ("turn rover: assemble", ("turn", "share_in", 0), ("turn", "policy_start", 0)),
        ("turn rover: policy", ("turn", "policy_start", 0), ("turn", "policy_end", 0)),
        ("turn rover: guard, encode act", ("turn", "policy_end", 0), ("turn", "act_put", 0)),
        ("hop: act", ("turn", "act_put", 0), ("world", "act_in", 0))]}


def read_marks(d: Path) -> dict[str, dict[str, dict[int, list[int]]]]:
    """role -> mark -> decision -> times (ns), from every process's file."""
    out: dict[str, dict[str, dict[int, list[int]]]] = defaultdict(lambda: defaultdict(lambda: defaultdict(list)))
    for f in d.glob("*.tsv"):
        role = f.stem.rsplit("-", 1)[0]
        for line in f.read_text().splitlines():
            t, name, did = line.split("\t")
            out[role][name][int(did)].append(int(t))
    return out


def _who(marks: dict, mode: str, d: int) -> dict[str, str] | None:
    """The processes of decision d's critical path, by part."""
    rovers = [r for r in marks if r.startswith("rover")]
    turn = next((r for r in rovers if d in marks[r]["act_put"]), None)
    if turn is None:
        return None
    if mode == "decentralized":
        mover = next((r for r in rovers if d - 1 in marks[r]["act_put"]), None)
        return {"turn": turn, "mover": mover, "world": "world"} if mover and mover != turn else None
    t_in = marks["coordinator"]["obs_in"].get(d)
    reports = [(marks[r]["obs_put"][d][0], r) for r in rovers if d in marks[r]["obs_put"]]
    reports = [x for x in reports if t_in and x[0] <= t_in[0]]
    return {"turn": turn, "reporter": max(reports)[1], "world": "world", "coordinator": "coordinator"} if reports else None


def split(marks: dict, mode: str) -> dict[str, list[float]]:
    """Each complete decision's phases (us), and its whole span."""
    rows: dict[str, list[float]] = defaultdict(list)
    for d in sorted(marks["world"]["act_in"]):
        who = _who(marks, mode, d)
        if who is None:
            continue
        try:
            ts = [(name, marks[who[a]][ma][d + da][0], marks[who[b]][mb][d + db][0])
                  for name, (a, ma, da), (b, mb, db) in PHASES[mode]]
        except (KeyError, IndexError):
            continue  # a decision of an episode's start or end, or one whose marks a re-send muddled
        if d - 1 not in marks["world"]["act_in"]:
            continue
        for name, t0, t1 in ts:
            rows[name].append((t1 - t0) / 1e3)
        rows["whole decision"].append((marks["world"]["act_in"][d][0] - marks["world"]["act_in"][d - 1][0]) / 1e3)
    return rows


def run(preset: str, policy: str, mode: str, episodes: int, seed: int) -> dict:
    with tempfile.TemporaryDirectory(prefix="timeline-") as tmp:
        marks_dir, summary = Path(tmp) / "marks", Path(tmp) / "s.json"
        cmd = [sys.executable, "-m", "lunarfleet.cli", "launch", "--preset", preset, "--policy",
               POLICIES.get(policy, policy), "--mode", mode, "--episodes", str(episodes), "--seed", str(seed),
               "--json", str(summary)]
        r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env={**os.environ, ENV: str(marks_dir)})
        if r.returncode != 0:
            raise SystemExit(f"error: launch exited {r.returncode}: {r.stdout[-500:]}{r.stderr[-500:]}")
        s = json.loads(summary.read_text())
        rows = split(read_marks(marks_dir), mode)
    phases = {k: round(float(np.median(v)), 1) for k, v in rows.items()}
    hops = sum(v for k, v in phases.items() if k.startswith("hop"))
    inside = sum(v for k, v in phases.items() if not k.startswith("hop") and k != "whole decision")
    return {"mode": mode, "decisions": s["decisions"], "decisions_timed": len(rows["whole decision"]),
            "decisions_per_s": s["decisions_per_s"], "response_p50_us": s["response_us"]["p50"],
            "phases_p50_us": phases, "hops_sum_p50_us": round(hops, 1), "in_process_sum_p50_us": round(inside, 1)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="paper")
    p.add_argument("--policy", default="rainbow-e2e", help="a policy spec, or randomwalk (the benchmark's, ~free)")
    p.add_argument("--modes", default="centralized,decentralized")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--out", type=Path)
    a = p.parse_args()
    before = os.getloadavg()
    runs = []
    for mode in a.modes.split(","):
        one = run(a.preset, a.policy, mode, a.episodes, a.seed)
        hops = HOPS[mode]
        one["bare_relay"] = {k: v for k, v in relay(hops).items() if k in ("hops", "p50_us", "p90_us")}
        one["bare_relay"]["per_hop_p50_us"] = round(one["bare_relay"]["p50_us"] / hops, 1)
        runs.append(one)
    out = {"benchmark": "where a decision's time goes (radio/timeline.py)",
           "command": "python benchmarks/timeline.py " + " ".join(sys.argv[1:]),
           "machine": {**machine(), "loadavg_1_5_15_before": [round(x, 2) for x in before]},
           "preset": a.preset, "policy": a.policy, "episodes": a.episodes, "runs": runs}
    print_and_save(json.dumps(out, indent=1), a.out)


if __name__ == "__main__":
    main()
