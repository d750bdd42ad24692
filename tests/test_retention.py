"""The world keeps each message until the recorder has it on disk (`radio.retention`): what the
recorder never got is re-sent to it, at a restart's request, when its acks show it overlooked, and
at the run's end; and a restart's burst of re-sends is not dropped by a full queue."""
from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager

import zenoh

from radio import wire
from radio.mcap_reader import read_recording
from radio.mcap_writer import McapSink
from radio.retention import Retention
from radio.session import Node, add_zenoh_args
from tests.fleet_helpers import ROOT, free_port, fresh_run, wait_for
from worldsim.run import run_config
from worldsim.server import WorldServer


def node(prefix: str, role: str, port: int) -> Node:
    """The world listens on the port, any other role connects to it."""
    p = argparse.ArgumentParser()
    add_zenoh_args(p)
    flag = "-l" if role == "world" else "-e"
    return Node(p.parse_args(["--prefix", prefix, flag, f"tcp/127.0.0.1:{port}"]), role, connect_default=())


def result(k: int) -> bytes:
    body = {"episode": k, "seed": k, "metrics": {}, "response": {}, "wall_ms": 1.0, "map_hash": "h", "actions": [0]}
    return wire.encode("result", -1, body, "world")


def test_the_runs_end_resends_what_the_recorder_never_got(tmp_path):
    """A world with a recorder process: 20 messages numbered and kept but never put (what a full
    queue drops), then 5 put. The recorder acknowledges the 5 and the world still keeps the 20;
    the end's drain re-sends them, and the finalised file holds all 25, once each."""
    prefix, port, path = f"lunar/{fresh_run()}", free_port(), tmp_path / "r.mcap"
    server = WorldServer(node(prefix, "world", port), run_config("paper"), "paper",
                         ["recorder"], (0.2, 0.05, 1.0))
    server.node.announce()
    rec = subprocess.Popen([sys.executable, "-m", "radio.recorder", str(path), "--prefix", prefix,
                            "-e", f"tcp/127.0.0.1:{port}", "--flush-ms", "50"], cwd=ROOT)
    try:
        wait_for(lambda: "recorder" in server.node.presence.alive, 30, "the recorder")
        key = server.keys.result
        wait_for(lambda: server.counters.recv.get("ack", 0) > 0, 10, "the recorder's request for the rest")
        lost = [server._number(key, result(k), journal=False) for k in range(20)]
        for k in range(20, 25):
            server._emit(server.pubs["result"], key, result(k))
        wait_for(lambda: len(server.retention) == len(lost), 10, "the put messages acknowledged")
        assert server.retention.drain(5.0) == 0
        assert server.counters.sent["backfill"] >= len(lost)
    finally:
        rec.send_signal(signal.SIGINT)
        rec.wait(10)
        server.node.close()
    got = read_recording(path)
    assert got.complete
    assert sorted(seq for _, seq in got.world_seqs()) == list(range(1, 26))


def test_drain_says_what_no_recorder_took():
    """A subscriber that never acknowledges: the drain re-sends every DRAIN_RESEND_S what is not
    acknowledged, gives up at its timeout and says how many the recording lacks."""
    with sessions() as (world, sub):
        r = Retention(world.publisher(world.keys.backfill, block=True), world.counters, "world")
        wait_for(lambda: r.pub.matching_status.matching, 10, "the subscriber")
        for seq in (1, 2, 3):
            r.keep(seq, world.keys.result, result(seq))
        r.acked([3], resend=False)
        t = time.monotonic()
        assert r.drain(1.2) == 2
        assert 1.2 <= time.monotonic() - t < 2.0
        wait_for(lambda: world.counters.sent["backfill"] >= 4, 2, "two re-sends")
        seqs = received(sub, world.counters.sent["backfill"])
        assert set(seqs) == {1, 2} and seqs.count(1) >= 2


def test_a_restarts_burst_of_backfill_is_not_dropped():
    """20,000 kept messages of 1.5 KiB, all asked for at once (a restarted recorder's request):
    every one arrives (with Zenoh's default congestion control, a quarter were dropped here)."""
    n = 20_000
    with sessions(n) as (world, sub):
        r = Retention(world.publisher(world.keys.backfill, block=True), world.counters, "world")
        wait_for(lambda: r.pub.matching_status.matching, 10, "the subscriber")
        for seq in range(1, n + 1):
            r.keep(seq, world.keys.result, bytes(1500))
        r.acked([], resend=True)
        wait_for(lambda: world.counters.sent["backfill"] == n, 60, "the burst sent")
        assert sorted(received(sub, n)) == list(range(1, n + 1))


@contextmanager
def sessions(capacity: int = 1024) -> Iterator[tuple[Node, zenoh.Subscriber]]:
    """A world's node and, in a second session connected to it, a subscriber to its backfill."""
    prefix, port = f"lunar/{fresh_run()}", free_port()
    world = node(prefix, "world", port)
    other = node(prefix, "recorder", port)
    try:
        yield world, other.session.declare_subscriber(world.keys.backfill, zenoh.handlers.RingChannel(capacity + 1))
    finally:
        other.close()
        world.close()


def received(sub: zenoh.Subscriber, n: int, timeout: float = 10.0) -> list[int]:
    """The sequence numbers of the first n backfills the subscriber gets within timeout."""
    got, deadline = [], time.monotonic() + timeout
    while len(got) < n and time.monotonic() < deadline:
        s = sub.try_recv()
        if s is None:
            time.sleep(0.01)
            continue
        got.append(wire.decode(s.payload.to_bytes(), "backfill").body["seq"])
    return got


def test_a_copy_of_a_message_on_disk_is_acknowledged_again(tmp_path):
    """The world re-sends what it holds unacknowledged; if the recorder's acknowledgement was lost,
    the copy must be acknowledged again (not only dropped as a duplicate), or the world would keep
    it, and re-send it, to the end of the run."""
    acks: list[list[int]] = []
    keys = wire.Keys("lunar/acks")
    sink = McapSink(tmp_path / "a.mcap", keys, {"prefix": keys.prefix}, 16 * 1024, 0.05, on_flushed=acks.append)
    sink.write(keys.result, result(0), time.time_ns(), 7)
    wait_for(lambda: [7] in acks, 5, "the first acknowledgement")
    sink.write(keys.result, result(0), time.time_ns(), 7)
    wait_for(lambda: acks.count([7]) == 2, 5, "the copy acknowledged again")
    sink.close()
    assert sink.duplicates == 1 and [seq for _, seq in read_recording(tmp_path / "a.mcap").world_seqs()] == [7]
