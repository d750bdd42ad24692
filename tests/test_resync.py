"""What a rover that comes back is sent: its vision of the pending decision, naming the rovers
whose state that decision changed, so that nobody decides on their old states with it."""
from __future__ import annotations

import threading
import time

import zenoh

from radio import wire
from tests.fleet_helpers import free_port, fresh_run, wait_for
from tests.test_retention import node
from tests.test_trust import plain_config
from worldsim.engine import World
from worldsim.run import run_config
from radio.wire import rover_role
from radio.journal import open_journal, read_journal
from worldsim.server import Journaled, WorldServer, changed_rovers, done_code, read_run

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


def next_copy(sub: zenoh.Subscriber, timeout: float = 5.0) -> wire.Msg | None:
    """The next message on `sub` within `timeout` s, decoded (None if none came)."""
    deadline = time.monotonic() + timeout
    while (sample := sub.try_recv()) is None and time.monotonic() < deadline:
        time.sleep(0.01)
    return None if sample is None else wire.decode_header(sample.payload.to_bytes())


def test_a_returning_rovers_vision_is_re_sent_until_the_decision_is_answered():
    """A rover whose state the pending decision did not change comes back: its vision is re-sent with
    the decision's others, not once (a chaos run's restarted rover lost that one send and dropped every
    command as unsynced, for ever). Here its first send is discarded, as if lost."""
    port = free_port()
    server = WorldServer(node(f"lunar/{fresh_run()}", "world", port), CFG, "paper", [], (0.2, 0.05, 1.0))
    other = zenoh.open(plain_config(port))
    try:
        server.go(server.begin_episode(0, SEED))
        while len(server._updated) == CFG.n_rovers:  # wait in turn until a decision leaves a rover unchanged
            i, did = server._world.turn, server._did
            body = {"rover": i, "action": 0, "policy_us": 0, "coord_us": 0, "rover_us": 0, "guard": False,
                    "report_ns": 0, "report_us": 0, "cmd_us": 0}
            assert server.on_act(server.keys.act(i), wire.encode("act", did, body, rover_role(i))) == "applied"
        back, did = next(j for j in range(CFG.n_rovers) if j not in server._updated), server._did
        sub = other.declare_subscriber(server.keys.vision(back), zenoh.handlers.RingChannel(64))
        time.sleep(0.5)  # the subscription routed to the world's session
        server.on_presence(rover_role(back), True)
        first = next_copy(sub)
        assert first is not None and first[4]["try"] == 0, "the comeback's vision did not go out"
        again = next_copy(sub)  # the first one lost: only a re-send syncs the rover
        assert again is not None, f"rover {back}'s vision was sent once, never re-sent"
        assert again[1] == did and again[4]["rover"] == back and again[4]["try"] > 0
    finally:
        other.close()
        server.node.close()


def test_a_rover_that_asks_is_re_sent_its_vision_and_a_forged_hello_is_dropped():
    """A restarted rover whose liveliness token is a twin of its old one (declared before the router saw
    the old session go) comes back unseen: no presence callback fires. Its `hello` gets it its vision of
    the pending decision; a hello in its name from another process is counted and answered with nothing."""
    port = free_port()
    server = WorldServer(node(f"lunar/{fresh_run()}", "world", port), CFG, "paper", [], (0.2, 0.05, 1.0))
    other = zenoh.open(plain_config(port))
    try:
        hello = wire.encode("hello", wire.NO_DECISION, {"rover": 1}, "rover/1")
        assert server.on_hello(server.keys.hello(1), hello) == "no_episode"  # before any episode: nothing to send
        server.go(server.begin_episode(0, SEED))
        sub = other.declare_subscriber(server.keys.vision(1), zenoh.handlers.RingChannel(64))
        time.sleep(0.5)  # the subscription routed to the world's session
        forged = wire.encode("hello", wire.NO_DECISION, {"rover": 1}, "rover/0")
        assert server.on_hello(server.keys.hello(1), forged) == "wrong_sender"
        assert server.counters.dropped["wrong_sender"] == 1
        while sub.try_recv() is not None:  # the episode's first visions
            pass
        assert server.on_hello(server.keys.hello(1), hello) == "resynced"
        got = next_copy(sub)
        assert got is not None and got[1] == server._did and got[4]["rover"] == 1
    finally:
        other.close()
        server.node.close()


def asks_twice(agent, server: WorldServer, what: str) -> None:
    """Let a rover agent ask for its state, as `run` does once its peers are up, until the world heard it twice."""
    agent._hello_at = time.monotonic() - wire.HELLO_S
    wait_for(lambda: server.counters.recv.get("hello", 0) >= 2, 10, what)


def asks_no_more(server: WorldServer, why: str) -> None:
    """No hello reaches the world for two periods, once one in flight has come."""
    time.sleep(2 * wire.HELLO_S)
    asked = server.counters.recv["hello"]
    time.sleep(2 * wire.HELLO_S)
    assert server.counters.recv["hello"] == asked, why


def test_an_unsynced_rover_says_hello_until_the_world_answers():
    """A real rover agent, past its start, that has had no vision asks the world for its state every
    HELLO_S, and stops asking once a vision has come."""
    from rover_agent.agent import RoverAgent
    from worldsim.run import limits_of
    port = free_port()
    prefix = f"lunar/{fresh_run()}"
    server = WorldServer(node(prefix, "world", port), CFG, "paper", [], (0.2, 0.05, 1.0))
    agent = RoverAgent(node(prefix, "rover/1", port), 1, limits_of(CFG), [], 0.5)
    try:
        server.go(server.begin_episode(0, SEED))
        time.sleep(0.3)  # the rover's subscriptions routed; nothing asked yet: it is not running
        assert server.counters.recv.get("hello", 0) == 0
        asks_twice(agent, server, "two hellos")
        assert server.counters.sent["resync:rover"] >= 2
        agent.decision = server._did  # a vision came
        asks_no_more(server, "a synced rover went on asking")
    finally:
        agent.node.close()
        server.node.close()


def test_on_board_a_late_decision_re_sends_the_decision_befores_visions_too():
    """On board, the rover whose turn a decision was acts at once, so that decision's visions are never
    re-sent, and a share of it lost is never made again: the next turn rover waited its share wait out and
    decided stale (a lossy soak's changed episodes). The next decision's re-sends now carry them too; a
    centralized world re-sends only the pending decision's."""
    for on_board in (True, False):
        port = free_port()
        server = WorldServer(node(f"lunar/{fresh_run()}", "world", port), CFG, "paper", [], (0.05, 0.02, 0.2),
                             on_board=on_board)
        other = zenoh.open(plain_config(port))
        try:
            subs = [other.declare_subscriber(server.keys.vision(j), zenoh.handlers.RingChannel(256))
                    for j in range(CFG.n_rovers)]
            time.sleep(0.5)  # the subscriptions routed to the world's session
            server.go(server.begin_episode(0, SEED))
            i = server._world.turn
            body = {"rover": i, "action": mover_action(), "policy_us": 0, "coord_us": 0, "rover_us": 0,
                    "guard": False, "report_ns": 0, "report_us": 0, "cmd_us": 0}
            assert server.on_act(server.keys.act(i), wire.encode("act", 0, body, rover_role(i))) == "applied"
            time.sleep(0.5)  # decision 1 unanswered: re-sent
            seen = set()
            for sub in subs:
                while (sample := sub.try_recv()) is not None:
                    h = wire.decode_header(sample.payload.to_bytes())
                    seen.add((h[1], h[4]["try"] > 0))
            assert (1, True) in seen, seen
            assert ((0, True) in seen) == on_board, (on_board, seen)
        finally:
            other.close()
            server.node.close()


def test_an_on_board_rover_with_visions_but_no_start_asks_until_the_start_comes():
    """A rover restarted while the world was down (a soak's hang): the restarted world's re-sent visions reach
    it, but its start and history went out before the world knew the episode it rebuilt, so its policy on
    board never starts that episode and the fleet waits for ever. A vision alone is not a sync: it asks
    until the start has come."""
    from rover_agent.agent import RoverAgent
    from rover_agent.onboard import START_GRACE_S, Onboard
    from tests.test_decentralized import Counting, visions_of
    from worldsim.run import limits_of
    port, prefix = free_port(), f"lunar/{fresh_run()}"
    server = WorldServer(node(prefix, "world", port), CFG, "paper", [], (0.2, 0.05, 1.0), on_board=True)
    agent = RoverAgent(node(prefix, "rover/1", port), 1, limits_of(CFG), [], 0.5)
    try:
        onboard = Onboard(1, CFG, Counting(), agent.counters, lambda *a: None, lambda line: None, share_wait_s=5.0,
                          blender_sync=True)
        agent.decide_on_board(onboard)
        world = World.from_seed(CFG, SEED)
        body = dict(visions_of(world, 0, [0, 1]))[1]
        assert agent.on_inbox(agent.keys.vision(1), wire.encode("vision", 0, {**body, "try": 0}, "world")) == "reported"
        assert not onboard.needs_start() and agent.decision == 0  # a start may be a moment behind
        time.sleep(START_GRACE_S + 0.05)
        assert onboard.needs_start()
        asks_twice(agent, server, "two hellos from a rover with a vision")
        onboard.start(0, SEED, 0)  # the world's answer: the episode's start
        assert not onboard.needs_start()
        asks_no_more(server, "a started rover went on asking")
    finally:
        agent.node.close()
        server.node.close()


def test_a_coordinators_sync_is_re_sent_until_the_world_answers():
    """A restarted coordinator's `sync` went out as the world died (a soak's kills): nobody answered, and it
    waited for ever while the restarted world re-sent the pending decision's visions. It re-sends the request
    until an answer comes; here the first one is ignored, as if lost."""
    from coordinator.coordinator import Coordinator
    from tests.fleet_helpers import ObsOnlyPolicy
    from worldsim.run import EpisodeLog
    port, prefix = free_port(), f"lunar/{fresh_run()}"
    hub = node(prefix, "world", port)
    coord = Coordinator(node(prefix, "coordinator", port), CFG.n_rovers, ObsOnlyPolicy(), [], True)
    asks: list[int] = []

    def on_control(sample: zenoh.Sample) -> None:
        msg = wire.decode(sample.payload.to_bytes(), "control")
        if msg.body["op"] != "sync":
            return
        asks.append(msg.body["episode"])
        if len(asks) == 2:  # the first is lost
            body = {"episode": 0, "seed": 0, "running": False, "did0": 0, "pending": 0, "completed": 0}
            hub.session.put(hub.keys.sync, wire.encode("sync", wire.NO_DECISION, body, "world"))
    sub = hub.session.declare_subscriber(hub.keys.control, on_control)
    got: list[dict] = []
    try:
        time.sleep(0.5)  # the subscriptions routed
        t = threading.Thread(target=lambda: got.append(coord.sync(EpisodeLog(None))), daemon=True)
        t.start()
        t.join(15)
        assert got and got[0]["completed"] == 0 and not got[0]["running"], (asks, got)
        assert asks[:2] == [0, 0]
        time.sleep(2.5)  # past the control re-send timeout's ceiling: answered, it stops asking
        assert len(asks) == 2, asks
    finally:
        sub.undeclare()
        coord.node.close()
        hub.close()


def test_a_sync_page_whose_results_stop_short_is_asked_for_again():
    """A restarted coordinator 131 episodes into a soak run was sent the page of their results in one burst,
    and got 100: it waited for the other 31 for ever. A page whose results stop coming short of its count is
    asked for again; here the first answer carries 2 of its 3 results."""
    from coordinator.coordinator import Coordinator
    from tests.fleet_helpers import ObsOnlyPolicy
    from worldsim.run import EpisodeLog
    port, prefix = free_port(), f"lunar/{fresh_run()}"
    hub = node(prefix, "world", port)
    coord = Coordinator(node(prefix, "coordinator", port), CFG.n_rovers, ObsOnlyPolicy(), [], True)
    asks: list[int] = []

    finished = wire.decode(finished_result()[0], "result").body

    def result(k: int) -> bytes:
        return wire.encode("result", wire.NO_DECISION, {**finished, "episode": k, "response": {"summary": {}, "response_us": [], "coord_us": []}},
                           "world")

    def on_control(sample: zenoh.Sample) -> None:
        msg = wire.decode(sample.payload.to_bytes(), "control")
        if msg.body["op"] != "sync":
            return
        asks.append(msg.body["episode"])
        for k in range(2 if len(asks) == 1 else 3):
            hub.session.put(hub.keys.result, result(k))
        body = {"episode": 3, "seed": 0, "running": False, "did0": 0, "pending": 0, "completed": 3}
        hub.session.put(hub.keys.sync, wire.encode("sync", wire.NO_DECISION, body, "world"))
    sub = hub.session.declare_subscriber(hub.keys.control, on_control)
    done, got = EpisodeLog(None), []
    try:
        time.sleep(0.5)  # the subscriptions routed
        t = threading.Thread(target=lambda: got.append(coord.sync(done)), daemon=True)
        t.start()
        t.join(20)
        assert got and got[0]["completed"] == 3 and len(done) == 3, (asks, got, len(done))
        assert asks[:2] == [0, 0]
    finally:
        sub.undeclare()
        coord.node.close()
        hub.close()


def finished_result() -> tuple[bytes, World]:
    """A finished episode's result message (rover 0 waiting at every turn until truncation) and its world."""
    w = World.from_seed(CFG, SEED)
    actions = []
    while not w.done:
        w.step(0)
        actions.append(0)
    body = {"episode": 0, "seed": SEED, "metrics": w.metrics.to_dict(), "map_hash": w.map.hash(), "actions": actions,
            "response": {}, "wall_ms": 1.0}
    return wire.encode("result", wire.NO_DECISION, body, "world"), w


def test_a_world_restarted_between_episodes_re_sends_the_episodes_end_until_the_next_control():
    """The world died after finishing an episode, before the coordinator heard of it: the restart re-sends
    the episode's final visions and its result until the coordinator's next control, not once (a chaos
    run's coordinator missed the one re-send and waited for the episode's end for 15 minutes). Here the
    first sends are discarded, as if lost."""
    port = free_port()
    result, w = finished_result()
    j = Journaled(results=[result], next_did=len(wire.decode(result, "result").body["actions"]) + 1)
    server = WorldServer(node(f"lunar/{fresh_run()}", "world", port), CFG, "paper", [], (0.2, 0.05, 1.0), journaled=j)
    other = zenoh.open(plain_config(port))
    try:
        visions = other.declare_subscriber(server.keys.vision(0), zenoh.handlers.RingChannel(64))
        results = other.declare_subscriber(server.keys.result, zenoh.handlers.RingChannel(64))
        time.sleep(0.5)  # both subscriptions routed to the world's session
        server.resume(j, 1.0)
        assert next_copy(visions) is not None and next_copy(results) is not None, "the episode's end did not go out"
        vision = next_copy(visions)
        assert vision is not None, "the final vision was sent once, never re-sent"
        assert vision[1] == j.next_did - 1 and vision[4]["done"] == done_code(w) and vision[4]["try"] > 0
        assert next_copy(results) is not None, "the result was sent once, never re-sent"
    finally:
        other.close()
        server.node.close()


def test_a_world_restarted_mid_episode_answers_a_waiting_sync_with_the_running_episode(tmp_path):
    """A coordinator restarted while the world was rebuilding its run from the journal asks `sync` before
    the world knows where the run stands; the answer, sent once the journal is read, said no episode was
    running (the rebuilt world was not yet the running one), so the coordinator asked for that episode
    afresh, the world played on at its pending decision, and both waited for ever (a chaos run)."""
    journal, _ = open_journal(tmp_path / "world.journal")
    first = WorldServer(node(f"lunar/{fresh_run()}", "world", free_port()), CFG, "paper", [], (0.2, 0.05, 1.0),
                        journal=journal)
    try:
        first.go(first.begin_episode(0, SEED))
        for _ in range(3):
            i, did = first._world.turn, first._did
            body = {"rover": i, "action": 0, "policy_us": 0, "coord_us": 0, "rover_us": 0, "guard": False,
                    "report_ns": 0, "report_us": 0, "cmd_us": 0}
            assert first.on_act(first.keys.act(i), wire.encode("act", did, body, rover_role(i))) == "applied"
    finally:
        first.node.close()
        journal.close()
    j = read_run(read_journal(tmp_path / "world.journal")[0], CFG)
    j.ready_ns = time.time_ns()  # the coordinator had said `ready` (go was called directly above)
    port = free_port()
    server = WorldServer(node(f"lunar/{fresh_run()}", "world", port), CFG, "paper", [], (0.2, 0.05, 1.0), journaled=j)
    other = zenoh.open(plain_config(port))
    closing, errors = threading.Event(), []

    def resume() -> None:  # it then plays on, until the test closes its session under it
        try:
            server.resume(j, 0.5)
        except Exception as e:  # noqa: BLE001 - kept, unless it is the closed session's
            if not closing.is_set():
                errors.append(e)
    player = threading.Thread(target=resume, daemon=True)
    try:
        syncs = other.declare_subscriber(server.keys.sync, zenoh.handlers.RingChannel(8))
        time.sleep(0.5)  # the subscription routed to the world's session
        ask = {"op": "sync", "episode": 0, "seed": 0, "nonce": 0}
        assert server.on_control(server.keys.control, wire.encode("control", wire.NO_DECISION, ask, "coordinator")) == "sync"
        player.start()
        deadline = time.monotonic() + 10
        while (sample := syncs.try_recv()) is None and time.monotonic() < deadline:
            time.sleep(0.01)
        assert sample is not None, "the waiting sync was never answered"
        body = wire.decode(sample.payload.to_bytes(), "sync").body
        assert body["running"] and body["episode"] == 0 and body["pending"] == 3, body
        assert not errors, errors
    finally:
        closing.set()
        other.close()
        server.node.close()
        if player.is_alive():
            player.join(5)
