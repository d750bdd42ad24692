"""Crashes as an experiment, committed: runs of 50 episodes with a process SIGKILLed about every 2 s
(every restartable role: the world, the coordinator, the rovers, the recorder and the live view's
viewer, served to no client), for each policy (`--policies`: bfs, memoryless, and belief-greedy and
rainbow-e2e, whose memory a restarted decision maker rebuilds from the world's history), fleet mode
(`--modes`: centralized, and decentralized where the policy can run on board) and link (clean, and
20 ms delay, 5 ms jitter and 10% loss; decentralized with a 2 s `--share-wait`, so that a lost share is
repaired, not decided without: `MODE_FLAGS`), `--rounds` times on fresh maps (round r plays seeds
SEED + r*EPISODES on). Each run is checked against the undisturbed run (the same policy in process,
on the same seeds), for actions applied twice, and by `replay --verify` over the recorder's files
together. An episode that differs names its first differing decision; `--keep DIR` keeps every
run's logs there.

    python scripts/chaos.py --out docs/results/chaos.json      # ~40 min on 2 cores
    python scripts/chaos.py --episodes 40 --seed 2000 --kill-every 1s --cases clean \
        --out docs/results/chaos_soak/clean-seed2000.json       # the soak's invocations: docs/faults.md
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.machine import machine, print_and_save  # noqa: E402
from experiments.evaluate import run_episode  # noqa: E402
from policies.base import on_board_refusal  # noqa: E402
from policies.registry import load_policy  # noqa: E402
from worldsim.run import run_config  # noqa: E402

CASES = {"clean": [], "delay-20ms-jitter-5ms-loss-10pct": ["--delay", "20ms", "--jitter", "5ms", "--loss", "0.1"]}
# Decentralized, a rover whose peer's share is lost decides after --share-wait (100 ms) on what it has: under
# 10% loss that alone changes episodes, with no kill (docs/faults.md). Waiting past the re-send timer's 1 s
# ceiling lets the world's re-send repair the share first, so what changes an episode here is a kill.
MODE_FLAGS = {"centralized": [], "decentralized": ["--share-wait", "2s"]}


def played_episodes(s: dict) -> list[dict]:
    """A run's episodes: in its summary, or in the episodes file streamed beside it."""
    if "episodes" in s:
        return s["episodes"]
    with open(s["episodes_file"]) as f:
        return [json.loads(line) for line in f]


def one(case: str, policy: str, mode: str, episodes: int, seed: int, kill_every: str, tmp: Path,
        timeout_s: float) -> dict:
    """One chaos run, and what checks it. A run that hangs is ended by launch's own `--timeout` (which
    stops the fleet and says so) and counted as failed; the soak goes on with the next."""
    from tests.fleet_helpers import free_port

    name = f"{policy}-{mode}-{case}-{seed}"
    record, summary = tmp / name / "r.mcap", tmp / name / "s.json"
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "lunarfleet.cli", "launch", "--policy", policy, "--mode", mode,
                        "--episodes", str(episodes), "--seed", str(seed), "--kill-every", kill_every,
                        "--restart-on-crash", "--record", str(record), "--json", str(summary), "--no-progress",
                        "--live", f"127.0.0.1:{free_port()}", "--logs", str(tmp / name / "logs"), "--timeout", str(timeout_s),
                        *CASES[case], *MODE_FLAGS[mode]], cwd=ROOT, capture_output=True, text=True)
    head = {"case": case, "policy": policy, "mode": mode, "seed": seed, "links": CASES[case] + MODE_FLAGS[mode]}
    if r.returncode != 0:
        return {**head, "launch_exit": r.returncode, "error": r.stderr[-2000:]}
    s = json.loads(summary.read_text())
    got, played, cfg = played_episodes(s), load_policy(policy), run_config("paper")
    ref = [run_episode(played, cfg, seed + k, blender_sync=True) for k in range(episodes)]
    files = [p["path"] for p in s["recording"]["parts"]]
    v = subprocess.run([sys.executable, "-m", "lunarfleet.cli", "replay", *files, "--verify"], cwd=ROOT,
                       capture_output=True, text=True)
    return {**head, "launch_exit": 0, "wall_s": round(time.monotonic() - t0, 1),
            "episodes": len(got), "success_rate": s["success_rate"],
            "episodes_identical_to_undisturbed": sum(a["actions"] == b["actions"] for a, b in zip(got, ref)),
            "diverged": [diverged(k, a["actions"], b["actions"]) for k, (a, b) in enumerate(zip(got, ref))
                         if a["actions"] != b["actions"]],
            "decisions": s["decisions"], "applied": s["protocol"]["applied"],
            "applied_twice": s["protocol"]["double_applied"], "stale_decisions": s["protocol"]["stale_decisions"],
            "chaos": s["chaos"],
            "restarts": s["processes"]["restarts"], "recording_files": len(files),
            "recording_every_world_message_once": s["recording"]["ok"],
            "replay_verify": {"exit": v.returncode, "last_line": v.stdout.strip().splitlines()[-1] if v.stdout else ""}}


def diverged(episode: int, got: list[int], undisturbed: list[int]) -> dict:
    """Where an episode left the undisturbed run: its first differing decision and the two actions there."""
    k = next((k for k, (a, b) in enumerate(zip(got, undisturbed)) if a != b), min(len(got), len(undisturbed)))
    return {"episode": episode, "decision": k, "action": got[k] if k < len(got) else None,
            "undisturbed": undisturbed[k] if k < len(undisturbed) else None}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--kill-every", default="2s")
    p.add_argument("--policies", default="bfs,belief-greedy,rainbow-e2e")
    p.add_argument("--modes", default="centralized,decentralized",
                   help="fleet modes; decentralized is skipped for a policy that cannot run on board (bfs)")
    p.add_argument("--cases", default=",".join(CASES), help="which of: " + ", ".join(CASES))
    p.add_argument("--rounds", type=int, default=1, help="play the whole matrix this many times, on fresh maps")
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--timeout", type=float, default=1200.0,
                   help="seconds a run may take before launch ends it as hung (default: 1200)")
    p.add_argument("--keep", type=Path, help="keep every run's logs and recordings under this directory")
    p.add_argument("--out", type=Path)
    args = p.parse_args()
    matrix = [(case, policy, mode) for policy in args.policies.split(",") for mode in args.modes.split(",")
              for case in args.cases.split(",")
              if mode == "centralized" or not on_board_refusal(load_policy(policy), policy)]
    t0, runs = time.monotonic(), []
    with tempfile.TemporaryDirectory() as tmp:
        where = args.keep or Path(tmp)
        for r in range(args.rounds):
            for case, policy, mode in matrix:
                runs.append(one(case, policy, mode, args.episodes, args.seed + r * args.episodes, args.kill_every, where,
                                args.timeout))
                print(json.dumps({k: runs[-1].get(k) for k in ("policy", "mode", "case", "seed", "launch_exit",
                                                                "episodes_identical_to_undisturbed", "episodes")}
                                 | {"kills": runs[-1].get("chaos", {}).get("kills_total")}), file=sys.stderr, flush=True)
                if args.out:  # a soak stopped early keeps the totals of the runs it finished
                    args.out.parent.mkdir(parents=True, exist_ok=True)
                    args.out.write_text(json.dumps(totals(runs, t0, len(matrix) * args.rounds), indent=1) + "\n")
    print_and_save(json.dumps(totals(runs, t0, len(matrix) * args.rounds), indent=1), args.out)


def totals(runs: list[dict], t0: float, planned: int) -> dict:
    """The soak's result so far (`planned` runs in all): every run, and its kills, episodes and
    changed episodes summed."""
    kills: dict[str, int] = {}
    for run in runs:
        for kind, n in run.get("chaos", {}).get("kills_by_kind", {}).items():
            kills[kind] = kills.get(kind, 0) + n
    return {"experiment": "launch --kill-every (docs/faults.md)", "command": " ".join(["python"] + sys.argv),
            "machine": machine(), "wall_s": round(time.monotonic() - t0), "runs_planned": planned, "runs": runs,
            "episodes_total": sum(run.get("episodes", 0) for run in runs),
            "episodes_changed": sum(len(run.get("diverged", [])) for run in runs),
            "runs_failed": sum(run["launch_exit"] != 0 for run in runs),
            "kills_by_kind_total": kills, "kills_total": sum(kills.values())}


if __name__ == "__main__":
    main()
