"""The wire: key expressions, message kinds, msgpack encoding and validation (SPEC §6).

This module is the only place that spells a key expression or a message field.
Every message is a msgpack map ``{v, k, d, t, s, b}``: schema version, kind,
decision id (-1 where a message belongs to no decision), sender wall-clock time
in ns (the MCAP publish time; never used to measure latency, which the world
measures on its own clock), sender role, body. Receivers call `decode`, which
raises `WireError` with a short reason code; `Counters` counts and rate-limits
the log so that no input, however bad, stops a process.

Key expressions live under one per-run prefix P (default ``lunar/<run>``) and are declared
once, in `ROUTES`: who sends each, who is sent it, the kind it carries.
"""
from __future__ import annotations

import functools
import logging
import math
import re
import reprlib
import threading
import time
from collections import Counter
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple

import msgpack

SCHEMA_VERSION = 1
MESSAGE_ENCODING = "msgpack"  # MCAP well-known message encoding
ZENOH_ENCODING = "application/msgpack"
NO_DECISION = -1
N_ACTIONS = 7  # worldsim.engine.Action; repeated here so that the rover process needs no numpy
N_EVENTS = 8  # worldsim.engine.Event
# the names of those codes, for what draws or logs a message (radio.foxglove_channels); tests/test_live.py
# holds them equal to worldsim.engine's enums
ACTION_NAMES = ("up", "down", "left", "right", "wait", "collect", "mix")
EVENT_NAMES = ("moved", "moved_small", "blocked", "crash", "waited", "collected", "invalid", "mixed")
DONE_RUNNING, DONE_SUCCESS, DONE_TRUNCATED = 0, 1, 2
CONTROL_OPS = ("sync", "episode", "ready", "finish", "exit")
# a `sync` request's answer re-sends at most this many finished results, from the request's `episode` on: a
# restarted coordinator pages through a long run's results, which would overflow its subscriber's ring at once
SYNC_PAGE = 1024
HELLO_S = 0.5  # a rover with no state from the world yet says `hello` this often
VALUE_MEANINGS = ("q", "logit")  # a `values` message's numbers: expected returns (DQN) or an actor's logits
# drop reasons that only a message that lies can earn (a well-formed envelope naming the wrong sender,
# rover or an id no run can reach): any of them makes `launch` fail, loudly
FORGED_REASONS = frozenset({"rover_mismatch", "not_the_coordinator", "not_the_world", "not_the_recorder",
                            "wrong_sender", "out_of_window", "forged_stats", "wrong_turn"})

log = logging.getLogger("lunarfleet.wire")


class WireError(ValueError):
    """A message that does not fit; `reason` is a short code for counting, `detail` says why."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason, self.detail = reason, detail


class Msg(NamedTuple):
    kind: str
    did: int
    ts: int  # sender wall clock, ns since the epoch
    sender: str
    body: dict[str, Any]


# ---- key expressions ---------------------------------------------------------------------
_PREFIX_RE = re.compile(r"^[A-Za-z0-9_.\-]+(/[A-Za-z0-9_.\-]+)*$")


class Route(NamedTuple):
    """One key expression of a run: its path under the prefix ("{i}" a rover id, "{role}" a role),
    the message kind it carries, who may put on it ("rover": rover i on its own keys, "any": every
    role on its own {role} key) and who is sent it ("rover": rover i alone, "rovers": every rover,
    "all": every role, else the one role named)."""

    path: str
    kind: str
    sender: str
    to: str


# The one table of the run's key expressions: `Keys`, `kind_of`, `link_of`, the ACL (radio.acl), the
# decision loop's links (HOPS, radio.impairment's LINKS) and the world's numbered kinds (WORLD_KINDS) are
# derived from it, so a new key is one line here.
ROUTES: dict[str, Route] = {
    "vision": Route("rover/{i}/vision", "vision", "world", "rover"),  # its local vision and sensed state
    "obs": Route("rover/{i}/obs", "obs", "rover", "coordinator"),  # what rover i reports
    "cmd": Route("rover/{i}/cmd", "cmd", "coordinator", "rover"),  # the action for decision d
    "act": Route("rover/{i}/act", "act", "rover", "world"),  # the action, forwarded
    "hello": Route("rover/{i}/hello", "hello", "rover", "world"),  # a rover up that knows no state yet: send it mine
    "share": Route("rover/{i}/share", "share", "rover", "rovers"),  # decentralized mode: rover i's state, to the fleet
    "plan": Route("rover/{i}/plan", "plan", "rover", "rovers"),  # decentralized mode: the round plan rover i's turn made (joint policies), to the fleet
    "belief": Route("rover/{i}/belief", "belief", "rover", "viewer"),  # decentralized mode: the map as rover i knows it, off the decision path
    "start": Route("world/start", "start", "world", "all"),  # an episode begins (config, seed, first decision id)
    "map": Route("world/map", "map", "world", "all"),  # the full map (read only by policies with needs_full_map)
    "event": Route("world/event", "event", "world", "all"),  # one applied decision and the state after it
    "result": Route("world/result", "result", "world", "all"),  # an episode's metrics, applied actions and response times
    "sync": Route("world/sync", "sync", "world", "coordinator"),  # where the run stands (answer to a (re)started coordinator's `sync`)
    "history": Route("world/history", "history", "world", "all"),  # the running episode so far, for a restarted decision maker's policy memory
    "backfill": Route("world/backfill", "backfill", "world", "recorder"),  # a world message the recorder has not acknowledged, re-sent to it (restarted, or it missed it)
    "recorder_ack": Route("recorder/ack", "ack", "recorder", "world"),  # the world messages written to disk (by sequence number)
    "control": Route("coord/control", "control", "coordinator", "all"),  # sync / episode / ready (policy reset, go) / finish / exit
    "values": Route("coord/values", "values", "coordinator", "viewer"),  # the policy's value per action behind decision d, off the decision path
    "stats": Route("stats/{role}", "stats", "any", "coordinator"),  # every process: its counters, on finish
    "alive": Route("alive/{role}", "liveliness", "any", "all"),  # liveliness tokens (roles: world, coordinator, recorder, rover/<i>)
}
OFF_PATH = "viewer"  # who is sent what is off the decision path (beliefs, values): on no link, never impaired


def _hop(route: Route) -> str | None:
    """The directed link a route on rover i's keys travels, from its sender to its recipient with rover i
    spelled rover/{i} ('world->rover/{i}'); None for a route on no rover's keys or off the decision path."""
    if "{i}" not in route.path or route.to == OFF_PATH:
        return None
    side = lambda role: "rover/{i}" if role == "rover" else role  # noqa: E731
    return f"{side(route.sender)}->{side(route.to)}"


# the directed links of the decision loop by the kind each carries (radio.impairment's names, and its LINKS)
HOPS: dict[str, str] = {r.kind: hop for r in ROUTES.values() if (hop := _hop(r)) is not None}
# the kinds the world alone puts, each numbered by its sequence (the recorder's proof that nothing of the
# world is lost): every world route but the one to the recorder alone, whose backfill re-sends one of these
WORLD_KINDS = frozenset(r.kind for r in ROUTES.values() if r.sender == "world" and r.to != "recorder")


def default_prefix(run: str) -> str:
    return f"lunar/{run}"


def _path_matches(pattern: list[str], parts: list[str]) -> dict[str, str] | None:
    """The placeholders of a route's path that `parts` fills ({i}: one part, {role}: the rest of
    the key, one part or more), or None where it does not fit."""
    found: dict[str, str] = {}
    for n, p in enumerate(pattern):
        if p == "{role}":
            return {**found, "role": "/".join(parts[n:])} if len(parts) > n else None
        if n >= len(parts):
            return None
        if p == "{i}":
            found["i"] = parts[n]
        elif p != parts[n]:
            return None
    return found if len(parts) == len(pattern) else None


@dataclass(frozen=True)
class Keys:
    """Every key expression of one run, built from its prefix and `ROUTES`."""

    prefix: str

    def __post_init__(self) -> None:
        if not _PREFIX_RE.match(self.prefix):
            raise ValueError(f"key prefix {self.prefix!r} is invalid: use chunks of [A-Za-z0-9_.-] separated by '/' "
                             "(no wildcards, no leading or trailing '/')")

    def key(self, name: str, i: int | str = "*", role: str = "**") -> str:
        """Route `name`'s key for rover i / role (the defaults: a wildcard over all of them)."""
        return f"{self.prefix}/" + ROUTES[name].path.format(i=i, role=role)

    def rover(self, i: int | str, leaf: str) -> str:
        return self.key(leaf, i=i)

    def vision(self, i: int) -> str:
        return self.key("vision", i=i)

    def obs(self, i: int) -> str:
        return self.key("obs", i=i)

    def cmd(self, i: int) -> str:
        return self.key("cmd", i=i)

    def act(self, i: int) -> str:
        return self.key("act", i=i)

    def share(self, i: int) -> str:
        return self.key("share", i=i)

    def plan(self, i: int) -> str:
        return self.key("plan", i=i)

    def belief(self, i: int) -> str:
        return self.key("belief", i=i)

    def hello(self, i: int) -> str:
        return self.key("hello", i=i)

    def rover_inbox(self, i: int) -> str:
        """What rover i subscribes to: its own keys (its vision and cmd; it declares with
        allowed_origin=REMOTE, so its own obs and act never come back)."""
        return self.key("vision", i=i).rsplit("/", 1)[0] + "/*"

    all_obs = property(lambda self: self.key("obs"))
    all_act = property(lambda self: self.key("act"))
    all_share = property(lambda self: self.key("share"))
    all_plan = property(lambda self: self.key("plan"))
    all_hello = property(lambda self: self.key("hello"))
    start = property(lambda self: self.key("start"))
    map = property(lambda self: self.key("map"))
    event = property(lambda self: self.key("event"))
    result = property(lambda self: self.key("result"))
    sync = property(lambda self: self.key("sync"))
    history = property(lambda self: self.key("history"))
    backfill = property(lambda self: self.key("backfill"))
    recorder_ack = property(lambda self: self.key("recorder_ack"))
    control = property(lambda self: self.key("control"))
    values = property(lambda self: self.key("values"))
    all_stats = property(lambda self: self.key("stats"))
    all_alive = property(lambda self: self.key("alive"))
    everything = property(lambda self: f"{self.prefix}/**")

    def stats(self, role: str) -> str:
        return self.key("stats", role=role)

    def alive(self, role: str) -> str:
        return self.key("alive", role=role)

    @functools.lru_cache(maxsize=4096)  # per message on the recorder's and the viewer's paths; a run has few keys
    def route_of(self, key: str) -> tuple[str, dict[str, str]] | None:
        """The route a key belongs to and its placeholders (None for keys outside the table)."""
        if not key.startswith(self.prefix + "/"):
            return None
        parts = key[len(self.prefix) + 1:].split("/")
        for name, route in ROUTES.items():
            found = _path_matches(route.path.split("/"), parts)
            if found is not None:
                return name, found
        return None

    def kind_of(self, key: str) -> str | None:
        """The message kind a key carries (None for keys outside the schema)."""
        hit = self.route_of(key)
        return None if hit is None else ROUTES[hit[0]].kind

    def role_of_alive(self, key: str) -> str | None:
        hit = self.route_of(key)
        return hit[1]["role"] if hit and hit[0] == "alive" else None

    def role_of_stats(self, key: str) -> str | None:
        """The role whose key P/stats/<role> is (None elsewhere)."""
        hit = self.route_of(key)
        return hit[1]["role"] if hit and hit[0] == "stats" else None

    def rover_of(self, key: str) -> int | None:
        """The rover id in P/rover/<i>/..., or None if the key has no (decimal) rover id."""
        hit = self.route_of(key)
        part = hit[1].get("i", "") if hit else ""
        return int(part) if part.isdigit() and len(part) < 7 else None

    def link_of(self, key: str) -> str | None:
        """The directed link a key travels ('world->rover/1', 'rover/1->world', ...), None for
        the control plane; the names `radio.impairment` uses."""
        i, kind = self.rover_of(key), self.kind_of(key)
        return None if i is None else link_name(kind, i)


def link_name(kind: str | None, i: int) -> str | None:
    """The directed link rover i's message of `kind` travels (None for a kind that is no hop)."""
    hop = HOPS.get(kind or "")
    return None if hop is None else hop.format(i=i)


def rover_role(i: int) -> str:
    return f"rover/{i}"


# ---- the world's sequence numbers (the recorder's proof that nothing of the world is lost) ----
def seq_attachment(seq: int) -> bytes:
    return seq.to_bytes(8, "little")


def seq_of_attachment(att: Any) -> int:
    """The world sequence number a sample's attachment carries; 0 where it carries none."""
    if att is None:
        return 0
    data = att.to_bytes() if hasattr(att, "to_bytes") else bytes(att)
    return int.from_bytes(data, "little") if len(data) == 8 else 0


# ---- schemas -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Limits:
    """The run's sizes, against which values are range-checked (None: unchecked)."""

    n_rovers: int | None = None
    height: int | None = None
    width: int | None = None
    vision_len: int | None = None
    cells: int | None = None

    @classmethod
    def of(cls, n_rovers: int, height: int, width: int, vision_radius: int) -> "Limits":
        s = 2 * vision_radius + 1
        return cls(n_rovers, height, width, 5 * s * s, height * width)


@dataclass(frozen=True)
class F:
    """One body field: its type, and bounds (ints or a Limits attribute name; hi is exclusive)."""

    type: str  # int | float | bool | str | bytes | map | cell | cells | ints | bools | floats
    lo: int | None = None
    hi: int | str | None = None
    size: int | str | None = None  # length of bytes / list fields
    doc: str = ""
    default: int | None = None  # a field added since the first schema: what a message without it means


_ROVER = F("int", 0, "n_rovers", doc="rover id")
_COUNT = F("int", 0, None)
_US = F("int", 0, None, doc="microseconds")
# the send time (time.time_ns, the envelope's `t`) of the report that completed the decision: with the
# world's own send time of the visions it splits the response into its four hops (one host, one clock)
_NS = F("int", 0, None, doc="ns since the epoch")
_REPORT_US = F("int", 0, None, doc="that report's one-way latency, us")
_CMD_US = F("int", 0, None, doc="the command's one-way latency, us")
# the send numbers of the decision loop's requests (0 the first, k the k-th re-send), each echoed by its
# answer so that a late answer to a re-sent request is still a round-trip sample (radio.reliability)
_TRY = F("int", 0, None, default=0, doc="this message's send number: 0 the first, k the k-th re-send")
_VISION_TRY = F("int", 0, None, default=0, doc="the send number of the vision the report that completed the decision answered")
_STATE_FIELDS = {
    "rover": _ROVER, "episode": _COUNT, "t": F("int", 0, None, doc="decision index in the episode"),
    "turn": F("int", 0, "n_rovers", doc="rover whose turn it is"), "pos": F("cell", doc="(row, col)"),
    "carrying": F("bool"), "mine": F("cell", doc="own mine (row, col)"), "blender": F("cell"),
    "vision": F("bytes", size="vision_len", doc="int8 (5, 2n+1, 2n+1) window, C order"),
    "updated": F("ints", 0, "n_rovers", doc="rovers whose state is (re)sent for this decision"),
    "done": F("int", 0, 3, doc="0 running, 1 success, 2 truncated"),
    "try": _TRY,
    "answers": F("int", 0, None, default=0, doc="the send number of the command whose act the decision before applied"),
}
SCHEMAS: dict[str, dict[str, F]] = {
    "vision": _STATE_FIELDS,
    "obs": _STATE_FIELDS,
    "share": _STATE_FIELDS,  # decentralized mode: the vision a rover was sent, passed on to every other rover
    # decentralized mode, a policy that plans jointly once a round (rainbow-fleet's shield): the plan rover i's
    # turn made, so that the other rovers take it instead of each making it again (policies.base: round plans)
    "plan": {"rover": _ROVER, "episode": _COUNT,
             "cells": F("ints", 0, "cells", size="n_rovers", doc="each rover's next cell (flat, row * width + col)"),
             "from": F("ints", 0, "cells", size="n_rovers", doc="each rover's cell the plan was made from"),
             "q": F("floats", doc="the network's values, n_rovers x 7, row-major")},
    "belief": {"rover": _ROVER, "episode": _COUNT, "fed": F("int", -1, None, doc="the newest decision folded in"),
               "grid": F("bytes", size="cells", doc="uint8 (H, W), C order: 0 free, 1 small, 2 large obstacle, "
                                                    "3 seen by none of the visions this rover was given")},
    "cmd": {"rover": _ROVER, "action": F("int", 0, N_ACTIONS), "policy_us": _US, "coord_us": _US,
            "guard": F("bool", doc="the blender synchroniser replaced the policy's action"),
            "report_ns": _NS, "report_us": _REPORT_US, "try": _TRY, "vision_try": _VISION_TRY},
    "act": {"rover": _ROVER, "action": F("int", 0, N_ACTIONS), "policy_us": _US, "coord_us": _US,
            "rover_us": _US, "guard": F("bool"), "report_ns": _NS, "report_us": _REPORT_US, "cmd_us": _CMD_US,
            "cmd_try": F("int", 0, None, default=0, doc="the send number of the command it forwards"),
            "vision_try": _VISION_TRY},
    # a rover that has no state from the world yet ((re)started) asks for it, every HELLO_S until it comes: the
    # world's liveliness callback alone cannot be relied on (a token restarted before the router saw the old one
    # go is a twin of it, and its subscribers are told nothing)
    "hello": {"rover": _ROVER},
    "event": {"episode": _COUNT, "t": _COUNT, "rover": _ROVER, "action": F("int", 0, N_ACTIONS),
              "event": F("int", 0, N_EVENTS), "entered": F("bool"), "reward": F("float"),
              "positions": F("cells", size="n_rovers"), "carrying": F("bools", size="n_rovers"),
              "arrived": F("bools", size="n_rovers"), "turn": F("int", 0, "n_rovers"), "terminated": F("bool"),
              "truncated": F("bool"), "response_us": _US, "policy_us": _US, "coord_us": _US, "rover_us": _US},
    "start": {"episode": _COUNT, "seed": _COUNT, "did0": _COUNT, "preset": F("str"), "config": F("map"),
              "map_hash": F("str"), "n_rovers": F("int", 1, None)},
    "map": {"episode": _COUNT, "seed": _COUNT, "height": F("int", 1, None), "width": F("int", 1, None),
            "grid": F("bytes", doc="int8 (H, W) terrain, C order"), "starts": F("cells"), "mines": F("cells"),
            "blender": F("cell"), "zone_radius": _COUNT, "hash": F("str")},
    "result": {"episode": _COUNT, "seed": _COUNT, "metrics": F("map"), "response": F("map"),
               "wall_ms": F("float"), "map_hash": F("str"), "actions": F("ints", 0, N_ACTIONS, doc="applied, in order")},
    "sync": {"episode": F("int", 0, None, doc="the episode running, or the next one"), "seed": _COUNT,
             "running": F("bool"), "did0": _COUNT, "pending": F("int", 0, None, doc="the decision awaited"),
             "completed": F("int", 0, None, doc="episodes finished: results 0 .. completed-1, the asked page of them "
                            "(SYNC_PAGE from the request's episode) re-sent first")},
    # what a restarted decision maker (the coordinator, or a rover on board) missed of the running episode: every
    # state the world sent for its decisions up to the pending one, column by column, replayed through its policy
    "history": {"for": F("str", doc="the role it rebuilds: coordinator or rover/<i>"), "episode": _COUNT,
                "did0": _COUNT, "pending": F("int", 0, None, doc="the decision awaited"),
                "actions": F("ints", 0, N_ACTIONS, doc="applied at did0 .. pending-1, in order"),
                "mines": F("cells", size="n_rovers", doc="each rover's own mine"), "blender": F("cell"),
                "decisions": F("ints", 0, None, doc="per state: the decision it was sent for, did0 .. pending"),
                "rovers": F("ints", 0, "n_rovers", doc="per state: whose"), "positions": F("cells"),
                "carrying": F("bools"), "visions": F("bytes", doc="per state: its vision_len bytes, concatenated")},
    "control": {"op": F("str"), "episode": _COUNT, "seed": F("int", 0, None, doc="`episode`: the episode's seed"),
                "nonce": F("int", 0, None, doc="`finish`: the request's nonce, echoed by every answer")},
    "values": {"episode": _COUNT, "rover": _ROVER, "action": F("int", 0, N_ACTIONS, doc="the action commanded"),
               "meaning": F("str", doc="what the values are: 'q' (expected return) or 'logit'"),
               "values": F("floats", size=N_ACTIONS, doc="finite, per action in ACTION_NAMES order")},
    "stats": {"role": F("str"), "counters": F("map"),
              "nonce": F("int", 0, None, doc="the `finish` request's nonce, echoed")},
    "backfill": {"key": F("str"), "seq": F("int", 1, None, doc="the world's sequence number of the message"),
                 "data": F("bytes", doc="the message's wire bytes, as first sent")},
    "ack": {"seqs": F("ints", 1, None, doc="world sequence numbers written to disk since the last ack"),
            "resend": F("bool", doc="a (re)started recorder: re-send everything not acknowledged"),
            "high": F("int", 0, None, doc="the highest world sequence number it holds: a restarted world numbers on "
                                          "from it")},
    "liveliness": {"key": F("str"), "alive": F("bool")},
    # a policy served over Zenoh (`lunarfleet serve-policy`, `--policy zenoh:KEY`): requests on the server's
    # one key, each answered by a `policy_reply`; docs/policies.md and `lunarfleet schemas` give them whole
    "policy_info": {},
    "policy_reset": {"episode": _COUNT, "seed": _COUNT, "config": F("map", doc="the world's WorldConfig fields"),
                     "map": F("map", doc="{} unless the policy needs the full map: then height, width, grid "
                                         "(int8 H*W terrain, C order), starts, mines, blender, zone_radius")},
    "policy_act": {"episode": _COUNT, "t": F("int", 0, None, doc="decision index in the episode"),
                   "obs": F("bytes", doc="the Eq. 12 vector as float32 little-endian (its layout: docs/policies.md)"),
                   "rover": F("int", 0, None, doc="the acting rover, whose action is asked"),
                   "positions": F("cells", doc="every rover's (row, col)"), "carrying": F("bools"),
                   "mines": F("cells", doc="rover i's own mine"), "blender": F("cell"), "zone_radius": _COUNT,
                   "vision": F("bytes", doc="the acting rover's int8 (5, 2n+1, 2n+1) window, C order")},
    "policy_reply": {"action": F("int", -1, N_ACTIONS, doc="the action (0..6) to a policy_act; -1 to the others"),
                     "name": F("str", doc="the policy's name"), "needs_full_map": F("bool"),
                     "values": F("floats", doc="one number per action, or empty"),
                     "error": F("str", doc="empty, or why the policy could not answer")},
}
POLICY_REQUESTS = ("policy_info", "policy_reset", "policy_act")
KINDS = tuple(SCHEMAS)


_BRIEF = reprlib.Repr()
_BRIEF.maxlevel, _BRIEF.maxstring, _BRIEF.maxother = 3, 40, 40


def brief(x: Any) -> str:
    """A received value in an error's text, cut short at any depth: repr() of a hostile message's
    thousand-deep nesting would raise RecursionError instead of the WireError it deserves."""
    return _BRIEF.repr(x)[:80]


def _bound(b: int | str | None, limits: Limits) -> int | None:
    return getattr(limits, b) if isinstance(b, str) else b


Check = Callable[[Any], None]
_PY_TYPES = {"bool": bool, "str": str, "bytes": bytes, "map": dict}


def _int_check(name: str, lo: int | None, hi: int | None, reason: str = "out_of_range") -> Check:
    def check(x: Any) -> None:
        if type(x) is not int:  # msgpack decodes integers to exactly int; bool is refused
            raise WireError("bad_type", f"{name} must be int, got {type(x).__name__}")
        if (lo is not None and x < lo) or (hi is not None and x >= hi):
            raise WireError(reason, f"{name}={x} not in [{lo}, {hi})")
    return check


def _cell_check(name: str, limits: Limits) -> Check:
    h, w = limits.height, limits.width

    def check(x: Any) -> None:
        if type(x) is not list or len(x) != 2 or type(x[0]) is not int or type(x[1]) is not int:
            raise WireError("bad_type", f"{name} must be [row, col] integers, got {brief(x)}")
        if x[0] < 0 or x[1] < 0 or (h is not None and x[0] >= h) or (w is not None and x[1] >= w):
            raise WireError("out_of_range", f"{name}={x} is off the {h}x{w} grid")
    return check


def _compile_field(name: str, f: F, limits: Limits) -> Check:
    """One field's check, with its bounds resolved against the run's limits."""
    t, size = f.type, _bound(f.size, limits)
    if t == "int":
        inner = _int_check(name, f.lo, _bound(f.hi, limits), "unknown_rover" if f is _ROVER else "out_of_range")
    elif t == "float":
        def inner(x: Any) -> None:
            if type(x) is not float and type(x) is not int:
                raise WireError("bad_type", f"{name} must be float, got {type(x).__name__}")
    elif t in _PY_TYPES:
        py = _PY_TYPES[t]

        def inner(x: Any) -> None:
            if type(x) is not py:
                raise WireError("bad_type", f"{name} must be {t}, got {type(x).__name__}")
    elif t == "cell":
        inner = _cell_check(name, limits)
    elif t == "floats":
        def inner(x: Any) -> None:
            if type(x) is not list or any(type(e) is not float and type(e) is not int for e in x):
                raise WireError("bad_type", f"{name} must be a list of numbers, got {brief(x)}")
            if not all(math.isfinite(e) for e in x):
                raise WireError("out_of_range", f"{name} holds a NaN or an infinity")
    else:  # cells, ints, bools: lists
        elem = (_cell_check(f"{name}[]", limits) if t == "cells" else
                _int_check(f"{name}[]", f.lo, _bound(f.hi, limits), "unknown_rover" if f.hi == "n_rovers" else "out_of_range")
                if t == "ints" else None)

        def inner(x: Any) -> None:
            if type(x) is not list:
                raise WireError("bad_type", f"{name} must be a list, got {type(x).__name__}")
            if elem is None:
                if any(type(e) is not bool for e in x):
                    raise WireError("bad_type", f"{name} must hold bools")
            else:
                for e in x:
                    elem(e)
    if size is None:
        return inner

    def sized(x: Any) -> None:
        inner(x)
        if len(x) != size:
            raise WireError("bad_size", f"{name} has length {len(x)}, expected {size}")
    return sized


@functools.lru_cache(maxsize=256)
def _validator(kind: str, limits: Limits) -> Check:
    """The compiled check of one kind's body (compiled once per run: 3-4x faster than interpreting)."""
    checks = [(name, _compile_field(name, f, limits)) for name, f in SCHEMAS[kind].items()]
    defaults = [(name, f.default) for name, f in SCHEMAS[kind].items() if f.default is not None]
    n = len(checks)

    def check(body: Any) -> None:
        if type(body) is not dict:
            raise WireError("bad_type", f"body must be a map, got {type(body).__name__}")
        if len(body) != n:  # a message from before a field was added (an older recording) reads as its default
            for name, default in defaults:
                body.setdefault(name, default)
        if len(body) != n or not all(name in body for name, _ in checks):
            extra = sorted(set(map(str, body)) - set(SCHEMAS[kind]))
            missing = sorted(set(SCHEMAS[kind]) - set(body))
            raise WireError("bad_fields", f"{kind}: missing {missing}, unexpected {extra}")
        for name, fn in checks:
            fn(body[name])
        if kind == "map" and len(body["grid"]) != body["height"] * body["width"]:
            raise WireError("bad_size", f"grid has {len(body['grid'])} cells, expected height*width")
        if kind == "control" and body["op"] not in CONTROL_OPS:
            raise WireError("out_of_range", f"op={body['op']!r:.30} not in {CONTROL_OPS}")
        if kind == "values" and body["meaning"] not in VALUE_MEANINGS:
            raise WireError("out_of_range", f"meaning={body['meaning']!r:.30} not in {VALUE_MEANINGS}")
        if kind == "history":
            _check_history(body, limits)
    return check


def _check_history(b: dict[str, Any], limits: Limits) -> None:
    """A history's columns agree: one entry per state in each, the decisions in order within did0 .. pending,
    one action per decision before the pending one."""
    n, decisions = len(b["rovers"]), b["decisions"]
    if not len(decisions) == len(b["positions"]) == len(b["carrying"]) == n:
        raise WireError("bad_size", "history: decisions, rovers, positions and carrying differ in length")
    if limits.vision_len is not None and len(b["visions"]) != n * limits.vision_len:
        raise WireError("bad_size", f"history: {len(b['visions'])} vision bytes for {n} states")
    if len(b["actions"]) != b["pending"] - b["did0"]:
        raise WireError("bad_size", f"history: {len(b['actions'])} actions for decisions {b['did0']} .. {b['pending']}")
    if any(d < b["did0"] or d > b["pending"] for d in decisions) or decisions != sorted(decisions):
        raise WireError("out_of_range", "history: decisions out of order or outside did0 .. pending")


def validate(kind: str, body: Any, limits: Limits = Limits()) -> None:
    """Raise WireError unless body fits the schema of kind (extra fields are refused too; a missing
    field that has a default is filled in with it)."""
    _validator(kind, limits)(body)


# ---- encoding ------------------------------------------------------------------------------
def encode(kind: str, did: int, body: dict[str, Any], sender: str) -> bytes:
    """The wire bytes of one message (not validated: senders build bodies from typed state)."""
    return msgpack.packb({"v": SCHEMA_VERSION, "k": kind, "d": did, "t": time.time_ns(), "s": sender, "b": body},
                         use_bin_type=True)


def resent(data: bytes, **fields: int) -> bytes:
    """A message's wire bytes sent again with these body fields changed (its send number, the send
    it answers) and its send time now (a re-send is rare: decoding it again costs the decision path
    nothing)."""
    m = msgpack.unpackb(data, raw=False)
    m["b"].update(fields)
    m["t"] = time.time_ns()
    return msgpack.packb(m, use_bin_type=True)


def decode_header(data: bytes) -> tuple[str, int, int, str, Any]:
    """(kind, did, ts, sender, body) of any well-formed envelope; WireError otherwise."""
    try:
        m = msgpack.unpackb(data, raw=False)
    except Exception as e:  # noqa: BLE001 - msgpack raises several types for garbage
        raise WireError("not_msgpack", f"{type(e).__name__}: {e}"[:120]) from None
    if not isinstance(m, dict) or set(m) != {"v", "k", "d", "t", "s", "b"}:
        raise WireError("bad_envelope", f"expected a map with keys v,k,d,t,s,b, got {brief(m)}")
    if m["v"] != SCHEMA_VERSION:
        raise WireError("bad_version", f"schema version {m['v']!r:.20}, expected {SCHEMA_VERSION}")
    if not (type(m["k"]) is str and type(m["d"]) is int and type(m["t"]) is int and type(m["s"]) is str):
        raise WireError("bad_envelope", "k must be str, d and t int, s str")
    if m["d"] < NO_DECISION:
        raise WireError("out_of_range", f"decision id {m['d']} < {NO_DECISION}")
    return m["k"], m["d"], m["t"], m["s"], m["b"]


def publish_time(data: bytes) -> int | None:
    """The sender timestamp of an envelope without decoding its body (the recorder's per-message
    cost); None if the bytes are not an envelope with an integer `t`."""
    try:
        u = msgpack.Unpacker(raw=False)
        u.feed(data)
        for _ in range(u.read_map_header()):
            if u.unpack() == "t":
                t = u.unpack()
                return t if type(t) is int else None
            u.skip()
    except Exception:  # noqa: BLE001 - garbage: no timestamp
        pass
    return None


def decode(data: bytes, expect: str, limits: Limits = Limits()) -> Msg:
    """Decode and validate a message of kind `expect`; WireError(reason) if it does not fit."""
    kind, did, ts, sender, body = decode_header(data)
    if kind != expect:
        raise WireError("wrong_kind", f"got kind {kind!r:.30} where {expect!r} belongs")
    validate(kind, body, limits)
    return Msg(kind, did, ts, sender, body)


def receive_from(key: str, data: bytes, kind: str, sender: str, counters: "Counters",
                 limits: Limits = Limits()) -> Msg | str:
    """A message of `kind` that only the role `sender` may send (the world's announcements, the
    coordinator's control, the recorder's acks): decoded, its sender checked (`not_the_<sender>`,
    a lie), counted as received; else the reason it was dropped, counted and logged."""
    try:
        msg = decode(data, kind, limits)
    except WireError as e:
        counters.drop(key, e)
        return e.reason
    if msg.sender != sender:
        reason = f"not_the_{sender}"
        counters.drop(key, reason, f"{kind} from {msg.sender!r:.30}")
        return reason
    counters.recv[kind] += 1
    return msg


def finish_answer(request: Msg, role: str, counters: dict[str, Any]) -> bytes:
    """The wire bytes of `role`'s answer to the coordinator's `finish` request: its counters, naming
    itself and echoing the request's nonce, which is all the coordinator takes (`Coordinator.on_stats`).
    Every process answers through this, so the answers cannot drift apart."""
    return encode("stats", NO_DECISION, {"role": role, "counters": counters, "nonce": request.body["nonce"]}, role)


def receive_from_rover(key: str, data: bytes, kind: str, keys: Keys, limits: Limits, counters: "Counters") -> Msg | str:
    """The checks every receiver of a rover's message (act, obs, share) makes first: the key names a
    rover of the run, the bytes decode as `kind`, the body and the sender name that same rover. A
    failure is counted and its reason returned; otherwise the message, counted as received."""
    i = keys.rover_of(key)
    if i is None or (limits.n_rovers is not None and i >= limits.n_rovers):
        counters.drop(key, "unknown_rover", "no such rover in this run")
        return "unknown_rover"
    try:
        msg = decode(data, kind, limits)
    except WireError as e:
        counters.drop(key, e)
        return e.reason
    counters.recv[kind] += 1
    if msg.body["rover"] != i:
        counters.drop(key, "rover_mismatch", f"body says rover {msg.body['rover']}, key rover {i}")
        return "rover_mismatch"
    if msg.sender != rover_role(i):
        counters.drop(key, "wrong_sender", f"{kind} of rover {i} sent by {msg.sender!r:.30}")
        return "wrong_sender"
    return msg


def json_schema(kind: str) -> dict[str, Any]:
    """JSON Schema of a kind's decoded envelope, for the MCAP schema records."""
    json_types = {"int": {"type": "integer"}, "float": {"type": "number"}, "bool": {"type": "boolean"},
                  "str": {"type": "string"}, "map": {"type": "object"},
                  "bytes": {"type": "string", "contentEncoding": "base64", "description": "msgpack bin"},
                  "cell": {"type": "array", "items": {"type": "integer"}, "minItems": 2, "maxItems": 2}}
    json_types["cells"] = {"type": "array", "items": json_types["cell"]}
    json_types["ints"] = {"type": "array", "items": {"type": "integer"}}
    json_types["bools"] = {"type": "array", "items": {"type": "boolean"}}
    json_types["floats"] = {"type": "array", "items": {"type": "number"}}
    props = {}
    for name, f in SCHEMAS[kind].items():
        p = dict(json_types[f.type])
        if f.type == "int" and f.lo is not None:
            p["minimum"] = f.lo
        if f.type == "int" and isinstance(f.hi, int):
            p["exclusiveMaximum"] = f.hi
        if f.doc:
            p["description"] = f.doc
        props[name] = p
    body = {"type": "object", "properties": props, "required": list(props), "additionalProperties": False}
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": f"lunarfleet.{kind}",
            "type": "object", "required": ["v", "k", "d", "t", "s", "b"],
            "properties": {"v": {"const": SCHEMA_VERSION}, "k": {"const": kind},
                           "d": {"type": "integer", "minimum": NO_DECISION, "description": "decision id"},
                           "t": {"type": "integer", "description": "sender wall clock, ns since the epoch"},
                           "s": {"type": "string", "description": "sender role"}, "b": body}}


# ---- counting ------------------------------------------------------------------------------
class Counters:
    """What a process received, sent, dropped (by reason) and handled as duplicates.

    Logging is rate-limited per reason (the first few, then every 1000th), so garbage
    floods cost counts, not log lines.
    """

    LOG_FIRST = 5

    def __init__(self, role: str):
        self.role = role
        self.recv: Counter[str] = Counter()
        self.sent: Counter[str] = Counter()
        self.dropped: Counter[str] = Counter()
        self.duplicates: Counter[str] = Counter()
        self.impaired: Counter[str] = Counter()  # '<link kind>:<ok|lost|duplicated|reordered|outage>' of what was sent
        self._lock = threading.Lock()
        self._log = logging.getLogger(f"lunarfleet.{role.replace('/', '')}")

    def drop(self, key: str, err: WireError | str, detail: str = "") -> None:
        reason = err.reason if isinstance(err, WireError) else err
        detail = err.detail if isinstance(err, WireError) else detail
        with self._lock:
            self.dropped[reason] += 1
            n = self.dropped[reason]
        if n <= self.LOG_FIRST or n % 1000 == 0:
            self._log.warning("dropped message on %s: %s %s (%d so far)", key, reason, detail, n)

    def snapshot(self) -> dict[str, dict[str, int]]:
        with self._lock:
            return {"recv": dict(self.recv), "sent": dict(self.sent), "dropped": dict(self.dropped),
                    "duplicates": dict(self.duplicates), "impaired": dict(self.impaired)}
