"""Hostile input, property-based: every receiver of the fleet (world, coordinator, rover,
recorder's timestamp reader, the wire decoder) is fed random bytes, wrong types, missing
and extra fields, huge values, NaN, wrong decision ids, another rover's id and oversized
payloads. None may raise; every rejection is counted under the reason it returns.

The receivers run in real processes' classes on real Zenoh sessions (joined to a hub
session in this process); hypothesis calls their handlers directly, one message at a time.
"""
from __future__ import annotations

import argparse
import math

import msgpack
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from coordinator.coordinator import Coordinator, DecisionState
from rover_agent.agent import RoverAgent
from rover_agent.agent import configure_parser as rover_parser
from tests.fleet_helpers import ObsOnlyPolicy, free_port
from radio import wire
from worldsim.engine import World
from worldsim.run import limits_of, run_config
from worldsim.server import WorldServer
from radio.session import Node, add_zenoh_args

PREFIX = "lunar/hostile"
CFG = run_config("paper")
KEYS = wire.Keys(PREFIX)
FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])

# ---- strategies --------------------------------------------------------------------------
ints = st.one_of(st.integers(-3, 12), st.integers(-2**63, 2**64 - 1))
floats = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.just(math.nan))
scalars = st.one_of(st.none(), st.booleans(), ints, floats, st.text(max_size=20), st.binary(max_size=40))
values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=5),
                                                       st.dictionaries(st.text(max_size=8), inner, max_size=5)),
                      max_leaves=12)


def valid_body(kind: str, rover: int = 0) -> dict:
    world = World.from_seed(CFG, 1000)
    state = {"rover": rover, "episode": 0, "t": 0, "turn": 0, "pos": world.positions[rover].tolist(),
             "carrying": False, "mine": world.map.mines[rover].tolist(), "blender": world.map.blender.tolist(),
             "vision": world.vision(rover).tobytes(), "updated": [0, 1], "done": 0}
    return {"vision": state, "obs": state,
            "cmd": {"rover": rover, "action": 1, "policy_us": 5, "coord_us": 5, "guard": False, "report_ns": 5,
                    "report_us": 5},
            "act": {"rover": rover, "action": 1, "policy_us": 5, "coord_us": 5, "rover_us": 5, "guard": False,
                    "report_ns": 5, "report_us": 5, "cmd_us": 5},
            "control": {"op": "finish", "episode": 0, "seed": 0, "nonce": 0}}[kind]


@st.composite
def mutated_body(draw, kind: str):
    """A valid body with some fields replaced, removed or added."""
    body = dict(valid_body(kind, draw(st.integers(0, 1))))
    for _ in range(draw(st.integers(0, 3))):
        op = draw(st.sampled_from(["replace", "remove", "add", "keep"]))
        name = draw(st.sampled_from(sorted(body))) if body else "x"
        if op == "replace":
            body[name] = draw(values)
        elif op == "remove":
            body.pop(name, None)
        elif op == "add":
            body[draw(st.text(min_size=1, max_size=8))] = draw(values)
    return body


def envelopes(kind: str):
    """Wire bytes: garbage, broken envelopes, and well-formed envelopes with hostile contents."""
    envelope = st.fixed_dictionaries({
        "v": st.one_of(st.just(wire.SCHEMA_VERSION), values), "k": st.one_of(st.just(kind), st.sampled_from(wire.KINDS), values),
        "d": st.one_of(st.integers(-2, 40), ints, values), "t": st.one_of(st.integers(0, 2**62), values),
        "s": st.sampled_from(["world", "coordinator", "rover/0", "rover/1", "x", ""]),
        "b": st.one_of(mutated_body(kind), values)})
    packed = envelope.map(lambda m: msgpack.packb(m, use_bin_type=True))
    return st.one_of(st.binary(max_size=300), packed, packed.map(lambda b: b[: len(b) // 2]))


# ---- the receivers, on real sessions -----------------------------------------------------
@pytest.fixture(scope="module")
def hub():
    port = free_port()
    conf = zenoh.Config()
    conf.insert_json5("listen/endpoints", f'["tcp/127.0.0.1:{port}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(conf):
        yield port


def node(hub: int, role: str) -> Node:
    p = argparse.ArgumentParser()
    add_zenoh_args(p)
    return Node(p.parse_args(["--prefix", PREFIX, "-e", f"tcp/127.0.0.1:{hub}"]), role)


@pytest.fixture(scope="module")
def world(hub):
    server = WorldServer(node(hub, "world"), CFG, "paper", [], (0.2, 0.05, 1.0))
    server.go(server.begin_episode(0, 1000))
    yield server
    server.node.close()  # an open session's threads would keep the interpreter from exiting


@pytest.fixture(scope="module")
def coordinator(hub):
    policy = ObsOnlyPolicy()
    policy.reset(CFG, None, 0)
    coord = Coordinator(node(hub, "coordinator"), CFG.n_rovers, policy, [], True)
    coord.decision = DecisionState(CFG, 0, 0, 0)
    yield coord
    coord.node.close()


@pytest.fixture(scope="module")
def rover(hub):
    args = rover_parser_args(["--rover", "0", "--prefix", PREFIX, "-e", f"tcp/127.0.0.1:{hub}"])
    agent = RoverAgent(Node(args, "rover/0"), 0, limits_of(CFG), [], 0.5)
    agent.on_inbox(KEYS.vision(0), wire.encode("vision", 0, valid_body("vision"), "world"))  # synced at decision 0
    yield agent
    agent.node.close()


def rover_parser_args(argv):
    p = argparse.ArgumentParser()
    rover_parser(p)
    return p.parse_args(argv)


ACCEPTED = {"applied", "duplicate", "merged", "decided", "done", "reported", "forwarded", "queued", "sync"}


def check_counted(counters: wire.Counters, before: dict, outcome: str) -> None:
    """A rejection is counted once under its reason; an accepted message under recv/duplicates."""
    after = counters.snapshot()
    if outcome in ACCEPTED:
        return
    assert after["dropped"].get(outcome, 0) == before["dropped"].get(outcome, 0) + 1, (outcome, before, after)


@FUZZ
@given(key=st.sampled_from([KEYS.act(0), KEYS.act(1), KEYS.act(7), KEYS.rover("x", "act")]), data=envelopes("act"))
def test_world_takes_any_act(world, key, data):
    before = world.counters.snapshot()
    applied = world.applied
    outcome = world.on_act(key, data)
    check_counted(world.counters, before, outcome)
    assert world.applied == applied + (outcome == "applied")


@FUZZ
@given(data=envelopes("control"))
def test_world_takes_any_control(world, data):
    before = world.counters.snapshot()
    check_counted(world.counters, before, world.on_control(KEYS.control, data))
    while not world._controls.empty():
        world._controls.get()


@FUZZ
@given(key=st.sampled_from([KEYS.obs(0), KEYS.obs(1), KEYS.obs(5), KEYS.rover("01", "obs")]), data=envelopes("obs"))
def test_coordinator_takes_any_report(coordinator, key, data):
    before = coordinator.counters.snapshot()
    check_counted(coordinator.counters, before, coordinator.on_obs(key, data))


@FUZZ
@given(key=st.sampled_from([KEYS.vision(0), KEYS.cmd(0), KEYS.obs(0), KEYS.rover(0, "act")]),
       data=st.one_of(envelopes("vision"), envelopes("cmd")))
def test_rover_takes_anything_and_never_moves_backwards(rover, key, data):
    before = rover.counters.snapshot()
    forwarded, decision = rover.forwarded, rover.decision
    outcome = rover.on_inbox(key, data)
    check_counted(rover.counters, before, outcome)
    assert rover.forwarded >= forwarded and rover.decision >= decision
    assert rover.decision <= decision + rover.window and rover.forwarded < decision + rover.window  # no far jump
    if outcome == "forwarded":  # a new command: from the coordinator, for a decision inside the window
        msg = wire.decode(data, "cmd", rover.limits)
        assert msg.sender == "coordinator" and decision - rover.window <= msg.did < decision + rover.window


@FUZZ
@given(data=st.binary(max_size=500))
def test_publish_time_never_raises(data):
    t = wire.publish_time(data)
    assert t is None or isinstance(t, int)


@FUZZ
@given(kind=st.sampled_from(wire.KINDS), data=st.data())
def test_decode_raises_only_wire_errors(kind, data):
    raw = data.draw(envelopes(kind) if kind in ("vision", "obs", "cmd", "act", "control") else st.binary(max_size=200))
    try:
        wire.decode(raw, kind, limits_of(CFG))
    except wire.WireError as e:
        assert e.reason  # a short reason code for the counters


def test_oversized_payloads_are_refused_by_size(rover, coordinator):
    huge_vision = valid_body("vision") | {"vision": bytes(8 << 20)}
    for who, key in ((rover, KEYS.vision(0)), (coordinator, KEYS.obs(0))):
        data = wire.encode("vision" if who is rover else "obs", 1, huge_vision, "world")
        handler = who.on_inbox if who is rover else who.on_obs
        assert handler(key, data) == "bad_size"
    assert rover.on_inbox(KEYS.cmd(0), bytes(8 << 20)) in {"not_msgpack", "bad_envelope"}


def test_a_rogue_command_is_ignored_by_the_rover(rover):
    """Without ACL anyone on the Zenoh network can publish on a rover's cmd key: the rover still
    moves only on the coordinator's command for the pending decision (a spoofed sender that
    guesses the decision id is the ACL's job: tests/test_security.py)."""
    cmd = valid_body("cmd")
    d = rover.decision
    assert rover.on_inbox(KEYS.cmd(0), wire.encode("cmd", d + 1, cmd, "rogue")) == "not_the_coordinator"
    assert rover.on_inbox(KEYS.cmd(0), wire.encode("cmd", d + 1, cmd | {"rover": 1}, "coordinator")) == "rover_mismatch"
    assert rover.on_inbox(KEYS.cmd(0), wire.encode("cmd", d + 2**40, cmd, "coordinator")) == "out_of_window"
    assert rover.decision == d
    if d > rover.window:
        assert rover.on_inbox(KEYS.cmd(0), wire.encode("cmd", d - rover.window - 1, cmd, "coordinator")) == "stale"


# ---- well-formed lies: valid envelopes and bodies, wrong senders and ids ---------------------
SENDERS = st.sampled_from(["world", "coordinator", "recorder", "rover/0", "rover/1", "rover/9", "", "x"])


OFFSETS = st.one_of(st.integers(-40, 3), st.integers(4, 2**62), st.just(2**40), st.just(-2**62))


def around(pending: int, offset: int) -> int:
    """A decision id from the past, the present, just ahead or the far future of `pending`
    (drawn as an offset: the strategy must not depend on the receiver's state)."""
    return max(wire.NO_DECISION, pending + offset)


@FUZZ
@given(data=st.data())
def test_world_applies_no_forged_act(world, data):
    """A valid act on any rover's key, naming any rover, any sender, any id: applied only when the
    envelope names the key's rover, the id is the pending one and it is that rover's turn; the
    pending id moves by one, only then; a rejection is counted once."""
    key_rover, body_rover = data.draw(st.integers(0, 1)), data.draw(st.integers(0, 1))
    sender, did = data.draw(SENDERS), around(world._did, data.draw(OFFSETS))
    msg = wire.encode("act", did, valid_body("act", body_rover) | {"action": data.draw(st.integers(0, 5))}, sender)
    before, applied, pending, turn = world.counters.snapshot(), world.applied, world._did, world._world.turn
    done = world._world.done
    outcome = world.on_act(KEYS.act(key_rover), msg)
    check_counted(world.counters, before, outcome)
    legit = sender == f"rover/{key_rover}" and body_rover == key_rover and did == pending and turn == key_rover
    assert (outcome == "applied") == (legit and not done), (outcome, sender, did, pending)
    assert world.applied == applied + (outcome == "applied") and world._did == pending + (outcome == "applied")


@FUZZ
@given(data=st.data())
def test_one_lie_never_wedges_a_rover(rover, data):
    """After any one well-formed lie (a vision or a command, any sender, any id, this rover's or
    another's), the world's vision of the pending decision is still reported and the
    coordinator's command for it still forwarded (or, if the lie guessed it exactly, forwarded
    already): no id can make the real ones look stale."""
    pending = 10_000
    rover.decision, rover.forwarded, rover.awaiting = pending, pending - rover.window, None
    rover.acts.clear()
    kind = data.draw(st.sampled_from(["vision", "cmd"]))
    body = valid_body(kind, data.draw(st.integers(0, 1)))
    lie = wire.encode(kind, around(pending, data.draw(OFFSETS)), body, data.draw(SENDERS))
    before = rover.counters.snapshot()
    check_counted(rover.counters, before, rover.on_inbox(KEYS.rover(0, kind), lie))
    assert rover.on_inbox(KEYS.vision(0), wire.encode("vision", pending, valid_body("vision"), "world")) in (
        "reported", "duplicate")
    assert rover.on_inbox(KEYS.cmd(0), wire.encode("cmd", pending, valid_body("cmd"), "coordinator")) in (
        "forwarded", "duplicate")


@FUZZ
@given(data=st.data())
def test_forged_control_and_stats_are_refused_and_counted(world, coordinator, data):
    """Controls not from the coordinator are refused by the world; stats on another role's key,
    naming another role or sender, or for a role that is not in the run are refused by the
    coordinator as forged; every refusal counted."""
    sender = data.draw(SENDERS)
    op = data.draw(st.sampled_from(wire.CONTROL_OPS))
    before = world.counters.snapshot()
    outcome = world.on_control(KEYS.control, wire.encode("control", wire.NO_DECISION,
                                                         {"op": op, "episode": 0, "seed": 0, "nonce": 0}, sender))
    check_counted(world.counters, before, outcome)
    assert (outcome in ("queued", "sync")) == (sender == "coordinator")
    while not world._controls.empty():
        world._controls.get()
    key_role, body_role = data.draw(SENDERS), data.draw(SENDERS)
    stats = wire.encode("stats", wire.NO_DECISION, {"role": body_role, "counters": {"recv": {"applied": 12345}},
                                                     "nonce": 7}, sender)
    before, taken = coordinator.counters.snapshot(), {}
    outcome = coordinator.on_stats(KEYS.stats(key_role or "x"), stats, 7, taken)
    check_counted(coordinator.counters, before, outcome)
    assert outcome == "forged_stats" and not taken  # no role is expected in this run, none alive: all forged


def test_a_reasked_finish_takes_the_newer_answer_but_two_answers_to_one_request_are_forged(coordinator):
    """`finish` is re-asked (a new nonce) while some role has not answered: a role that answered
    the earlier request answers again with counters that moved on (it received the re-ask), which
    is no lie; two different answers to one request still are."""
    coordinator.expect.append("rover/0")
    coordinator.node.presence.alive.add("rover/0")
    try:
        coordinator._answered = {}
        answer = lambda nonce, n: wire.encode("stats", wire.NO_DECISION, {  # noqa: E731
            "role": "rover/0", "counters": {"recv": {"control": n}}, "nonce": nonce}, "rover/0")
        taken: dict = {}
        assert coordinator.on_stats(KEYS.stats("rover/0"), answer(1, 1), 1, taken) == "taken"
        assert coordinator.on_stats(KEYS.stats("rover/0"), answer(2, 2), 2, taken) == "taken"
        assert taken["rover/0"] == {"recv": {"control": 2}}
        assert coordinator.on_stats(KEYS.stats("rover/0"), answer(2, 2), 2, taken) == "duplicate"
        assert coordinator.on_stats(KEYS.stats("rover/0"), answer(2, 3), 2, taken) == "forged_stats"
    finally:
        coordinator.expect.remove("rover/0")
        coordinator.node.presence.alive.discard("rover/0")
