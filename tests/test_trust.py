"""Well-formed lies against a real fleet, as a compromised process would tell them: a session
holding rover 1's certificate under the generated ACL cannot move rover 0, change a summary
figure or stop a rover; without the ACL, far-future decision ids do not stall the run and a
forged `exit` is a crash that `--restart-on-crash` repairs, and the run fails loudly for the
forgeries it saw.

The fleet is held at its start by a gate: every process runs with --expect-recorder and no
recorder is started; the test's gate session declares the recorder's liveliness token only
once the rogue session is connected (it has seen the world's token), and answers `finish`
for the recorder. So the rogue is in place before the first decision, whatever the load.
"""
from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
import uuid
from contextlib import ExitStack
from pathlib import Path

import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from experiments.evaluate import run_episode
from policies.registry import load_policy
from radio import wire
from radio.acl import write_fleet_configs
from radio.session import CONFIG_DIR
from tests.fleet_helpers import ROOT, free_port, load_json, processes_with, wait_for
from tests.test_security import config, make_certs
from worldsim.run import run_config

ACT = {"rover": 0, "action": 1, "policy_us": 0, "coord_us": 0, "rover_us": 0, "guard": False, "report_ns": 0,
       "report_us": 0, "cmd_us": 0}
CMD = {"rover": 0, "action": 1, "policy_us": 0, "coord_us": 0, "guard": False, "report_ns": 0, "report_us": 0}
FAR = 2**40


def plain_config(port: int) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


class Gate:
    """Plays the recorder's presence (its acknowledgements, its answer to `finish`) so that the fleet
    starts only when the test says so."""

    def __init__(self, session: zenoh.Session, keys: wire.Keys):
        self.session, self.keys = session, keys
        self._sub = session.declare_subscriber(keys.control, self._on_control)
        self._seqs = session.declare_subscriber(keys.everything, self._on_sample)
        self._token = None

    def _on_sample(self, sample: zenoh.Sample) -> None:
        seq = wire.seq_of_attachment(sample.attachment)
        if seq:
            body = {"seqs": [seq], "resend": False, "high": seq}
            self.session.put(self.keys.recorder_ack, wire.encode("ack", wire.NO_DECISION, body, "recorder"))

    def _on_control(self, sample: zenoh.Sample) -> None:
        try:
            msg = wire.decode(sample.payload.to_bytes(), "control")
        except wire.WireError:
            return
        if msg.body["op"] == "finish" and msg.sender == "coordinator":
            counters = {"recv": {}, "sent": {}, "dropped": {}, "duplicates": {}, "impaired": {}}
            self.session.put(self.keys.stats("recorder"), wire.finish_answer(msg, "recorder", counters))

    def open(self) -> None:
        self._token = self.session.liveliness().declare_token(self.keys.alive("recorder"))


class Rogue:
    """A session that reacts to every event of the run with `lies(keys, did)`: the (key, bytes) it puts."""

    def __init__(self, session: zenoh.Session, keys: wire.Keys, lies):
        self.session, self.keys, self.lies = session, keys, lies
        self.rounds, self.world_seen = 0, threading.Event()
        self._sub = session.declare_subscriber(keys.event, self._on_event, allowed_origin=zenoh.Locality.REMOTE)
        self._live = session.liveliness().declare_subscriber(keys.alive("world"), self._on_world, history=True)

    def _on_world(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self.world_seen.set()

    def _on_event(self, sample: zenoh.Sample) -> None:
        did = wire.decode(sample.payload.to_bytes(), "event").did
        for key, data in self.lies(self.keys, did):
            self.session.put(key, data)
        self.rounds += 1


def launch(run: str, port: int, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "lunarfleet.cli", "launch", "--run", run, "--port", str(port),
                             "--policy", "bfs", "--child-arg=--expect-recorder", "--timeout", "150", *extra],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def bfs_actions(episodes: int) -> list[list[int]]:
    policy, cfg = load_policy("bfs"), run_config("paper")
    return [run_episode(policy, cfg, 1000 + k, blender_sync=True)["actions"] for k in range(episodes)]


def run_with_rogue(tmp_path: Path, open_session, lies, episodes: int, *extra: str):
    """Launch, connect the rogue, open the gate, wait for the end: (returncode, stdout, stderr, summary, rogue)."""
    run, port = f"t{uuid.uuid4().hex[:10]}", free_port()
    keys = wire.Keys(f"lunar/{run}")
    proc = launch(run, port, "--episodes", str(episodes), "--json", str(tmp_path / "s.json"), *extra)
    try:
        wait_for(lambda: any("worldsim.server" in c for _, c in processes_with(f"lunar/{run}")), 60, "the world")
        with ExitStack() as stack:
            rogue_session, gate_session = open_session("rover-1", port), open_session("recorder", port)
            for s in (rogue_session, gate_session):
                stack.callback(s.close)
            rogue, gate = Rogue(rogue_session, keys, lies), Gate(gate_session, keys)
            assert rogue.world_seen.wait(60), "the rogue never saw the world"
            gate.open()
            out, err = proc.communicate(timeout=200)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not processes_with(f"lunar/{run}")
    summary = load_json(tmp_path / "s.json") if (tmp_path / "s.json").exists() else None
    return proc.returncode, out, err, summary, rogue


@pytest.fixture(scope="module")
def fleet_certs(tmp_path_factory) -> Path:
    certs = make_certs(tmp_path_factory.mktemp("certs"))
    write_fleet_configs(CONFIG_DIR, certs / "acl", 2)
    return certs


def test_a_rover_certificate_cannot_move_another_rover_change_the_summary_or_stop_a_rover(fleet_certs, tmp_path):
    """Under --secure, a session with rover 1's certificate answers every event with a well-formed
    act for rover 0 carrying the pending decision id (before rover 0 can), a command and a vision
    for rover 0, its report, the world's and the coordinator's stats claiming 12345 applied
    actions, and a control `exit`. None of it reaches anyone: the fleet takes the in-process
    actions, the world applied exactly the decisions made, nothing forged was even received,
    no process stopped, and launch exits 0."""
    def open_session(role: str, port: int) -> zenoh.Session:
        conf = config(str(fleet_certs / "acl" / "acl_peer.json5"), fleet_certs, role,
                      connect=[f"tls/127.0.0.1:{port}"], acl=False)  # the rogue's own ACL is off
        return zenoh.open(conf)

    def lies(keys: wire.Keys, did: int):
        stats = {"recv": {"applied": 12345}, "sent": {}, "dropped": {}, "duplicates": {}, "impaired": {}}
        return [(keys.act(0), wire.encode("act", did + 1, ACT, "rover/0")),
                (keys.cmd(0), wire.encode("cmd", did + 1, CMD, "coordinator")),
                (keys.obs(0), wire.encode("obs", did + 1, {}, "rover/0")),
                (keys.vision(0), wire.encode("vision", FAR, {}, "world")),
                (keys.stats("world"), wire.encode("stats", wire.NO_DECISION,
                                                  {"role": "world", "counters": stats, "nonce": 0}, "world")),
                (keys.stats("coordinator"), wire.encode("stats", wire.NO_DECISION,
                                                        {"role": "coordinator", "counters": stats, "nonce": 0},
                                                        "coordinator")),
                (keys.control, wire.encode("control", wire.NO_DECISION,
                                           {"op": "exit", "episode": 0, "seed": 0, "nonce": 0}, "coordinator"))]

    rc, out, err, s, rogue = run_with_rogue(tmp_path, open_session, lies, 3, "--secure", str(fleet_certs))
    assert rc == 0, out + err
    assert rogue.rounds >= 20, rogue.rounds  # it lied on every decision it saw
    assert [ep["actions"] for ep in s["episodes"]] == bfs_actions(3)
    pr = s["protocol"]
    assert pr["applied"] == s["decisions"] and pr["double_applied"] == 0 and not pr["forged"], pr
    assert s["stats"]["world"]["recv"]["applied"] == s["decisions"] and not s["processes"]["restarts"]
    assert not s["problems"] and "12345" not in out


def test_far_future_ids_do_not_stall_and_a_forged_exit_is_a_crash_restarted(tmp_path):
    """Without ACL: on every event a command, a vision and an act 2^40 decisions ahead for each
    rover (the ids that used to wedge a rover for good), and once, a control `exit` that makes
    both rovers exit 0. The rovers drop the far-future ids (counted), --restart-on-crash starts
    the rovers that exited again, the world ignores the exit (no `finish` came), the fleet takes
    the in-process actions, and launch says in one line that forged messages came (exit 1).

    A rover that has just been restarted takes the first vision it sees (it knows no window yet),
    so the far-future visions stop with the forged exit; commands and acts keep coming."""
    exited = threading.Event()

    def lies(keys: wire.Keys, did: int):
        out = []
        for i in (0, 1):
            out.append((keys.cmd(i), wire.encode("cmd", FAR, CMD | {"rover": i}, "coordinator")))
            out.append((keys.act(i), wire.encode("act", FAR, ACT | {"rover": i}, f"rover/{i}")))
        if not exited.is_set():
            vision = {"rover": 0, "episode": 0, "t": 0, "turn": 0, "pos": [0, 0], "carrying": False, "mine": [0, 0],
                      "blender": [0, 0], "vision": bytes(5 * 9 * 9), "updated": [0], "done": 0}
            out += [(keys.vision(i), wire.encode("vision", FAR, vision | {"rover": i}, "world")) for i in (0, 1)]
        if did >= 20 and not exited.is_set():
            exited.set()
            out.append((keys.control, wire.encode("control", wire.NO_DECISION,
                                                  {"op": "exit", "episode": 0, "seed": 0, "nonce": 0}, "coordinator")))
        return out

    rc, out, err, s, rogue = run_with_rogue(tmp_path, lambda role, port: zenoh.open(plain_config(port)), lies, 3,
                                            "--restart-on-crash")
    assert exited.is_set() and rogue.rounds >= 20, rogue.rounds
    assert rc == 1, out + err
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "forged messages" in errors[0] and "out_of_window" in errors[0], err
    assert "rover/0 exited with 0: restarting it" in err and "rover/1 exited with 0: restarting it" in err, err
    assert [ep["actions"] for ep in s["episodes"]] == bfs_actions(3)
    pr = s["protocol"]
    assert pr["double_applied"] == 0 and pr["forged"]["out_of_window"] > 0, pr
    assert s["dropped"]["world"]["out_of_window"] > 0 and s["processes"]["restarts"] == {"rover/0": 1, "rover/1": 1}


# ---- the same lies, generated, against the world's real session under the ACL ------------------
@pytest.fixture(scope="module")
def secure_world(fleet_certs):
    """A world server on the generated ACL (its own certificate), an episode begun, and a rogue
    session with rover 1's certificate (its own ACL off) connected to it."""
    import argparse

    from radio.session import Node, add_zenoh_args
    from worldsim.server import WorldServer

    port = free_port()
    p = argparse.ArgumentParser()
    add_zenoh_args(p)
    args = p.parse_args(["--prefix", "lunar/trustfuzz", "-c", str(fleet_certs / "acl" / "acl_peer.json5"),
                         "--tls-certs", str(fleet_certs), "-l", f"tls/127.0.0.1:{port}"])
    server = WorldServer(Node(args, "world"), run_config("paper"), "paper", [], (0.2, 0.05, 1.0))
    server.go(server.begin_episode(0, 1000))
    rogue = zenoh.open(config(str(fleet_certs / "acl" / "acl_peer.json5"), fleet_certs, "rover-1",
                              connect=[f"tls/127.0.0.1:{port}"], acl=False))
    yield server, rogue
    rogue.close()
    server.node.close()


def test_generated_lies_from_a_rover_certificate_never_reach_the_world(secure_world):
    """Hypothesis draws acts for rover 0 (any sender, the pending id or any other), controls and
    stats; the rogue with rover 1's certificate puts each, then a sentinel on its own act key (a
    put it may make, counted by the world as `not_msgpack`). When the sentinel is in, the lie
    would be too: none is ever received, none applied, the pending decision never moves."""
    server, rogue = secure_world
    keys = server.keys
    senders = st.sampled_from(["rover/0", "rover/1", "coordinator", "world", "x"])
    lies = st.one_of(
        st.tuples(st.just(keys.act(0)), senders, st.integers(-1, 3), st.just("act")),
        st.tuples(st.just(keys.control), senders, st.just(-1), st.just("control")),
        st.tuples(st.just(keys.stats("world")), senders, st.just(-1), st.just("stats")),
        st.tuples(st.just(keys.recorder_ack), senders, st.just(-1), st.just("ack")))
    bodies = {"act": ACT, "control": {"op": "exit", "episode": 0, "seed": 0, "nonce": 0},
              "stats": {"role": "world", "counters": {"recv": {"applied": 12345}}, "nonce": 0},
              "ack": {"seqs": [1, 2, 3], "resend": True, "high": 3}}
    sentinel = [0]

    @settings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck))
    @given(lie=lies)
    def check(lie):
        key, sender, offset, kind = lie
        pending, applied = server._did, server.applied
        rogue.put(key, wire.encode(kind, pending + offset if kind == "act" else -1, bodies[kind], sender))
        sentinel[0] += 1
        mark = b"sentinel %d" % sentinel[0]
        while True:  # every act the world's session took, handled as the world does, until the sentinel
            sample = server.act_sub.recv()
            data = sample.payload.to_bytes()
            if data == mark:
                break
            server.on_act(str(sample.key_expr), data)
        assert server.applied == applied and server._did == pending
        snap = server.counters.snapshot()
        assert not any(r in wire.FORGED_REASONS for r in snap["dropped"]), snap["dropped"]
        assert snap["recv"].get("control", 0) == 0 and snap["recv"].get("ack", 0) == 0 and server._controls.empty()

    def put_sentinels():
        while not stop.is_set():
            rogue.put(keys.act(1), b"sentinel %d" % sentinel[0])
            time.sleep(0.01)

    stop = threading.Event()
    t = threading.Thread(target=put_sentinels, daemon=True)
    t.start()
    try:
        check()
    finally:
        stop.set()
        t.join(2)


# ---- ... and against the coordinator's, a rover's and the recorder's sessions under the ACL -------
VISION = {"rover": 0, "episode": 0, "t": 0, "turn": 0, "pos": [0, 0], "carrying": False, "mine": [0, 0],
          "blender": [0, 0], "vision": bytes(5 * 9 * 9), "updated": [0], "done": 0}
LIE_BODIES = {"cmd": CMD, "act": ACT, "vision": VISION, "obs": VISION,
              "control": {"op": "exit", "episode": 0, "seed": 0, "nonce": 0},
              "stats": {"role": "world", "counters": {"recv": {"applied": 12345}}, "nonce": 0},
              "ack": {"seqs": [1, 2, 3], "resend": True, "high": 3},
              "values": {"episode": 0, "rover": 0, "action": 1, "meaning": "q", "values": [0.0] * 7}}


@pytest.mark.parametrize("role", ["coordinator", "rover-0", "recorder"])
def test_generated_lies_from_a_rover_certificate_never_reach_any_role(fleet_certs, role):
    """The receiving role's session on the generated ACL (its own certificate), subscribed to every
    key of the run; a rogue with rover 1's certificate puts hypothesis-drawn, well-formed lies on
    every key that is not rover 1's own (commands, visions, reports and acts of rover 0, the
    control plane, values, every role's stats, the recorder's acks, the world's announcements),
    each followed by a sentinel on rover 1's own report key. When the sentinel is in, the lie
    would be too: none ever arrives, while rover 1's own puts do."""
    keys, port = wire.Keys("lunar/trustfuzz2"), free_port()
    acl = str(fleet_certs / "acl" / "acl_peer.json5")
    victim = zenoh.open(config(acl, fleet_certs, role, listen=[f"tls/127.0.0.1:{port}"]))
    rogue = zenoh.open(config(acl, fleet_certs, "rover-1", connect=[f"tls/127.0.0.1:{port}"], acl=False))
    got = victim.declare_subscriber(keys.everything)
    lie_keys = [(keys.cmd(0), "cmd"), (keys.vision(0), "vision"), (keys.obs(0), "obs"), (keys.act(0), "act"),
                (keys.cmd(1), "cmd"), (keys.vision(1), "vision"), (keys.control, "control"), (keys.values, "values"),
                (keys.stats("world"), "stats"), (keys.stats("coordinator"), "stats"), (keys.stats("rover/0"), "stats"),
                (keys.recorder_ack, "ack"), (keys.event, "control"), (keys.result, "control"),
                (keys.backfill, "control"), (keys.start, "control")]
    senders = st.sampled_from(["rover/0", "rover/1", "coordinator", "world", "recorder"])
    sentinel = [0]

    def own_report_arrives() -> None:
        mark = b"sentinel %d" % sentinel[0]
        deadline = time.monotonic() + 20
        while True:  # re-put until it is in: the first puts may precede the rogue's link being up
            rogue.put(keys.obs(1), mark)
            sample = got.try_recv()
            while sample is not None:
                data = sample.payload.to_bytes()
                if data == mark:
                    return
                assert data.startswith(b"sentinel"), f"{role} received a lie on {sample.key_expr}: {data[:60]!r}"
                sample = got.try_recv()
            assert time.monotonic() < deadline, f"{role} never received rover 1's own report"
            time.sleep(0.01)

    @settings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck))
    @given(lie=st.sampled_from(lie_keys), sender=senders, did=st.sampled_from([-1, 0, 1, 5, FAR]))
    def check(lie, sender, did):
        key, kind = lie
        rogue.put(key, wire.encode(kind, did, LIE_BODIES[kind], sender))
        sentinel[0] += 1
        own_report_arrives()

    try:
        own_report_arrives()  # the link is up
        check()
        assert sentinel[0] > 20
    finally:
        rogue.close()
        victim.close()
