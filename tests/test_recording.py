"""MCAP recording and replay: layout, bit-for-bit verification (and its failure on a tampered
file), recovery of what a SIGKILLed recorder left, re-publishing on Zenoh, and the Foxglove
channels beside the wire's."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import time
import uuid

import mcap.reader
import numpy as np
import pytest
import zenoh
from mcap.writer import Writer

from policies.registry import load_policy
from tests.fleet_helpers import free_port, lunarfleet, processes_with, run_cli, wait_for
from tests.foxglove_client import proto_class
from radio import wire
from radio.mcap_reader import END_METADATA, RUN_METADATA, read_recording
from worldsim.engine import World, replay_steps
from worldsim.run import run_config


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    d = tmp_path_factory.mktemp("rec")
    run = f"r{uuid.uuid4().hex[:10]}"
    r = run_cli("launch", "--run", run, "--episodes", "2", "--record", str(d / "run.mcap"), "--json", str(d / "s.json"))
    assert r.returncode == 0, r.stdout + r.stderr
    return d / "run.mcap", json.loads((d / "s.json").read_text())


def test_layout_channels_schemas_metadata(recording):
    path, summary = recording
    prefix = summary["prefix"]
    with open(path, "rb") as f:  # the official reader takes the finalised file
        reader = mcap.reader.make_reader(f)
        s = reader.get_summary()
        topics = {c.topic: c for c in s.channels.values()}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        msgs = list(reader.iter_messages())
    assert {f"{prefix}/world/event", f"{prefix}/rover/0/vision", f"{prefix}/rover/1/act", f"{prefix}/coord/control",
            f"{prefix}/rover/0/obs", f"{prefix}/rover/1/cmd", f"{prefix}/world/result"} <= set(topics)
    wire_topics = {t: c for t, c in topics.items() if t.startswith(prefix + "/")}
    assert all(c.message_encoding == "msgpack" for c in wire_topics.values())
    for c in wire_topics.values():
        sc = s.schemas[c.schema_id]
        assert sc.encoding == "jsonschema" and json.loads(sc.data)["title"] == f"lunarfleet.{c.metadata['kind']}"
    assert json.loads(meta[RUN_METADATA]["config"])["height"] == 20 and "zenoh_config" in meta[RUN_METADATA]
    assert {c.compression for c in s.chunk_indexes} == {"zstd"} and s.statistics.chunk_count > 1
    for _, ch, m in msgs:  # wire bytes as sent: the publish time is the sender's stamp
        if ch.message_encoding != "msgpack":
            continue
        kind, did, ts, sender, _ = wire.decode_header(m.data)
        assert m.publish_time == ts and m.log_time >= ts - 10**9
    assert summary["recording"]["ok"]


def test_verify_passes_on_a_fresh_recording(recording):
    r = run_cli("replay", str(recording[0]), "--verify")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "every recorded state matches" in r.stdout and r.stdout.count("ok   episode") == 2


def _rewrite(src, dst, change):
    """Copy an MCAP file message by message, passing each wire message's (topic, data) through change
    (the Foxglove channels beside them are copied as they are)."""
    rec = read_recording(src)
    with open(dst, "wb") as f:
        w = Writer(f)
        w.start()
        for name, md in rec.metadata.items():
            w.add_metadata(name, md)
        sids = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in rec.schemas.items()}
        cids = {cid: w.register_channel(c.topic, c.message_encoding, sids.get(c.schema_id, 0), c.metadata)
                for cid, c in rec.channels.items()}
        for m in rec.messages:
            wire_channel = rec.channels[m.channel_id].message_encoding == wire.MESSAGE_ENCODING
            data = change(rec.topic(m), m.data) if wire_channel else m.data
            if data is not None:
                w.add_message(cids[m.channel_id], m.log_time, data, m.publish_time, m.sequence)
        w.finish()


def test_verify_fails_on_a_tampered_recording(recording, tmp_path):
    src = recording[0]
    done = []

    def move_a_rover(topic, data):
        if topic.endswith("/world/event") and not done:
            kind, did, _, sender, body = wire.decode_header(data)
            if did == 7:
                body["positions"][0][1] += 1
                done.append(did)
                return wire.encode(kind, did, body, sender)
        return data

    _rewrite(src, tmp_path / "same.mcap", lambda t, d: d)
    assert run_cli("replay", str(tmp_path / "same.mcap"), "--verify").returncode == 0
    _rewrite(src, tmp_path / "tampered.mcap", move_a_rover)
    r = run_cli("replay", str(tmp_path / "tampered.mcap"), "--verify")
    assert done and r.returncode == 1
    assert "FAIL episode 0" in r.stdout and "decision 7: positions" in r.stdout


def wire_messages(rec) -> list:
    """The recording's wire messages (not the Foxglove channels beside them)."""
    return [m for m in rec.messages if rec.channels[m.channel_id].message_encoding == wire.MESSAGE_ENCODING]


def test_sigkill_of_the_recorder_leaves_a_readable_prefix(tmp_path):
    run, path = f"k{uuid.uuid4().hex[:10]}", tmp_path / "killed.mcap"
    proc = lunarfleet("launch", "--run", run, "--policy", "bfs", "--episodes", "500", "--record", str(path))
    wait_for(lambda: path.exists() and len(wire_messages(read_recording(path))) > 300, 60, "messages in the recording")
    (pid, _), = [p for p in processes_with(f"lunar/{run}") if "radio.recorder" in p[1]]
    signal_sent = time.monotonic()
    os.kill(pid, signal.SIGKILL)
    out, _ = proc.communicate(timeout=30)
    # the launcher sees the exit, or the coordinator sees the liveliness token go: either stops the run
    assert proc.returncode == 2 and ("recorder was killed (SIGKILL)" in out or "recorder disappeared" in out), out
    assert not processes_with(f"lunar/{run}")
    rec = read_recording(path)
    assert not rec.complete and len(wire_messages(rec)) > 300 and rec.chunks > 1 and rec.bad_chunks == 0
    assert time.monotonic() - signal_sent < 30
    r = run_cli("replay", str(path), "--verify")
    assert "INCOMPLETE (recovered by linear scan" in r.stdout and "readable" in r.stdout
    assert r.returncode == 1 and "MISSING the recording is cut" in r.stdout, r.stdout  # a loss is loud
    r = run_cli("replay", str(path), "--verify", "--allow-partial")
    assert r.returncode == 0, r.stdout  # what was recovered is a true prefix of the run, and says what is missing
    # (the cut may fall inside an episode or, on a loaded machine, between two: the rest is missing either way)
    assert "are not in the recording" in r.stdout and "accepted: --allow-partial" in r.stdout, r.stdout


def test_replay_publish_reaches_a_subscriber(recording):
    path, summary = recording
    port, prefix = free_port(), f"lunar/p{uuid.uuid4().hex[:8]}"
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", f'["tcp/127.0.0.1:{port}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    got = []
    with zenoh.open(conf) as s:
        s.declare_subscriber(f"{prefix}/world/event", lambda smp: got.append(smp.payload.to_bytes()))
        r = run_cli("replay", str(path), "--publish", "--speed", "0", "--wait-s", "1", "--prefix", prefix,
                    "-e", f"tcp/127.0.0.1:{port}")
        time.sleep(0.3)
    assert r.returncode == 0, r.stdout + r.stderr
    events = sum(ep["metrics"]["decisions"] for ep in summary["episodes"])
    assert len(got) == events and wire.decode(got[0], "event").did == 0


FOXGLOVE_SCHEMAS = {"/map": "foxglove.Grid", "/scene": "foxglove.SceneUpdate", "/events": "foxglove.Log",
                    "/decision": "lunarfleet.Decision", "/response": "lunarfleet.Response",
                    "/values": "lunarfleet.ActionValues"}


def foxglove_channels(path) -> tuple[dict[str, str], dict[str, list]]:
    """The Foxglove channels of an MCAP file, read with the mcap library: topic -> schema name, and
    topic -> messages decoded with the schema the file carries."""
    with open(path, "rb") as f:
        reader = mcap.reader.make_reader(f)
        s = reader.get_summary()
        fox = {c.id: c for c in s.channels.values() if c.message_encoding in ("protobuf", "json")}
        decode = {cid: proto_class(s.schemas[c.schema_id].name, s.schemas[c.schema_id].data).FromString
                  if c.message_encoding == "protobuf" else json.loads for cid, c in fox.items()}
        msgs: dict[str, list] = {c.topic: [] for c in fox.values()}
        for _, ch, m in reader.iter_messages():
            if ch.id in fox:
                msgs[ch.topic].append(decode[ch.id](m.data))
    return {c.topic: s.schemas[c.schema_id].name for c in fox.values()}, msgs


def test_recording_opens_in_foxglove_as_it_is(recording):
    """--record writes Foxglove's channels beside the wire's: the map, every rover after every decision."""
    path, summary = recording
    names, msgs = foxglove_channels(path)
    assert names == FOXGLOVE_SCHEMAS
    grids, scenes = msgs["/map"], msgs["/scene"]
    first = World.from_seed(run_config("paper"), summary["episodes"][0]["seed"])
    assert len(grids) == len(summary["episodes"]) and grids[0].column_count == 20
    assert grids[0].data == first.map.grid.astype("uint8").tobytes()
    decisions = sum(ep["metrics"]["decisions"] for ep in summary["episodes"])
    assert len(scenes) == len(summary["episodes"]) + decisions == len(msgs["/response"]) + len(grids)
    rovers = {e.id: e for e in scenes[0].entities}
    for i, (row, col) in enumerate(first.positions.tolist()):
        p = rovers[f"rover/{i}"].cubes[0].pose.position
        assert (p.x, p.y) == (col + 0.5, row + 0.5)
    assert {e.id for e in scenes[0].entities} == {"site", "rover/0", "rover/1"}


def test_the_policys_values_are_recorded_and_are_the_networks(recording):
    """The default policy (Rainbow) has a Q per action: the coordinator sends them for every
    decision (`coord/values`), the recording keeps them, and they are what the network computes
    for that decision's observation, re-simulated here in process from the applied actions."""
    path, summary = recording
    rec = read_recording(path)
    values = {msg.did: msg.body for _, msg in rec.by_kind("values")}
    starts = {msg.body["episode"]: msg.body for _, msg in rec.by_kind("start")}
    policy = load_policy(summary["policy"])
    cfg = run_config(summary["preset"])

    def decided(w: World) -> tuple[int, np.ndarray]:
        """Whose turn it is and the values the policy computes for the state the fleet decided in."""
        policy.act(w.observe())
        return w.turn, policy.last_values

    checked = 0
    for ep in summary["episodes"]:
        world, did0 = World.from_seed(cfg, ep["seed"]), starts[ep["episode"]]["did0"]
        policy.reset(cfg, None, ep["seed"])
        for k, (applied, (turn, q), _) in enumerate(replay_steps(world, ep["actions"], decided)):
            v = values[did0 + k]
            assert v["meaning"] == "q" and v["rover"] == turn and v["action"] == applied
            assert np.allclose(v["values"], q, rtol=1e-5, atol=1e-6), (did0 + k, v, q)
            checked += 1
    assert checked == len(values) == summary["decisions"]
    # ... and the Foxglove view names them by action, with the favourite and its lead
    shown = foxglove_channels(path)[1]["/values"]
    assert len(shown) == checked
    first = values[shown[0]["decision"]]["values"]
    assert shown[0]["values"] == dict(zip(wire.ACTION_NAMES, first))
    assert shown[0]["best"] == wire.ACTION_NAMES[int(np.argmax(first))] and shown[0]["margin"] >= 0


def test_a_planner_sends_no_values(tmp_path):
    r = run_cli("launch", "--policy", "bfs", "--episodes", "1", "--record", str(tmp_path / "bfs.mcap"))
    assert r.returncode == 0, r.stdout + r.stderr
    rec = read_recording(tmp_path / "bfs.mcap")
    assert rec.by_kind("event") and not rec.by_kind("values")


def test_foxglove_export(recording, tmp_path):
    path, summary = recording
    r = run_cli("replay", str(path), "--foxglove", str(tmp_path / "fg.mcap"))
    assert r.returncode == 0, r.stdout + r.stderr
    names, msgs = foxglove_channels(tmp_path / "fg.mcap")
    assert names == FOXGLOVE_SCHEMAS
    _, recorded = foxglove_channels(path)  # the same conversion the recorder ran
    assert {t: len(m) for t, m in msgs.items()} == {t: len(m) for t, m in recorded.items()}
    assert msgs["/scene"][-1].entities[1].cubes[0].SerializeToString() == \
        recorded["/scene"][-1].entities[1].cubes[0].SerializeToString()


def _verify(path, *extra) -> subprocess.CompletedProcess:
    return run_cli("replay", str(path), "--verify", *extra)


def test_verify_fails_on_a_truncated_recording(recording, tmp_path):
    """Cut to 60%: the file is not finalised and the second episode is missing or cut short."""
    data = recording[0].read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: int(len(data) * 0.6)])
    r = _verify(tmp_path / "cut.mcap")
    assert r.returncode == 1 and "MISSING the recording is cut" in r.stdout, r.stdout
    assert "episodes [1]" in r.stdout, r.stdout
    assert _verify(tmp_path / "cut.mcap", "--allow-partial").returncode == 0


def test_verify_fails_on_a_missing_episode(recording, tmp_path):
    """A finalised file with every message of episode 1 removed: the run metadata says 2 episodes."""
    rec = read_recording(recording[0])
    did0 = {m.body["episode"]: m.body["did0"] for _, m in rec.by_kind("start")}[1]

    def drop_episode_1(topic, data):
        kind, did, _, _, body = wire.decode_header(data)
        return None if (did >= did0 and kind in ("vision", "event", "obs", "cmd", "act", "start")) or \
            (isinstance(body, dict) and body.get("episode") == 1 and kind in ("result", "map")) else data

    _rewrite(recording[0], tmp_path / "gone.mcap", drop_episode_1)
    r = _verify(tmp_path / "gone.mcap")
    assert r.returncode == 1 and "episodes [1] of 2 are not in the recording" in r.stdout, r.stdout


def test_verify_fails_on_a_flipped_bit(recording, tmp_path):
    """One bit flipped inside a chunk, in the recorder's trailing metadata record, in the summary."""
    data = recording[0].read_bytes()
    rec = read_recording(recording[0])
    assert rec.complete and not rec.crc_errors and rec.bad_chunks == 0
    at_metadata = data.index(b"lunarfleet.recorder") + 30  # the data section's record (the summary indexes it later)
    at_summary = len(data) - 60
    at_chunk = data.index(b"zstd") + 200
    for name, at in (("chunk", at_chunk), ("metadata", at_metadata), ("summary", at_summary)):
        flipped = bytearray(data)
        flipped[at] ^= 0x10
        (tmp_path / f"{name}.mcap").write_bytes(bytes(flipped))
        r = _verify(tmp_path / f"{name}.mcap")
        assert r.returncode == 1 and ("DAMAGED" in r.stdout or "MISMATCH" in r.stdout), (name, r.stdout)
        assert _verify(tmp_path / f"{name}.mcap", "--allow-partial").returncode == 1, name


def test_verify_fails_on_altered_metadata(recording, tmp_path):
    """The recorder's counts rewritten (the file re-finalised, so every CRC holds): they no longer
    match the messages the file holds."""
    rec = read_recording(recording[0])
    with open(tmp_path / "altered.mcap", "wb") as f:
        w = Writer(f)
        w.start()
        for name, md in rec.metadata.items():
            if name == END_METADATA:
                counts = json.loads(md["counts"])
                counts[next(iter(counts))] += 1
                md = md | {"counts": json.dumps(counts)}
            w.add_metadata(name, md)
        sids = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in rec.schemas.items()}
        cids = {cid: w.register_channel(c.topic, c.message_encoding, sids.get(c.schema_id, 0), c.metadata)
                for cid, c in rec.channels.items()}
        for m in rec.messages:
            w.add_message(cids[m.channel_id], m.log_time, m.data, m.publish_time, m.sequence)
        w.finish()
    r = _verify(tmp_path / "altered.mcap")
    assert r.returncode == 1 and "counts in its metadata do not match" in r.stdout, r.stdout


@pytest.mark.parametrize("content,says", [(b"hello, not a recording\n", "not an MCAP file"), (b"", "empty (0 bytes)")])
def test_a_file_that_is_no_recording_is_named_so(tmp_path, content, says):
    path = tmp_path / "x.mcap"
    path.write_bytes(content)
    r = run_cli("replay", str(path))
    assert r.returncode == 2 and says in r.stderr and "INCOMPLETE" not in r.stderr and r.stderr.count("\n") == 1, r.stderr
