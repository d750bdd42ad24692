"""The live view (`--live`, for the Foxglove app): a real fleet with `--live`, real WebSocket clients speaking Foxglove's
protocol, the map and every rover position checked against the world re-simulated from the run's
actions, a client that never reads beside them, and the same metrics as a run without a viewer;
`replay --live`; bad addresses refused before anything starts."""
from __future__ import annotations

import json
import uuid

import numpy as np
import pytest

from tests.fleet_helpers import free_port, lunarfleet, processes_with, run_cli
from tests.foxglove_client import Client
from radio import wire
from radio.foxglove_channels import FoxgloveView
from worldsim.engine import Action, Event, World, replay
from worldsim.run import run_config

EPISODES = 6


def positions_of(msg) -> tuple[int, int, dict[int, list[int]]]:
    """(episode, decisions applied, rover -> [row, col]) of a decoded foxglove.SceneUpdate."""
    rovers, meta = {}, {}
    for e in msg.entities:
        meta = {kv.key: int(kv.value) for kv in e.metadata}
        if e.id.startswith("rover/"):
            p = e.cubes[0].pose.position
            rovers[int(e.id.split("/")[1])] = [int(p.y - 0.5), int(p.x - 0.5)]
    return meta["episode"], meta["t"], rovers


def world_positions(seed: int, actions: list[int]) -> list[list[list[int]]]:
    """The rovers' positions in the world of seed after 0, 1, ... of actions."""
    return [p.tolist() for p in replay(run_config("paper"), seed, actions).trajectory]


def test_names_on_the_wire_are_the_engines():
    assert wire.ACTION_NAMES == tuple(a.name.lower() for a in Action)
    assert wire.EVENT_NAMES == tuple(e.name.lower() for e in Event)


def test_the_view_skips_what_does_not_fit():
    """The recorder and the viewer feed it every message, garbage too: it must never raise."""
    keys = wire.Keys("lunar/t")
    view = FoxgloveView(keys)
    assert view.feed(keys.event, b"\xc1garbage", 1) == []
    assert view.feed(keys.event, wire.encode("map", 0, {"x": 1}, "world"), 1) == []  # wrong kind for the key
    odd = {"role": "rover/0", "counters": {"recv": [1, 2], "sent": {"retransmits:obs": 2, "x": "y"}, "dropped": "x"},
           "nonce": 7}
    (topic, _), = view.feed(keys.stats("rover/0"), wire.encode("stats", wire.NO_DECISION, odd, "rover/0"), 1)
    assert topic == "/events"
    event = {"episode": 0, "t": 0, "rover": 0, "action": 1, "event": 0, "entered": False, "reward": 0.0,
             "positions": [[1, 1]], "carrying": [False], "arrived": [False], "turn": 0, "terminated": False,
             "truncated": False, "response_us": 5, "policy_us": 1, "coord_us": 2, "rover_us": 1}
    assert view.feed(keys.event, wire.encode("event", 0, event, "world"), 1) == []  # no map yet: nothing to draw on


def test_live_view_of_a_real_fleet(tmp_path):
    run, port = f"l{uuid.uuid4().hex[:10]}", free_port()
    proc = lunarfleet("launch", "--run", run, "--policy", "bfs", "--episodes", str(EPISODES), "--live", str(port),
                      "--json", str(tmp_path / "live.json"))
    url = f"ws://127.0.0.1:{port}"
    client, stalled = Client(url), Client(url, max_queue=1)  # the second never reads: the server drops its frames
    reader = client.read()
    out, _ = proc.communicate(timeout=240)
    assert proc.returncode == 0, out
    assert f"live view on {url}" in out
    reader.join(timeout=30)
    stalled.close()
    assert not processes_with(f"lunar/{run}")
    topics = {c["topic"]: c for c in client.channels.values()}
    assert {t: c["schemaName"] for t, c in topics.items() if c["encoding"] == "protobuf"} == {
        "/map": "foxglove.Grid", "/scene": "foxglove.SceneUpdate", "/events": "foxglove.Log"}
    live = json.loads((tmp_path / "live.json").read_text())
    episodes = {ep["episode"]: ep for ep in live["episodes"]}

    # the scenes of each episode come in order (at most --scene-hz of them, the first and the last
    # always) and put every rover where the world had it
    scenes = [positions_of(m) for m in client.topic("/scene")]
    by_episode: dict[int, list[tuple[int, dict[int, list[int]]]]] = {}
    for ep, t, rovers in scenes:
        by_episode.setdefault(ep, []).append((t, rovers))
    complete = 0
    for ep, seq in by_episode.items():
        ts = [t for t, _ in seq]
        assert ts == sorted(set(ts)), f"episode {ep}: scenes out of order or repeated: {ts[:20]}"
        truth = world_positions(episodes[ep]["seed"], episodes[ep]["actions"])
        for t, rovers in seq:
            assert [rovers[i] for i in range(len(rovers))] == truth[t], f"episode {ep} after {t} decisions"
        complete += ts[0] == 0 and ts[-1] == len(truth) - 1
    assert complete >= EPISODES - 2, f"only {complete} episodes seen from start to end: {sorted(by_episode)}"
    assert len(client.topic("/response")) >= sum(len(episodes[ep]["actions"]) for ep in by_episode if ep)

    # the grids are the worlds' terrain
    grids = client.topic("/map")
    assert grids
    seeds = {episodes[ep]["seed"] for ep in by_episode}
    terrain = {World.from_seed(run_config("paper"), s).map.grid.astype(np.uint8).tobytes() for s in seeds}
    for g in grids:
        assert g.column_count == 20 and g.frame_id == "map" and g.fields[0].name == "terrain"
        assert g.data in terrain
    decisions = client.topic("/decision")
    assert decisions and {"rover", "action", "guard", "policy_us"} <= set(decisions[0])
    response = client.topic("/response")
    assert response and all(r["response_us"] >= r["coord_us"] for r in response)
    assert any(m.name == "decision" for m in client.topic("/events"))

    # the viewer changed nothing the fleet decided
    r = run_cli("launch", "--run", f"n{uuid.uuid4().hex[:10]}", "--policy", "bfs", "--episodes", str(EPISODES),
                "--json", str(tmp_path / "none.json"), timeout=240)
    assert r.returncode == 0, r.stdout + r.stderr
    none = json.loads((tmp_path / "none.json").read_text())
    assert [ep["metrics"] for ep in live["episodes"]] == [ep["metrics"] for ep in none["episodes"]]
    assert [ep["actions"] for ep in live["episodes"]] == [ep["actions"] for ep in none["episodes"]]


def test_live_view_on_board_gives_each_rover_its_own_belief_channel():
    """Decentralized mode: `/belief/rover<i>`, a grid per rover of what it knows of the map, 3 where it has seen
    nothing; each grows as the rover and the shares it takes show it more."""
    run, port = f"l{uuid.uuid4().hex[:10]}", free_port()
    proc = lunarfleet("launch", "--run", run, "--mode", "decentralized", "--policy", "belief-greedy", "--episodes", "1",
                      "--seed", "5040", "--delay", "5ms", "--live", str(port))
    client = Client(f"ws://127.0.0.1:{port}")
    reader = client.read()
    out, _ = proc.communicate(timeout=240)
    assert proc.returncode == 0, out
    reader.join(timeout=30)
    topics = {c["topic"]: c["schemaName"] for c in client.channels.values()}
    assert topics.get("/belief/rover0") == topics.get("/belief/rover1") == "foxglove.Grid"
    grids = client.topic("/belief/rover0")
    assert grids and all(g.fields[0].name == "known" and g.column_count == 20 for g in grids)
    seen = [sum(v != 3 for v in g.data) for g in grids]
    assert seen == sorted(seen) and seen[-1] > 81


@pytest.mark.parametrize("address", ["notaport", "70000", "host:", "[::1:80"])
def test_bad_live_address_is_refused_before_any_process_starts(address):
    run = f"b{uuid.uuid4().hex[:10]}"
    r = run_cli("launch", "--run", run, "--live", address, timeout=60)
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [r.stderr.strip()], r.stderr
    assert r.stderr.startswith("lunarfleet launch: error: --live") and "[HOST:]PORT" in r.stderr
    assert "launching" not in r.stdout and not processes_with(f"lunar/{run}")


def test_replay_live_serves_a_recording(tmp_path):
    path = tmp_path / "run.mcap"
    r = run_cli("launch", "--policy", "bfs", "--episodes", "2", "--record", str(path), "--json", str(tmp_path / "s.json"))
    assert r.returncode == 0, r.stdout + r.stderr
    summary = json.loads((tmp_path / "s.json").read_text())
    port = free_port()
    proc = lunarfleet("replay", str(path), "--live", str(port), "--speed", "4", "--wait-s", "0.5")
    client = Client(f"ws://127.0.0.1:{port}")
    reader = client.read()
    out, _ = proc.communicate(timeout=120)
    reader.join(timeout=30)
    assert proc.returncode == 0 and "served" in out, out
    scenes = [positions_of(m) for m in client.topic("/scene")]
    for ep in summary["episodes"]:
        truth = world_positions(ep["seed"], ep["actions"])
        seen = [(t, rovers) for e, t, rovers in scenes if e == ep["episode"]]
        assert [t for t, _ in seen] == list(range(len(truth)))
        assert all([rv[i] for i in range(len(rv))] == truth[t] for t, rv in seen)
    assert len(client.topic("/map")) >= len(summary["episodes"])


def test_the_viewer_obeys_only_the_coordinators_exit():
    """An `exit` from anyone but the coordinator is counted as forged and does not end the live view."""
    from types import SimpleNamespace

    from radio.viewer import Viewer

    keys, counters = wire.Keys("lunar/t"), wire.Counters("viewer")
    me = SimpleNamespace(node=SimpleNamespace(counters=counters))
    body = {"op": "exit", "episode": 0, "seed": 0, "nonce": 0}
    assert not Viewer._is_exit(me, keys.control, wire.encode("control", wire.NO_DECISION, body, "rover/1"))
    assert counters.dropped["not_the_coordinator"] == 1
    assert Viewer._is_exit(me, keys.control, wire.encode("control", wire.NO_DECISION, body, "coordinator"))


def test_live_wait_starts_the_run_only_once_a_client_watches(tmp_path):
    """With --live-wait nothing runs until a Foxglove client subscribes; the client then sees the
    first episode from its first decision."""
    run, port = f"w{uuid.uuid4().hex[:10]}", free_port()
    proc = lunarfleet("launch", "--run", run, "--policy", "bfs", "--episodes", "2", "--live", str(port), "--live-wait",
                      "--json", str(tmp_path / "s.json"))
    try:
        proc.wait(timeout=4)
    except Exception:  # noqa: BLE001 - still waiting, as it should
        pass
    assert proc.poll() is None and not (tmp_path / "s.json").exists()
    client = Client(f"ws://127.0.0.1:{port}")
    reader = client.read()
    out, _ = proc.communicate(timeout=240)
    assert proc.returncode == 0, out
    assert "--live-wait" in out and "live view on" in out
    reader.join(timeout=30)
    first = [t for ep, t, _ in (positions_of(m) for m in client.topic("/scene")) if ep == 0]
    assert first and first[0] == 0, first[:5]


def test_live_wait_needs_live():
    r = run_cli("launch", "--live-wait", timeout=60)
    assert r.returncode == 2 and "--live-wait" in r.stderr and r.stderr.count("\n") == 1, r.stderr
