"""Fleet benchmark (SPEC §7): response time and decisions/s of the real multi-process fleet on
loopback, where the time goes, and how both grow with the number of rover processes.

Every case is a `lunarfleet launch` run (real processes, real Zenoh sessions). Policies:

- `bfs`: the full-map BFS controller, end to end (its ~1 ms of Python per decision shows).
- `playback`: the same BFS actions computed in process at reset and played back, so each
  decision costs the policy ~nothing: the fleet's own overhead (transport, wire, assembly).
- `randomwalk`: seeded random moves, for the scale runs (64x64 and 128x128 BFS in Python
  would measure the planner, not the fleet); episodes are capped at --max-decisions.
- `rainbow` and `belief-greedy`: the shipped default policy and the hand-written follower.

The same run measures the yardstick: a Zenoh round trip between two Python processes on
loopback (ping, echo, pong, back to back; the fleet's own session settings and blocking `recv()`), so every
response time is also given in round trips (`response_p50_round_trips`): a decision is four
one-way hops (vision, report, command, action), two round trips at the least.

`--relays` adds, after each case in every round, a bare relay of the case's hops (benchmarks/relay.py:
processes that only forward a ~200-byte message over Zenoh, back to back; 4 hops centralized, world ->
rover -> coordinator -> rover -> world; 3 decentralized, world -> rover j -> rover k -> world), the
case's policy timed in process on the same maps, and the ratio fleet p50 / (relay p50 + policy p50):
what the fleet's own work costs beyond the transport and the policy. Beside them, variants of the
4-hop relay that isolate one difference from the fleet each (the vision's 530 bytes, a process
subscribed to every key, a fifth busy process, idling between messages as a fleet's process does,
the wire's decoding and encoding at each hop).

    python benchmarks/bench_fleet.py --out benchmarks/results/fleet.json   # a few minutes
    python benchmarks/bench_fleet.py --quick                               # smoke run
    python benchmarks/bench_fleet.py --only paper-playback,paper-playback-nojournal --interleave --repeats 4
                                                                           # the world's journal vs none
    python benchmarks/bench_fleet.py --only paper-rainbow-e2e,paper-rainbow-e2e-live --interleave --repeats 6 \
        --out benchmarks/results/fleet_live.json                           # a live viewer + client vs none
    python benchmarks/bench_fleet.py --only paper-belief-greedy,paper-belief-greedy-served --interleave \
        --repeats 4 --out benchmarks/results/fleet_served.json              # a served policy vs in process
    python benchmarks/bench_fleet.py --interleave --repeats 3 --out benchmarks/results/fleet_decentralized.json \
        --only paper-rainbow-e2e,paper-rainbow-e2e-decentralized,paper-belief-greedy,paper-belief-greedy-decentralized,\
paper-randomwalk,paper-randomwalk-decentralized
    python benchmarks/bench_fleet.py --interleave --repeats 5 --relays --out benchmarks/results/fleet_relays.json \
        --only paper-rainbow-e2e,paper-rainbow-e2e-decentralized   # both modes against bare relays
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

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.machine import machine, print_and_save  # noqa: E402
from benchmarks.relay import relay  # noqa: E402
from experiments.evaluate import run_episode  # noqa: E402
from experiments.sweep import HOPS  # noqa: E402  (one-way hops of a decision, by launch --mode)
from policies.base import warm_up  # noqa: E402
from policies.planners.bfs import GreedyBFSPolicy  # noqa: E402
from policies.registry import load_policy  # noqa: E402
from worldsim.config import WorldConfig  # noqa: E402
from worldsim.engine import World  # noqa: E402
from worldsim.knowledge import blender_guard  # noqa: E402
from worldsim.run import run_config  # noqa: E402


class PlaybackPolicy:
    """BFS actions computed in process at reset, then played back: policy compute ~0."""

    name = "playback"
    needs_full_map = True

    def reset(self, cfg: WorldConfig, world_map, seed: int) -> None:
        self.actions = iter(run_episode(GreedyBFSPolicy(), cfg, seed, blender_sync=True)["actions"])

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
          "randomwalk": "benchmarks.bench_fleet:RandomWalkPolicy", "rainbow": "rainbow", "rainbow-e2e": "rainbow-e2e",
          "belief-greedy": "belief-greedy"}
RATIO_TARGETS = {"centralized": 1.5, "decentralized": 1.3}  # fleet p50 / (relay p50 + policy p50), at most
DECISIONS_PER_S_TARGET = {"decentralized": 1000}  # with 2 rovers, at least
SERVED = "-served"  # a policy name ending so: the same policy served by `lunarfleet serve-policy`, asked over Zenoh


def serve(policy: str) -> tuple[subprocess.Popen, str]:
    """`lunarfleet serve-policy` for `policy` on a free loopback port; the process and the --policy spec to ask it."""
    from tests.fleet_helpers import free_port
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen([sys.executable, "-m", "lunarfleet.cli", "serve-policy", POLICY[policy], "--key",
                             "bench/served", "-l", endpoint], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    while "READY" not in (line := proc.stdout.readline()):
        if not line and proc.poll() is not None:
            raise RuntimeError("serve-policy did not start")
    return proc, f"zenoh:bench/served@{endpoint}"

_PEER = '{mode: "peer", listen: {endpoints: [%s]}, connect: {endpoints: [%s]}, scouting: {multicast: {enabled: false}}}'
_ECHO = """
import sys, zenoh
s = zenoh.open(zenoh.Config.from_json5(sys.argv[1]))
sub = s.declare_subscriber("bench/rtt/ping", zenoh.handlers.RingChannel(64))
pub = s.declare_publisher("bench/rtt/pong", express=sys.argv[2] == "express")
print("ready", flush=True)
while (b := sub.recv().payload.to_bytes()) != b"stop":
    pub.put(b)
s.close()
"""


def journal_cost(records: int = 2000) -> dict:
    """What the world's journal costs per decision: one event record (its real size) appended, with
    and without fsync (radio/journal.py; the fleet journals without), on this machine's disk."""
    from radio import wire
    from radio.journal import Journal

    event = wire.encode("event", 123, {"episode": 0, "t": 12, "rover": 1, "action": 2, "event": 0, "entered": False,
                                       "reward": -0.5, "positions": [[3, 4], [5, 6]], "carrying": [False, True],
                                       "arrived": [False, False], "turn": 0, "terminated": False, "truncated": False,
                                       "response_us": 2500, "policy_us": 600, "coord_us": 700, "rover_us": 80}, "world")
    out = {"record_bytes": len(event) + 16}
    with tempfile.TemporaryDirectory() as d:
        for fsync in (False, True):
            journal = Journal(Path(d) / f"j{fsync}", fsync)
            n = records if not fsync else records // 10
            t0 = time.perf_counter_ns()
            for seq in range(n):
                journal.append(seq, event)
            out["fsync_us" if fsync else "append_us"] = round((time.perf_counter_ns() - t0) / n / 1e3, 2)
            journal.close()
    return out


def zenoh_round_trip(pings: int = 3000, payload: int = 200, express: bool = False, gap_s: float = 0.0) -> dict:
    """Round trips between this process and an echo process over Zenoh on loopback, in us: ring-channel
    subscribers, blocking recv() and default publishers as the fleet's processes (express=True: Zenoh's
    express publishers, no batching); gap_s > 0 sleeps that long before each ping, as a fleet's process
    sleeps between its messages (on a VM an idle vCPU wakes slowly)."""
    import socket

    import zenoh
    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        port = sk.getsockname()[1]
    s = zenoh.open(zenoh.Config.from_json5(_PEER % (f'"tcp/127.0.0.1:{port}"', "")))
    echo = subprocess.Popen([sys.executable, "-c", _ECHO, _PEER % ("", f'"tcp/127.0.0.1:{port}"'),
                             "express" if express else "batched"], stdout=subprocess.PIPE, text=True)
    try:
        echo.stdout.readline()
        pub = s.declare_publisher("bench/rtt/ping", express=express)
        sub = s.declare_subscriber("bench/rtt/pong", zenoh.handlers.RingChannel(64))
        data = bytes(payload)
        deadline = time.monotonic() + 10
        while sub.try_recv() is None:  # until the echo's routes exist
            pub.put(data)
            time.sleep(0.01)
            if time.monotonic() > deadline:
                raise RuntimeError("no echo from the round-trip process")
        time.sleep(0.2)
        while sub.try_recv() is not None:
            pass
        out = []
        for _ in range(pings):
            if gap_s:
                time.sleep(gap_s)
            t = time.perf_counter_ns()
            pub.put(data)
            sub.recv()
            out.append((time.perf_counter_ns() - t) / 1000)
        pub.put(b"stop")
    finally:
        echo.wait(timeout=10)
        s.close()
    q = np.percentile(out, [50, 90, 99])
    return {"pings": pings, "payload_bytes": payload, "express": express, "gap_ms": gap_s * 1e3, "p50_us": round(float(q[0]), 1),
            "p90_us": round(float(q[1]), 1), "p99_us": round(float(q[2]), 1)}


def policy_p50_us(policy: str, seed: int, episodes: int) -> float:
    """The policy's `act` in process, back to back, on the maps a case plays (the fleet's trajectories:
    the same guard); the median in us."""
    p, cfg = load_policy(POLICY[policy]), run_config("paper")
    warm_up(p, cfg, seed)
    took = []
    for s in range(seed, seed + episodes):
        world = World.from_seed(cfg, s)
        p.reset(cfg, world.map if p.needs_full_map else None, s)
        while not world.done:
            obs = world.observe()
            t = time.perf_counter_ns()
            a = p.act(obs)
            took.append((time.perf_counter_ns() - t) / 1000)
            world.step(blender_guard(a, world.turn, world.positions, world.carrying, world.map.blender,
                                     cfg.zone_radius)[0])
    return float(np.median(took))


# the 4-hop relay with one of the fleet's differences each: its vision's size, a process reading every key
# (as a recorder would), a fifth process busy on the 2 cores (a policy computing beside the hops), the
# processes idle about a decision between messages (the fleet's cycle is ~1 ms, a bare relay's ~0.4)
RELAY_VARIANTS = {"4-hop, 530 B (a vision)": {"hops": 4, "payload": 530},
                  "4-hop, one more subscriber to every key": {"hops": 4, "listeners": 1},
                  "4-hop, a fifth process spinning on a core": {"hops": 4, "busy": 1},
                  "4-hop, 600 us idle before each message": {"hops": 4, "gap_us": 600},
                  "4-hop, a vision decoded, checked and encoded at each hop": {"hops": 4, "decode": True}}


def relay_round(case: dict, variants: bool) -> dict:
    """The bare relay of the case's mode and the case's policy in process, measured right after the
    case; the variants where asked."""
    out = {"relay": relay(HOPS[case["mode"]]), "policy_p50_us": policy_p50_us(case["policy"], 1000, case["episodes"])}
    if variants:
        out["variants"] = {name: relay(**kw) for name, kw in RELAY_VARIANTS.items()}
    return out


def with_relays(result: dict, rounds: list[dict]) -> dict:
    """A case's summary with its relays' medians and the ratio fleet p50 / (relay p50 + policy p50)."""
    relay_p50 = float(np.median([r["relay"]["p50_us"] for r in rounds]))
    policy = float(np.median([r["policy_p50_us"] for r in rounds]))
    fleet = result["median_of_runs"]
    mode = result["mode"]
    ratio = fleet["response_p50_us"] / (relay_p50 + policy)
    out = {"hops": HOPS[mode], "relay_p50_us": relay_p50, "relay_runs": [r["relay"] for r in rounds],
           "policy_in_process_p50_us": round(policy, 1), "ratio_p50": round(ratio, 2),
           "ratio_target": RATIO_TARGETS[mode], "ratio_met": ratio <= RATIO_TARGETS[mode]}
    if mode in DECISIONS_PER_S_TARGET:
        out |= {"decisions_per_s_target": DECISIONS_PER_S_TARGET[mode],
                "decisions_per_s_met": fleet["decisions_per_s"] >= DECISIONS_PER_S_TARGET[mode]}
    variants = [r["variants"] for r in rounds if "variants" in r]
    if variants:
        out["relay_variants_p50_us"] = {k: float(np.median([v[k]["p50_us"] for v in variants])) for k in variants[0]}
    return dict(result, relays=out)


def launch(name: str, preset: str, policy: str, episodes: int, extra: list[str], record: bool,
           timeout: float, env: dict[str, str] | None = None) -> dict:
    """One `lunarfleet launch` run; `--live` in extra gets a free port and a real Foxglove WebSocket
    client (tests/foxglove_client.py) subscribed to every channel and reading every frame."""
    live = "--live" in extra
    if live:
        from tests.fleet_helpers import free_port
        from tests.foxglove_client import Client
        port = free_port()
        extra = [x for a in extra for x in (("--live", str(port)) if a == "--live" else (a,))]
    server, spec = serve(policy.removesuffix(SERVED)) if policy.endswith(SERVED) else (None, POLICY[policy])
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "s.json"
        cmd = [sys.executable, "-m", "lunarfleet.cli", "launch", "--preset", preset, "--policy", spec,
               "--episodes", str(episodes), "--json", str(out), "--timeout", str(timeout)] + extra
        if record:
            cmd += ["--record", str(Path(d) / "r.mcap")]
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                env={**os.environ, **(env or {})})
        viewer = Client(f"ws://127.0.0.1:{port}", timeout=60) if live else None
        reader = viewer.read(decode=False) if viewer else None
        stdout, _ = proc.communicate(timeout=timeout + 120)
        if server:
            server.kill()
        if reader:
            reader.join(timeout=10)
        if proc.returncode != 0:
            return {"case": name, "error": stdout[-2000:]}
        s = json.loads(out.read_text())
    result = {"case": name, "preset": preset, "policy": policy, "n_rovers": s["n_rovers"], "record": record,
              "env": env or {},
              "episodes": len(s["episodes"]), "success_rate": s["success_rate"], "decisions": s["decisions"],
              "decisions_per_s": s["decisions_per_s"], "response_us": s["response_us"],
              "response_parts_us": {k: {q: v.get(q) for q in ("p50", "p99")} for k, v in s["response_parts_us"].items()},
              "dropped": s["dropped"], "rss_mib": s["processes"]["rss_mib"], "mode": s.get("mode", "centralized"),
              "stale_decisions": s["protocol"].get("stale_decisions"),
              "launch_wall_s": round(time.perf_counter() - t0, 1)}
    if record:
        result["recording_ok"] = s["recording"]["ok"]
    if viewer:
        result["viewer_frames_received"] = viewer.frames
    print(json.dumps(result), file=sys.stderr, flush=True)
    return result


def repeated(repeats: int, *case, timeout: float) -> dict:
    """A case run `repeats` times: the first run's details, every run's headline, their medians
    (this machine is shared, so single runs vary)."""
    *case, env = case
    return summarized([launch(*case, timeout=timeout, env=env) for _ in range(repeats)])


def interleaved(repeats: int, cases: list[tuple], timeout: float, relays: bool = False) -> list[dict]:
    """The cases run in turn, `repeats` rounds (A B A B ...): a comparison that the shared machine's
    drift between rounds does not bias; with `relays`, each case followed by its bare relay (the
    variants after the first case of a round)."""
    runs: list[list[dict]] = [[] for _ in cases]
    rounds: list[list[dict]] = [[] for _ in cases]
    for _ in range(repeats):
        for i, (*case, env) in enumerate(cases):
            runs[i].append(launch(*case, timeout=timeout, env=env))
            if relays and "error" not in runs[i][-1]:
                rounds[i].append(relay_round(runs[i][-1], variants=i == 0))
                print(json.dumps(rounds[i][-1]), file=sys.stderr, flush=True)
    return [with_relays(summarized(r), k) if k else summarized(r) for r, k in zip(runs, rounds)]


def summarized(runs: list[dict]) -> dict:
    """The first good run's details, every run's headline (response p50, p99, decisions/s) and their medians."""
    ok = [r for r in runs if "error" not in r]
    if not ok:
        return runs[0]
    heads = [{"response_p50_us": r["response_us"]["p50"], "response_p99_us": r["response_us"]["p99"],
              "decisions_per_s": r["decisions_per_s"]} for r in ok]
    out = dict(ok[0], runs=heads)
    out["median_of_runs"] = {k: float(np.median([h[k] for h in heads])) for k in heads[0]}
    return out


def relay_line(r: dict) -> dict:
    """A case against its relay, the headline of --relays (medians of the rounds)."""
    m, k = r["median_of_runs"], r["relays"]
    return {"case": r["case"], "mode": r["mode"], "policy": r["policy"], "response_p50_us": m["response_p50_us"],
            "response_p99_us": m["response_p99_us"], "relay_p50_us": k["relay_p50_us"],
            "policy_in_process_p50_us": k["policy_in_process_p50_us"], "ratio_p50": k["ratio_p50"],
            "ratio_target": k["ratio_target"], "ratio_met": k["ratio_met"], "decisions_per_s": m["decisions_per_s"],
            **{key: k[key] for key in ("decisions_per_s_target", "decisions_per_s_met") if key in k}}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="small runs only (smoke test)")
    p.add_argument("--out", type=Path, help="also write the JSON here")
    p.add_argument("--scale-decisions", type=int, default=1500, help="decision cap of each scale episode")
    p.add_argument("--repeats", type=int, default=3, help="runs of each 2-rover paper case")
    p.add_argument("--only", help="comma-separated case names to run (default: all)")
    p.add_argument("--interleave", action="store_true",
                   help="run the (--only) cases in turn, --repeats rounds, instead of each case's runs back to back")
    p.add_argument("--relays", action="store_true",
                   help="with --interleave: after each case, a bare relay of its hops and its policy in process")
    args = p.parse_args()
    eps = 2 if args.quick else 20
    cases = [
        ("paper-rainbow", "paper", "rainbow", eps, [], False, None),
        ("paper-rainbow-e2e", "paper", "rainbow-e2e", eps, [], False, None),
        ("paper-rainbow-e2e-spin", "paper", "rainbow-e2e", eps, ["--spin-us", "1000"], False, None),
        ("paper-belief-greedy", "paper", "belief-greedy", eps, [], False, None),
        # the same policy served by another process, asked over Zenoh each decision (docs/policies.md)
        ("paper-belief-greedy-served", "paper", "belief-greedy-served", eps, [], False, None),
        ("paper-bfs", "paper", "bfs", eps, [], False, None),
        ("paper-playback", "paper", "playback", eps, [], False, None),
        # the world without its journal (then not restartable): what journaling costs a decision end to end
        ("paper-playback-nojournal", "paper", "playback", eps, ["--no-journal"], False, None),
        ("paper-playback-recorded", "paper", "playback", eps, [], True, None),
        ("paper-playback-router", "paper", "playback", eps, ["--topology", "router"], False, None),
        # a live viewer (its own process) with a connected WebSocket client, against paper-rainbow-e2e
        ("paper-rainbow-e2e-live", "paper", "rainbow-e2e", eps, ["--live"], False, None),
        # the policy on board every rover (docs/fleet.md): three hops a decision, world -> rover j -> rover k -> world
        ("paper-rainbow-e2e-decentralized", "paper", "rainbow-e2e", eps, ["--mode", "decentralized"], False, None),
        ("paper-belief-greedy-decentralized", "paper", "belief-greedy", eps, ["--mode", "decentralized"], False, None),
        # a policy that costs ~nothing, in both modes: the transport alone (every rover feeds every decision on board)
        ("paper-randomwalk", "paper", "randomwalk", eps, ["--max-decisions", "100"], False, None),
        ("paper-randomwalk-decentralized", "paper", "randomwalk", eps, ["--max-decisions", "100", "--mode",
                                                                         "decentralized"], False, None),
    ]
    scale = [(2, "paper"), (16, "large16")] if args.quick else [(2, "paper"), (16, "large16"), (64, "large64")]
    cap = 300 if args.quick else args.scale_decisions
    for n, preset in scale:
        cases.append((f"scale-{n}", preset, "randomwalk", 1, ["--max-decisions", str(cap)], False, None))
    if args.only:
        cases = [c for c in cases if c[0] in args.only.split(",")]
    load_before = os.getloadavg()
    t0 = time.perf_counter()
    repeats = 1 if args.quick else args.repeats
    rtt = [zenoh_round_trip(), zenoh_round_trip(express=True)]
    if args.interleave:
        results = interleaved(repeats, cases, timeout=900, relays=args.relays)
    else:
        results = [repeated(repeats if c[1] == "paper" and not c[0].startswith("scale") else 1, *c, timeout=900)
                   for c in cases]
    # before and after the cases: the yardstick (the fleet's settings, back to back) drifts with the machine;
    # express publishers and a round trip after 1.5 ms idle (a fleet process's wait) beside it
    rtt += [zenoh_round_trip(), zenoh_round_trip(express=True), zenoh_round_trip(pings=1000, gap_s=0.0015)]
    rtt_p50 = float(np.median([r["p50_us"] for r in rtt if not r["express"] and not r["gap_ms"]]))
    for r in results:
        if "response_us" in r:
            med = r.get("median_of_runs", {})
            r["response_p50_round_trips"] = round(med.get("response_p50_us", r["response_us"]["p50"]) / rtt_p50, 2)
            r["response_p99_round_trips"] = round(med.get("response_p99_us", r["response_us"]["p99"]) / rtt_p50, 2)
    load = os.getloadavg()
    out = {"benchmark": "fleet over Zenoh on loopback (SPEC §7)", "command": " ".join(["python"] + sys.argv),
           "machine": {**machine(), "loadavg_1_5_15_before": [round(x, 2) for x in load_before],
                       "loadavg_1_5_15_after": [round(x, 2) for x in load],
                       "note": "shared 2-core VM: loadavg_1_5_15_before tells whether other jobs ran; the 64-rover case loads the machine by itself"},
           "targets": {"response_p50_round_trips": 3, "response_p99_round_trips": 8, "decisions_per_s_2_rovers": 1000,
                       "coordinator_rss_mib": 120},
           "zenoh_round_trip_us": {"runs": rtt, "p50_median": rtt_p50,
                                   "p50_median_express": float(np.median([r["p50_us"] for r in rtt if r["express"]])),
                                   "p50_after_1_5_ms_idle": rtt[-1]["p50_us"]},
           "journal_us_per_decision": journal_cost(),
           "wall_s": round(time.perf_counter() - t0, 1), "cases": results,
           "relay_comparison": [relay_line(r) for r in results if "relays" in r],
           "scale": [{"n_rovers": r.get("n_rovers"), "rover_rss_mib_mean": r.get("rss_mib", {}).get("rover_mean"),
                      "response_p50_us": r.get("response_us", {}).get("p50"),
                      "response_p99_us": r.get("response_us", {}).get("p99"),
                      "decisions_per_s": r.get("decisions_per_s")} for r in results if r["case"].startswith("scale")]}
    print_and_save(json.dumps(out, indent=1), args.out)


if __name__ == "__main__":
    main()
