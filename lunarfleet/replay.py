"""`lunarfleet replay FILE.mcap [FILE.restart1.mcap ...]`: summarise a recording (a crashed
recorder's file and its restarts' together, as one); --verify re-simulates the recorded
actions from the recorded seeds and checks every recorded state bit for bit; --publish
re-publishes it on Zenoh at the recorded pace; --live serves it to the Foxglove app over
WebSocket at that pace; --png draws the paths; --foxglove writes a copy in Foxglove's schemas.

--verify also fails on any loss: a file that is cut (not finalised), an episode of the run
missing or cut short, a world message missing (the world numbers them), a chunk whose CRC
fails, a finalised file whose data-section or summary CRC fails or whose recorder counts
differ from what it holds (altered metadata). `--allow-partial` accepts a recovered prefix
of a run (cut file, episodes missing at its end) and still says what is missing; a damaged
file is never accepted.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter, defaultdict
from collections.abc import Iterator
from itertools import count, takewhile
from pathlib import Path
from typing import Any

import numpy as np
from mcap.records import Message

from radio.cli_types import non_negative_float, non_negative_s
from radio.lifecycle import Shutdown, add_subcommand, install_shutdown_handlers
from radio.mcap_reader import END_METADATA, RUN_METADATA, Recording, merge_recordings, read_recording
from radio.session import DEFAULT_ENDPOINT, Node, SessionError, add_zenoh_args
from radio.wire import DONE_RUNNING, DONE_SUCCESS, DONE_TRUNCATED
from worldsim.config import WorldConfig
from worldsim.engine import World, replay_steps
from worldsim.run import summarize_us


def episodes_of(rec: Recording) -> dict[int, dict[str, Any]]:
    """Per episode (keyed by its first decision id): start, events and visions by decision id, result."""
    eps: dict[int, dict[str, Any]] = {}
    for _, msg in rec.by_kind("start"):
        eps.setdefault(msg.body["did0"], {"start": msg.body, "events": {}, "visions": defaultdict(list), "result": None,
                                          "applied_twice": []})  # a start re-sent on sync is the same start
    firsts = sorted(eps)

    def owner(did: int) -> dict[str, Any] | None:
        i = int(np.searchsorted(firsts, did, side="right")) - 1
        return eps[firsts[i]] if i >= 0 else None

    for _, msg in rec.by_kind("event"):
        ep = owner(msg.did)
        if ep is not None:
            if msg.did in ep["events"]:
                ep["applied_twice"].append(msg.did)  # the world announces each applied decision once
            ep["events"].setdefault(msg.did, msg.body)
    for _, msg in rec.by_kind("vision"):
        ep = owner(msg.did)
        if ep is not None:
            ep["visions"][msg.did].append(msg.body)
    for _, msg in rec.by_kind("result"):
        for ep in eps.values():
            if ep["start"]["episode"] == msg.body["episode"]:
                ep["result"] = msg.body
    return eps


def recording_summary(rec: Recording) -> dict[str, Any]:
    per_topic = Counter(rec.topic(m) for m in rec.messages)
    eps = episodes_of(rec)
    response = [e["response_us"] for ep in eps.values() for e in ep["events"].values()]
    out = {"file": rec.describe(), "complete": rec.complete, "messages": len(rec.messages),
           "recovered_bytes": rec.bytes_recovered, "total_bytes": rec.bytes_total,
           "run": rec.metadata.get(RUN_METADATA, {}), "messages_per_topic": dict(sorted(per_topic.items())),
           "episodes": [], "response_us": summarize_us(response)}
    for did0, ep in sorted(eps.items()):
        r = ep["result"]
        out["episodes"].append({"episode": ep["start"]["episode"], "seed": ep["start"]["seed"], "first_decision": did0,
                                "recorded_decisions": len(ep["events"]),
                                "outcome": ("success" if r["metrics"]["success"] else "failure") if r else "cut short"})
    return out


def _meta_json(rec: Recording, name: str) -> Any:
    try:
        return json.loads(rec.metadata.get(RUN_METADATA, {}).get(name, "null"))
    except json.JSONDecodeError:
        return None


def losses(recs: list[Recording], merged: Recording) -> tuple[list[str], list[str]]:
    """(damage, gaps): what makes the files untrustworthy (CRC failures, altered counts) and what
    of the run is not in them (cut, episodes, world messages). Each item one line."""
    damage, gaps = [], []
    for rec in recs:
        if rec.bad_chunks or rec.crc_errors or rec.orphans:
            damage.append(rec.describe())
        counts = rec.metadata.get(END_METADATA, {}).get("counts")
        if rec.complete:
            try:
                written = json.loads(counts) if counts is not None else None
            except json.JSONDecodeError:
                written = "unreadable"
            held = dict(Counter(rec.topic(m) for m in rec.wire_messages()))
            if written != held:
                damage.append(f"{rec.path}: the recorder's counts in its metadata do not match the messages held")
    if not merged.complete:
        gaps.append(f"the recording is cut: {recs[-1].describe()}")
    eps = {ep["start"]["episode"]: ep for ep in episodes_of(merged).values()}
    want = _meta_json(merged, "episodes")
    expected = range(want) if isinstance(want, int) and want > 0 else range(max(eps, default=-1) + 1)
    missing = [k for k in expected if k not in eps]
    if missing:
        gaps.append(f"episodes {missing[:10]} of {len(expected)} are not in the recording")
    cut = [k for k, ep in sorted(eps.items()) if ep["result"] is None]
    if cut:
        gaps.append(f"episodes {cut[:10]} are cut short (no result)")
    impairment = _meta_json(merged, "impairment") or {}
    lossy = any((spec or {}).get("mean_loss") or (spec or {}).get("delay_ms") or (spec or {}).get("jitter_ms")
                for spec in [impairment.get("default")] + list(impairment.get("links", {}).values()))
    seqs = {seq for _, seq in merged.world_seqs()}
    if seqs and not lossy:  # the world numbers every message: a gap is a message lost (links that lose excepted)
        holes = sorted(set(range(1, max(seqs) + 1)) - seqs)
        if holes:
            gaps.append(f"{len(holes)} world messages missing (sequence numbers {holes[:8]}...)")
    return damage, gaps


def verify(rec: Recording) -> tuple[bool, list[str]]:
    """Re-simulate every recorded episode; compare each recorded vision, event and result exactly."""
    lines, ok = [], True
    eps = episodes_of(rec)
    if not eps:
        return False, ["no episode start in the recording: nothing to verify"]
    for did0, ep in sorted(eps.items()):
        st = ep["start"]
        name = f"episode {st['episode']} (seed {st['seed']})"
        cfg = WorldConfig.from_dict(st["config"])
        world = World.from_seed(cfg, st["seed"])
        problems: list[str] = []
        if world.map.hash() != st["map_hash"]:
            problems.append(f"map hash {world.map.hash()} != recorded {st['map_hash']}")
        if ep["applied_twice"]:
            problems.append(f"decisions {sorted(set(ep['applied_twice']))[:5]} applied more than once")
        checked = 0
        if not problems:
            problems, checked = _resimulate(world, ep, did0)
        if not problems and ep["result"] is not None:
            if not world.done:
                problems.append(f"decision {did0 + world.t} is missing from the recording")
            elif ep["result"]["metrics"] != world.metrics.to_dict():
                problems.append(f"metrics differ: recorded {ep['result']['metrics']} vs {world.metrics.to_dict()}")
        if problems:
            ok = False
            lines.append(f"FAIL {name}: " + "; ".join(problems[:3]))
        else:
            tail = "" if ep["result"] is not None else " (recording ends inside this episode)"
            lines.append(f"ok   {name}: {world.t} decisions, {checked} recorded states identical{tail}")
    return ok, lines


def _resimulate(world: World, ep: dict[str, Any], did0: int) -> tuple[list[str], int]:
    """(problems, states checked): `world` stepped through the episode's recorded actions from decision
    `did0`, each recorded vision and event compared as it comes; it stops after the first decision that
    differs, since every later state would differ too."""
    events, visions = ep["events"], ep["visions"]
    recorded = (events[did]["action"] for did in takewhile(events.__contains__, count(did0)))

    def visions_differ(w: World) -> list[str]:
        did = did0 + w.t
        return [p for v in visions.get(did, []) for p in _check_vision(w, v, did)]

    checked = 0
    for did, (_, problems, res) in zip(count(did0), replay_steps(world, recorded, visions_differ)):
        checked += len(visions.get(did, [])) + 1
        problems += _check_event(world, res, events[did], did)
        if problems:
            return problems, checked
    checked += len(visions.get(did0 + world.t, []))
    return visions_differ(world), checked


def _check_vision(world: World, v: dict[str, Any], did: int) -> list[str]:
    j = v["rover"]
    want = {"t": world.t, "turn": world.turn, "pos": world.positions[j].tolist(), "carrying": bool(world.carrying[j]),
            "mine": world.map.mines[j].tolist(), "blender": world.map.blender.tolist(),
            "vision": world.vision(j).tobytes(),
            "done": DONE_SUCCESS if world.terminated else DONE_TRUNCATED if world.truncated else DONE_RUNNING}
    return [f"decision {did}: rover {j}'s vision field {k} differs" for k, x in want.items() if v[k] != x]


def _check_event(world: World, res, e: dict[str, Any], did: int) -> list[str]:
    want = {"rover": res.rover, "event": int(res.event), "entered": res.entered_zone, "reward": res.reward,
            "positions": world.positions.tolist(), "carrying": world.carrying.tolist(),
            "arrived": world.arrived.tolist(), "turn": world.turn, "terminated": world.terminated,
            "truncated": world.truncated, "t": world.t - 1}
    return [f"decision {did}: {k} recorded {e[k]!r:.60} vs re-simulated {x!r:.60}" for k, x in want.items() if e[k] != x]


def open_publisher(args: argparse.Namespace) -> Node:
    """The replay's Zenoh session. Given no endpoint or config and finding no router to connect to,
    it becomes the router itself (listening where the fleet's router would), so subscribers connect to it."""
    try:
        return Node(args, "replay")
    except SessionError:
        if args.connect or args.listen or args.config or args.mode:
            raise
        print(f"note: no router at {DEFAULT_ENDPOINT}: serving as the router there "
              f"(subscribe with -m client -e {DEFAULT_ENDPOINT})", file=sys.stderr, flush=True)
        args.mode, args.listen = "router", [DEFAULT_ENDPOINT]
        return Node(args, "replay")


def paced(rec: Recording, speed: float) -> Iterator[Message]:
    """The recorded wire messages (not the Foxglove channels beside them) in receive order, each
    released at its recorded time x speed from the first (0: no pacing)."""
    msgs = sorted(rec.wire_messages(), key=lambda m: m.log_time)
    t_rec0, t0 = (msgs[0].log_time if msgs else 0), time.perf_counter()
    for m in msgs:
        if speed > 0:
            delay = (m.log_time - t_rec0) / 1e9 / speed - (time.perf_counter() - t0)
            if delay > 0:
                time.sleep(delay)
        yield m


def publish(rec: Recording, args: argparse.Namespace) -> int:
    """Put every recorded message back on Zenoh at the recorded pace (x --speed; 0: no pacing)."""
    install_shutdown_handlers()
    node = open_publisher(args)
    old_prefix = rec.metadata.get(RUN_METADATA, {}).get("prefix")
    new_prefix = node.keys.prefix
    time.sleep(args.wait_s)  # let subscribers be discovered: a put before that is lost
    pubs: dict[str, Any] = {}
    t0 = time.perf_counter()
    n = 0
    try:
        for m in paced(rec, args.speed):
            topic = rec.topic(m)
            if old_prefix and topic.startswith(old_prefix + "/"):
                topic = new_prefix + topic[len(old_prefix):]
            if topic not in pubs:
                pubs[topic] = node.publisher(topic)
            pubs[topic].put(m.data)
            n += 1
    except Shutdown:
        pass
    finally:
        node.close()
    print(f"re-published {n} messages under {new_prefix} in {time.perf_counter() - t0:.2f} s")
    return 0


def serve_live(rec: Recording, args: argparse.Namespace) -> int:
    """Serve the recording to Foxglove over WebSocket (radio.live_server), paced from the first subscription."""
    from radio.live_server import serve

    install_shutdown_handlers()
    # every decision's scene: no fleet shares the CPU here
    server = serve(args.live, rec.keys("lunar/replay"), scene_hz=None)
    n = 0
    try:
        print(f"live view on {server.url}: waiting for a Foxglove client to subscribe", flush=True)
        while not server.subscribed.wait(0.2):
            pass
        time.sleep(args.wait_s)  # the client's other subscriptions follow its first
        for m in paced(rec, args.speed):
            server.feed(rec.topic(m), m.data)
            n += 1
        time.sleep(args.wait_s)  # let the server's queues drain to the client
    except Shutdown:
        pass
    finally:
        server.close()
    print(f"served {n} recorded messages live")
    return 0


def draw(rec: Recording, png: Path) -> list[str]:
    from worldsim import render

    out = []
    for did0, ep in sorted(episodes_of(rec).items()):
        st = ep["start"]
        world = World.from_seed(WorldConfig.from_dict(st["config"]), st["seed"])
        traj = [world.positions.copy()] + [np.array(e["positions"]) for _, e in sorted(ep["events"].items())]
        k = st["episode"]
        path = png if k == 0 else png.with_name(f"{png.stem}-ep{k}{png.suffix}")
        path.parent.mkdir(parents=True, exist_ok=True)
        render.save_png(world.map, traj, path, title=f"seed {st['seed']}: {len(traj) - 1} recorded decisions")
        out.append(str(path))
    return out


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", type=Path, nargs="+", help="an MCAP recording (finalised or cut short); several: a crashed "
                                                      "recorder's file, then its restarts', read as one")
    p.add_argument("--verify", action="store_true", help="re-simulate and check every recorded state bit for bit, "
                                                         "and that nothing of the run is lost")
    p.add_argument("--allow-partial", action="store_true",
                   help="with --verify: accept a recovered prefix of the run (a cut file, episodes missing at the end), "
                        "still reporting what is missing")
    p.add_argument("--publish", action="store_true", help="re-publish the recording on Zenoh")
    p.add_argument("--live", metavar="[HOST:]PORT", help="serve the recording to the Foxglove app over WebSocket "
                                                        "(docs/live.md), from the first client's subscription")
    p.add_argument("--speed", type=non_negative_float, default=1.0,
                   help="pace factor for --publish and --live (0: as fast as possible)")
    p.add_argument("--wait-s", type=non_negative_s, default=1.0, help="wait for subscribers before --publish or --live starts")
    p.add_argument("--png", type=Path, help="draw each recorded episode's paths (episode 0 here)")
    p.add_argument("--foxglove", type=Path, metavar="OUT.mcap",
                   help="export for the Foxglove app (Grid, SceneUpdate, Log)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    add_zenoh_args(p, decision_loop=False)
    p.set_defaults(func=run)


def register(sub: argparse._SubParsersAction) -> None:
    add_subcommand(sub, "replay", "summarise, verify, re-publish or draw an MCAP recording", __doc__, configure_parser)


def run(args: argparse.Namespace) -> int:
    try:
        recs = [read_recording(f) for f in args.file]
    except OSError as e:
        print(f"error: cannot read {e.filename}: {e.strerror}", file=sys.stderr)
        return 2
    empty = [r for r in recs if not r.messages and not r.channels]
    if len(empty) == len(recs) or any(not r.mcap for r in empty):
        print(f"error: {next(r for r in empty if not r.mcap or len(empty) == len(recs)).describe()}", file=sys.stderr)
        return 2
    for r in empty:  # a recorder killed before its first chunk: its successor was sent what it missed
        print(f"{r.path}: holds no message (its recorder was killed before writing one); read on in the others")
    recs = [r for r in recs if r.messages or r.channels]
    rec = recs[0] if len(recs) == 1 else merge_recordings(recs)
    s = recording_summary(rec)
    if args.json:
        print(json.dumps(s, indent=1))
    else:
        print(s["file"])
        for ep in s["episodes"]:
            print(f"  episode {ep['episode']} seed {ep['seed']}: {ep['recorded_decisions']} decisions recorded, "
                  f"{ep['outcome']}")
        r = s["response_us"]
        if r.get("n"):
            print(f"  response (recorded at the world): p50 {r['p50']:.0f} us, p99 {r['p99']:.0f} us, max {r['max']:.0f}")
    rc = 0
    if args.verify:
        ok, lines = verify(rec)
        damage, gaps = losses(recs, rec)
        print("\n".join(lines + [f"DAMAGED {d}" for d in damage] + [f"MISSING {g}" for g in gaps]))
        if not ok or damage:
            print("verify: " + ("MISMATCH" if not ok else "DAMAGED"))
            rc = 1
        elif gaps:
            print("verify: every recorded state matches, but the recording is not whole"
                  + (" (accepted: --allow-partial)" if args.allow_partial else ""))
            rc = 0 if args.allow_partial else 1
        else:
            print("verify: every recorded state matches the re-simulation, and nothing is missing")
    if args.png:
        print("drew " + ", ".join(draw(rec, args.png)))
    if args.foxglove:
        from lunarfleet.foxglove_export import export
        print(f"wrote {export(rec, args.foxglove)} Foxglove messages to {args.foxglove}")
    if args.live:
        try:
            rc = serve_live(rec, args) or rc
        except (ValueError, SessionError) as e:
            print(f"error: --live {e}", file=sys.stderr)
            return 2
    if args.publish:
        try:
            rc = publish(rec, args) or rc
        except SessionError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    return rc
