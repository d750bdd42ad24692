"""A property-based fuzzer over every wire kind, its messages generated from the one schema table
(radio.wire.SCHEMAS), so a kind or field added there is fuzzed too: valid messages, then mutated
fields, wrong types, huge integers, deep nesting, truncated msgpack, flipped bytes, a broken
envelope. Every decode either returns the message (of the kind asked, its body valid) or raises
`wire.WireError` with a reason; nothing else, ever.

The live half (`test_a_fuzzed_wire_into_a_live_fleet`, slow) sends such messages, and replays of
the fleet's own earlier messages, onto the keys of a real fleet over Zenoh while it plays: no
process crashes, every message the decoder refuses is counted as dropped by the role that hears it,
and the episodes are action for action the undisturbed ones.
"""
from __future__ import annotations

import json
import threading
import time
from collections import Counter, defaultdict

import msgpack
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from experiments.evaluate import run_episode
from policies.registry import load_policy
from radio import wire
from tests.fleet_helpers import free_port, load_json, run_cli
from worldsim.run import limits_of, run_config

CFG = run_config("paper")
LIMITS = limits_of(CFG)
U64, I64 = 2**64 - 1, -(2**63)
HUGE = st.sampled_from([U64, I64, 2**63, 2**32, -(2**31) - 1, 10**18])


def bound(b: int | str | None) -> int | None:
    return getattr(LIMITS, b) if isinstance(b, str) else b


def ints_in(lo: int | None, hi: int | str | None) -> st.SearchStrategy[int]:
    top = bound(hi)
    return st.integers(lo if lo is not None else I64, (top - 1) if top is not None else 2**62)


def valid_field(f: wire.F) -> st.SearchStrategy:
    """A value the schema's field accepts (the kind's cross-field rules aside)."""
    size = bound(f.size)
    sized = {"min_size": size, "max_size": size} if size is not None else {"max_size": 4}
    cell = st.tuples(st.integers(0, LIMITS.height - 1), st.integers(0, LIMITS.width - 1)).map(list)
    return {"int": ints_in(f.lo, f.hi), "float": st.floats(allow_nan=False), "bool": st.booleans(),
            "str": st.sampled_from(wire.CONTROL_OPS + wire.VALUE_MEANINGS + ("world", "rover/0", "")),
            "bytes": st.binary(**sized), "map": st.just({}), "cell": cell, "cells": st.lists(cell, **sized),
            "ints": st.lists(ints_in(f.lo, f.hi), **sized), "bools": st.lists(st.booleans(), **sized),
            "floats": st.lists(st.floats(allow_nan=False, allow_infinity=False), **sized)}[f.type]


def deep(depth: int, leaf: object = 0) -> object:
    for _ in range(depth):
        leaf = [leaf]
    return leaf


# anything msgpack can carry, wrong types and huge integers among it
junk = st.recursive(st.one_of(st.none(), st.booleans(), st.integers(I64, U64), HUGE, st.floats(), st.text(max_size=8),
                              st.binary(max_size=16)),
                    lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=6), inner,
                                                                                         max_size=4)), max_leaves=10)
nested = st.integers(1, 1020).map(deep)  # up to msgpack's own nesting limit, past Python's recursion limit


@st.composite
def body_of(draw, kind: str) -> dict:
    """A valid body of `kind`, then 0-3 mutations: a field replaced (junk, a huge int, deep nesting), removed or added."""
    body = {name: draw(valid_field(f)) for name, f in wire.SCHEMAS[kind].items()}
    for _ in range(draw(st.integers(0, 3))):
        op = draw(st.sampled_from(["replace", "huge", "nest", "remove", "add"]))
        name = draw(st.sampled_from(sorted(body))) if body else "x"
        if op in ("replace", "huge", "nest"):
            body[name] = draw({"replace": junk, "huge": HUGE, "nest": nested}[op])
        elif op == "remove":
            body.pop(name, None)
        else:
            body[draw(st.text(min_size=1, max_size=6))] = draw(junk)
    return body


@st.composite
def message_of(draw, kind: str) -> bytes:
    """Wire bytes of `kind`: a mutated body in an envelope that may lie too, then maybe cut or byte-flipped."""
    env = {"v": wire.SCHEMA_VERSION, "k": kind, "d": draw(st.integers(-1, 10**6)), "t": time.time_ns(),
           "s": draw(st.sampled_from(["world", "coordinator", "rover/0", "rover/1", "recorder", "x"])),
           "b": draw(body_of(kind))}
    if draw(st.integers(0, 4)) == 0:  # the envelope itself broken
        env[draw(st.sampled_from(sorted(env)))] = draw(st.one_of(junk, nested, HUGE, st.sampled_from(wire.KINDS)))
    raw = msgpack.packb(env, use_bin_type=True)
    cut = draw(st.sampled_from(["whole", "whole", "truncated", "flipped"]))
    if cut == "truncated":
        raw = raw[:draw(st.integers(0, max(len(raw) - 1, 0)))]
    elif cut == "flipped" and raw:
        at = draw(st.integers(0, len(raw) - 1))
        raw = raw[:at] + bytes([raw[at] ^ draw(st.integers(1, 255))]) + raw[at + 1:]
    return raw


def decoded_or_refused(raw: bytes, kind: str) -> str:
    """'ok' or the WireError's reason; any other exception fails the test that calls it."""
    try:
        msg = wire.decode(raw, kind, LIMITS)
    except wire.WireError as e:
        assert e.reason and isinstance(e.reason, str)
        return e.reason
    assert msg.kind == kind
    wire.validate(kind, msg.body, LIMITS)
    return "ok"


CASES = 25  # per kind: some 550 in all (wire.KINDS has 22), a few seconds


@pytest.mark.parametrize("kind", wire.KINDS)
def test_every_decode_returns_a_valid_message_or_raises_the_wire_error(kind):
    seen: set[str] = set()

    @settings(max_examples=CASES, deadline=None, suppress_health_check=list(HealthCheck), database=None)
    @given(raw=message_of(kind))
    def fuzz(raw):
        seen.add(decoded_or_refused(raw, kind))
    fuzz()
    assert seen - {"ok"}, f"no {kind} message was refused: the fuzzer mutates nothing"


@pytest.mark.parametrize("depth", [900, 1000, 1020])
def test_deep_nesting_anywhere_is_refused_or_taken_never_a_crash(depth):
    """Past Python's recursion limit: a message whose error text repr()s the nesting must still say WireError."""
    for kind in ("cmd", "stats", "vision"):
        body = {name: deep(depth) for name in wire.SCHEMAS[kind]}
        for env in (deep(depth), {"v": 1, "k": kind, "d": 0, "t": 0, "s": "x", "b": body}):
            assert decoded_or_refused(msgpack.packb(env), kind) != "ok"


# ---- the live half: a real fleet over Zenoh ---------------------------------------------
# which role hears which key (without --record, the world's announcements go to the coordinator and rovers)
def heard_by(keys: wire.Keys) -> dict[str, tuple[str, str]]:
    """key -> (the kind its receiver expects, the one role that receives it and counts what it drops)."""
    out: dict[str, tuple[str, str]] = {}
    for i in range(CFG.n_rovers):
        out[keys.act(i)] = ("act", "world")
        out[keys.obs(i)] = ("obs", "coordinator")
        out[keys.cmd(i)] = ("cmd", wire.rover_role(i))
    return out


def refused_pool(kind: str, n: int) -> list[tuple[bytes, str]]:
    """n fuzzed messages of `kind` its decoder refuses, with the reason it gives (drawn before the fleet starts)."""
    out: list[tuple[bytes, str]] = []
    while len(out) < n:
        raw = message_of(kind).example()  # hypothesis's interactive draw: a stream of cases, not a search
        reason = decoded_or_refused(raw, kind)
        if reason != "ok":
            out.append((raw, reason))
    return out


def fuzz_fleet(prefix: str, port: int, stop: threading.Event, sent: Counter, refused: dict[str, Counter],
               pools: dict[str, list[tuple[bytes, str]]]) -> None:
    """From the fleet's first applied decision until its third episode's result (every receiver is
    listening, and counts before it is asked for its counters), put fuzzed messages on the fleet's
    keys and replay messages the fleet sent earlier; `refused`: per receiving role, the reasons its
    decoder must give."""
    keys = wire.Keys(prefix)
    routes = heard_by(keys)
    conf = zenoh.Config()
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    seen: list[tuple[str, bytes]] = []
    window = {"event": threading.Event(), "results": 0}

    def heard(smp: zenoh.Sample) -> None:
        key = str(smp.key_expr)
        if key == keys.event:
            window["event"].set()
        window["results"] += key == keys.result
        if len(seen) < 500 and key in routes:
            seen.append((key, smp.payload.to_bytes()))
    with zenoh.open(conf) as s:
        sub = s.declare_subscriber(keys.everything, heard)
        pubs = {k: s.declare_publisher(k) for k in routes}
        while not window["event"].wait(0.05):
            if stop.is_set():
                return
        k = 0
        while window["results"] < 3 and not stop.is_set():
            for key, (kind, role) in routes.items():
                raw, reason = pools[kind][k % len(pools[kind])]
                refused[role][reason] += 1
                sent["refused"] += 1
                pubs[key].put(raw)
            k += 1
            for key, raw in list(seen[-10:]):  # replays of old messages: stale or duplicate, never applied
                s.put(key, raw)
                sent["replays"] += 1
            time.sleep(0.01)
        sub.undeclare()


@pytest.mark.slow
def test_a_fuzzed_wire_into_a_live_fleet(tmp_path):
    """A short fleet with a fuzzing peer beside it: no crash, every refused message counted by its
    receiver under the decoder's reason, the episodes those of the in-process reference."""
    port, prefix, episodes = free_port(), "lunar/fuzzlive", 5
    stop, sent, refused = threading.Event(), Counter(), defaultdict(Counter)
    pools = {kind: refused_pool(kind, 150) for kind in ("act", "obs", "cmd")}
    fuzzer = threading.Thread(target=fuzz_fleet, args=(prefix, port, stop, sent, refused, pools), daemon=True)
    fuzzer.start()
    r = run_cli("launch", "--preset", "paper", "--policy", "bfs", "--episodes", str(episodes), "--port", str(port),
                "--run", prefix.split("/", 1)[1], "--json", str(tmp_path / "s.json"), timeout=600)
    stop.set()
    fuzzer.join(30)
    s = load_json(tmp_path / "s.json")
    assert s["processes"]["exit_codes"] == {} and s["processes"]["restarts"] == {}, r.stderr[-2000:]
    ref = [run_episode(load_policy("bfs"), CFG, 1000 + k, blender_sync=True)["actions"] for k in range(episodes)]
    assert [ep["actions"] for ep in s["episodes"]] == ref
    assert s["protocol"]["double_applied"] == 0
    for role, reasons in refused.items():
        dropped = s["stats"][role]["dropped"]
        assert all(dropped.get(why, 0) >= n for why, n in reasons.items()), (role, dict(reasons), dropped)
    assert sent["refused"] > 100, sent
    print(f"live fuzz: {dict(sent)} refused, by role: {({k: sum(v.values()) for k, v in refused.items()})}")


