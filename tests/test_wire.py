"""The wire schema, key expressions and Zenoh session setup (fast; two tests start a process)."""
from __future__ import annotations

import argparse
import json
import subprocess
import sys

import msgpack
import pytest

from tests.fleet_helpers import ROOT, free_port
from radio import wire
from radio.wire import Keys, Limits, WireError
from radio.session import SessionError, add_zenoh_args, build_config

LIMITS = Limits.of(n_rovers=2, height=20, width=20, vision_radius=4)


def vision_body(**over):
    b = {"rover": 1, "episode": 0, "t": 3, "turn": 1, "pos": [4, 5], "carrying": False, "mine": [7, 7],
         "blender": [10, 10], "vision": bytes(LIMITS.vision_len), "updated": [1], "done": 0, "try": 0, "answers": 0}
    return b | over


def test_a_message_from_before_the_send_numbers_reads_as_a_first_send():
    """An older recording's vision has no `try` nor `answers`: it decodes, as the first send answering the first."""
    old = {k: v for k, v in vision_body().items() if k not in ("try", "answers")}
    assert wire.decode(wire.encode("vision", 1, old, "world"), "vision", LIMITS).body == vision_body()
    again = wire.decode(wire.resent(wire.encode("vision", 1, vision_body(), "world"), **{"try": 3}), "vision", LIMITS)
    assert again.body == vision_body(**{"try": 3})


def test_roundtrip_every_kind_has_a_json_schema():
    data = wire.encode("vision", 42, vision_body(), "world")
    msg = wire.decode(data, "vision", LIMITS)
    assert (msg.kind, msg.did, msg.sender, msg.body) == ("vision", 42, "world", vision_body())
    for kind in wire.KINDS:
        s = wire.json_schema(kind)
        assert s["properties"]["k"] == {"const": kind}
        assert set(s["properties"]["b"]["required"]) == set(wire.SCHEMAS[kind])
        json.dumps(s)


@pytest.mark.parametrize("data, reason", [
    (b"\xc1garbage", "not_msgpack"),
    (msgpack.packb([1, 2, 3]), "bad_envelope"),
    (msgpack.packb({"v": 99, "k": "vision", "d": 0, "t": 0, "s": "x", "b": {}}), "bad_version"),
    (wire.encode("cmd", 0, {"rover": 0, "action": 1, "policy_us": 0, "coord_us": 0, "guard": False}, "c"), "wrong_kind"),
    (wire.encode("vision", 0, vision_body(rover=7), "w"), "unknown_rover"),
    (wire.encode("vision", 0, vision_body(pos=[20, 0]), "w"), "out_of_range"),
    (wire.encode("vision", 0, vision_body(carrying=1), "w"), "bad_type"),
    (wire.encode("vision", 0, vision_body(vision=b"\0"), "w"), "bad_size"),
    (wire.encode("vision", 0, vision_body(extra=1), "w"), "bad_fields"),
    (wire.encode("vision", -5, vision_body(), "w"), "out_of_range"),
])
def test_bad_input_is_refused_with_a_reason(data, reason):
    with pytest.raises(WireError) as e:
        wire.decode(data, "vision", LIMITS)
    assert e.value.reason == reason


def test_publish_time_without_decoding_the_body():
    data = wire.encode("vision", 1, vision_body(), "world")
    assert wire.publish_time(data) == wire.decode_header(data)[2]
    assert wire.publish_time(b"\xc1junk") is None and wire.publish_time(msgpack.packb({"t": "x"})) is None


def test_counters_count_drops_by_reason():
    c = wire.Counters("rover/0")
    for _ in range(7):
        c.drop("k", WireError("stale", "old"))
    assert c.snapshot()["dropped"] == {"stale": 7}


def test_keys():
    k = Keys("lunar/t1")
    assert k.act(3) == "lunar/t1/rover/3/act" and k.rover_of(k.act(3)) == 3
    assert k.rover_of("lunar/t1/rover/x/act") is None and k.rover_of("lunar/other/rover/1/act") is None
    assert k.kind_of(k.vision(0)) == "vision" and k.kind_of(k.stats("rover/2")) == "stats"
    assert k.kind_of("lunar/t1/nope") is None
    with pytest.raises(ValueError, match="invalid"):
        Keys("lunar/*")


def _args(*argv):
    p = argparse.ArgumentParser()
    add_zenoh_args(p)
    return p.parse_args(list(argv))


def test_config_flags_and_shipped_configs(tmp_path):
    conf = build_config(_args("-l", "tcp/127.0.0.1:7999", "--cfg", "transport/link/tx/lease:3000"))

    def get(c, key):
        return json.loads(c.get_json(key))

    assert get(conf, "listen/endpoints") == ["tcp/127.0.0.1:7999"]
    assert get(conf, "scouting/multicast/enabled") is False
    assert get(conf, "transport/link/tx/lease") == 3000
    assert get(conf, "mode") == "peer"
    assert get(build_config(_args("-c", "client", "-e", "tcp/10.0.0.1:7447")), "mode") == "client"
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'peer', listen: ")
    with pytest.raises(SessionError, match="not valid JSON5"):
        build_config(_args("-c", str(bad)))
    with pytest.raises(SessionError, match="KEY:VALUE"):
        build_config(_args("--cfg", "novalue"))
    with pytest.raises(SessionError, match="cannot set Zenoh config"):
        build_config(_args("--cfg", "no/such/key:1"))


def test_bad_config_file_fails_at_start(tmp_path):
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'peer', ")
    r = subprocess.run([sys.executable, "-m", "worldsim.server", "-c", str(bad), "--prefix", "lunar/badcfg"],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "not valid JSON5" in r.stderr


def test_unreachable_endpoint_fails_at_start():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    r = subprocess.run([sys.executable, "-m", "rover_agent.agent", "--rover", "0", "--prefix", "lunar/unreach",
                        "-e", endpoint, "--cfg", "connect/timeout_ms:500"],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "cannot open the Zenoh session" in r.stderr and endpoint in r.stderr


@pytest.mark.parametrize("values, meaning, reason", [
    ([0.5] * 6, "q", "bad_size"),
    ([0.5] * 6 + ["x"], "q", "bad_type"),
    ([0.5] * 6 + [float("nan")], "q", "out_of_range"),
    ([0.5] * 6 + [float("inf")], "q", "out_of_range"),
    ([0.5] * 7, "advantage", "out_of_range"),
])
def test_a_values_message_holds_one_finite_number_per_action(values, meaning, reason):
    good = {"episode": 0, "rover": 1, "action": 2, "meaning": "q", "values": [0.5, -1, 2.5, 0.0, 1e3, -7.25, 3.0]}
    assert wire.decode(wire.encode("values", 4, good, "coordinator"), "values", LIMITS).body == good
    k = Keys("lunar/t1")
    assert k.kind_of(k.values) == "values" and k.link_of(k.values) is None
    with pytest.raises(WireError) as e:
        wire.decode(wire.encode("values", 4, good | {"values": values, "meaning": meaning}, "coordinator"), "values", LIMITS)
    assert e.value.reason == reason


def test_every_key_is_read_from_the_one_route_table():
    """Each route's key, for any rover and role, is recognised as its kind, its rover and its role;
    keys outside the table are nobody's."""
    k = wire.Keys("lunar/t9/deep")
    for name, route in wire.ROUTES.items():
        key = k.key(name, i=3, role="rover/3")
        assert k.kind_of(key) == route.kind, name
        assert k.route_of(key)[0] == name
        assert k.rover_of(key) == (3 if "{i}" in route.path else None)
    assert k.role_of_stats(k.stats("rover/12")) == "rover/12" and k.role_of_alive(k.alive("world")) == "world"
    assert k.link_of(k.obs(4)) == "rover/4->coordinator" and k.link_of(k.control) is None
    for stray in ("lunar/t9/deep/rover/1", "lunar/t9/deep/world/start/x", "lunar/t9/other/world/start", "lunar/t9/deep/stats"):
        assert k.kind_of(stray) is None, stray
