"""What a rover that comes back is sent: its vision of the pending decision, naming the rovers
whose state that decision changed, so that nobody decides on their old states with it."""
from __future__ import annotations

import time

import zenoh

from radio import wire
from tests.fleet_helpers import free_port, fresh_run, wait_for
from tests.test_retention import node
from tests.test_trust import plain_config
from worldsim.engine import World
from worldsim.run import run_config
from worldsim.server import WorldServer, changed_rovers

CFG = run_config("paper")
SEED = 1000


def mover_action() -> int:
    """A move of rover 0 at the episode's first decision that changes its cell."""
    for a in range(4):
        w = World.from_seed(CFG, SEED)
        old = tuple(w.positions[0].tolist())
        w.step(a)
        if tuple(w.positions[0].tolist()) != old:
            return a
    raise AssertionError("rover 0 cannot move on this map")


def test_a_rover_that_comes_back_is_told_who_changed():
    """Rover 0 moves; rover 1 comes back while the next decision is pending. Its re-sent vision
    names rover 0 among the changed rovers (it said only rover 1: a coordinator taking that report
    first decided on rover 0's old cell, and a chaos run's episode diverged)."""
    port = free_port()
    server = WorldServer(node(f"lunar/{fresh_run()}", "world", port), CFG, "paper", [], (0.2, 0.05, 1.0))
    other = zenoh.open(plain_config(port))
    try:
        sub = other.declare_subscriber(server.keys.vision(1), zenoh.handlers.RingChannel(64))
        server.go(server.begin_episode(0, SEED))
        a = mover_action()
        body = {"rover": 0, "action": a, "policy_us": 0, "coord_us": 0, "rover_us": 0, "guard": False,
                "report_ns": 0, "report_us": 0, "cmd_us": 0}
        assert server.on_act(server.keys.act(0), wire.encode("act", 0, body, "rover/0")) == "applied"
        w = World.from_seed(CFG, SEED)
        old = tuple(w.positions[0].tolist())
        w.step(a)
        changed = set(changed_rovers(w, 0, old))
        wait_for(lambda: server.counters.sent.get(server.keys.vision(0), 0) >= 2, 5, "the visions of decision 1")
        time.sleep(0.2)
        while sub.try_recv() is not None:  # what went out before the comeback
            pass
        server.on_presence("rover/1", True)
        deadline = time.monotonic() + 5
        while (sample := sub.try_recv()) is None and time.monotonic() < deadline:
            time.sleep(0.01)
        assert sample is not None, "no vision re-sent to rover 1"
        msg = wire.decode(sample.payload.to_bytes(), "vision")
        assert msg.did == 1 and msg.body["rover"] == 1
        assert set(msg.body["updated"]) == changed | {1} and 0 in msg.body["updated"]
    finally:
        other.close()
        server.node.close()
