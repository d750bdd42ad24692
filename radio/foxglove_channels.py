"""The fleet's wire messages as Foxglove's: the one place that turns them into what the Foxglove
app draws, for the recorder (these channels beside the raw ones), the live viewer
(`radio.viewer`) and `replay --foxglove`.

Pure wire: it reads only what `radio.wire` decodes, so the recorder needs nothing of worldsim.
`FoxgloveView` folds the messages of one run, in the order received, into

    /map       foxglove.Grid         the terrain (0 free, 1 small, 2 large obstacle), one per episode
    /scene     foxglove.SceneUpdate  mines, blender, zone; each rover's position, trail and vision window
    /decision  JSON                  the decision: whose turn, the action, the blender guard, policy time
    /values    JSON                  the policy's value per action behind it (Q or logits), where it has them
    /response  JSON                  response time and its parts, per applied decision
    /events    foxglove.Log          episodes, decisions, and link events: repeats (re-sends or copies),
                                     the hop a re-send says was lost, processes gone, counters on finish
    /belief/rover<i>  foxglove.Grid  decentralized mode: the map as rover i knows it (3: unseen), a channel
                                     per rover, made when its first `belief` comes

Frame `map`: x = column, y = row, one unit per cell (a cell's centre is at +0.5).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import foxglove
import foxglove.messages as fm

from . import wire
from .reliability import ECHO_GAP_S

FRAME = "map"
TRAIL = 400  # positions kept per rover trail (a long episode would otherwise grow every scene)
COLORS = [(0.12, 0.47, 0.71), (0.84, 0.15, 0.16), (0.17, 0.63, 0.17), (0.58, 0.40, 0.74), (1.0, 0.5, 0.05),
          (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5)]
HOPS = ("vision", "obs", "cmd", "act")  # one decision's messages for one rover, in the order they travel
SHOWN = frozenset(HOPS) | {"map", "event", "start", "result", "stats", "liveliness", "values", "belief"}  # the kinds drawn
BELIEF = "/belief/rover{i}"


def _json_schema(title: str, props: dict[str, str]) -> foxglove.Schema:
    schema = {"title": title, "type": "object", "properties": {k: {"type": t} for k, t in props.items()}}
    return foxglove.Schema(name=title, encoding="jsonschema", data=json.dumps(schema).encode())


@dataclass(frozen=True)
class Topic:
    name: str
    schema: foxglove.Schema
    message_encoding: str


_RESPONSE_PARTS = ("response_us", "policy_us", "coord_us", "rover_us")
TOPICS: dict[str, Topic] = {t.name: t for t in (
    Topic("/map", fm.Grid.get_schema(), "protobuf"),
    Topic("/scene", fm.SceneUpdate.get_schema(), "protobuf"),
    Topic("/decision", _json_schema("lunarfleet.Decision", {
        "episode": "integer", "decision": "integer", "rover": "integer", "action": "string", "action_id": "integer",
        "guard": "boolean", "policy_us": "integer"}), "json"),
    Topic("/values", _json_schema("lunarfleet.ActionValues", {
        "episode": "integer", "decision": "integer", "rover": "integer", "action": "string", "meaning": "string",
        "best": "string", "margin": "number", "values": "object"}), "json"),
    Topic("/response", _json_schema("lunarfleet.Response", {
        "episode": "integer", "decision": "integer", **{p: "integer" for p in _RESPONSE_PARTS},
        "transport_us": "integer"}), "json"),
    Topic("/events", fm.Log.get_schema(), "protobuf"),
)}


def topic(name: str) -> Topic:
    """The topic of a channel `FoxgloveView.feed` names: a fixed one, or a rover's belief."""
    if name in TOPICS:
        return TOPICS[name]
    if name.startswith(BELIEF.split("{")[0]):
        return Topic(name, fm.Grid.get_schema(), "protobuf")
    raise KeyError(name)


def values_row(b: dict[str, Any], did: int) -> dict[str, Any]:
    """A `values` message as the view shows it: per action by name, the policy's favourite and its
    lead over the runner-up (a small margin: a near tie), and the action commanded (the blender
    guard or a stall breaker may have overruled the favourite)."""
    ranked = sorted(range(wire.N_ACTIONS), key=lambda a: -b["values"][a])
    return {"episode": b["episode"], "decision": did, "rover": b["rover"], "action": wire.ACTION_NAMES[b["action"]],
            "meaning": b["meaning"], "best": wire.ACTION_NAMES[ranked[0]],
            "margin": b["values"][ranked[0]] - b["values"][ranked[1]],
            "values": dict(zip(wire.ACTION_NAMES, b["values"]))}


def _stamp(ns: int) -> fm.Timestamp:
    return fm.Timestamp(ns // 10**9, ns % 10**9)


def _color(rgb: tuple[float, float, float], a: float = 1.0) -> fm.Color:
    return fm.Color(r=rgb[0], g=rgb[1], b=rgb[2], a=a)


def _pose(x: float, y: float, z: float) -> fm.Pose:
    return fm.Pose(position=fm.Vector3(x=x, y=y, z=z), orientation=fm.Quaternion(x=0, y=0, z=0, w=1))


def _cube(cell: list[int], z: float, size: float, rgb: tuple[float, float, float], a: float = 1.0) -> fm.CubePrimitive:
    return fm.CubePrimitive(pose=_pose(cell[1] + 0.5, cell[0] + 0.5, z), size=fm.Vector3(x=size, y=size, z=size),
                            color=_color(rgb, a))


def _square(cell: list[int], radius: int, rgb: tuple[float, float, float], z: float = 0.02) -> fm.LinePrimitive:
    """The outline of the cells within `radius` of `cell` (Chebyshev): a zone or a vision window."""
    r0, c0, r1, c1 = cell[0] - radius, cell[1] - radius, cell[0] + radius + 1, cell[1] + radius + 1
    pts = [fm.Point3(x=c, y=r, z=z) for r, c in ((r0, c0), (r0, c1), (r1, c1), (r1, c0))]
    return fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineLoop, thickness=0.08, points=pts, color=_color(rgb))


class FoxgloveView:
    """One run's Foxglove channels, folded from its wire messages; `feed` says what to log now.

    `scene_hz` caps the scenes per second of log time (None: one per decision, as the recorder
    keeps them): the live viewer draws at a screen's pace, not the fleet's 500 decisions/s, and
    spends its CPU accordingly; an episode's first and last scenes always go out. Bad input is
    skipped (the recorder keeps it on its wire channel). Not thread-safe: the viewer feeds it
    under a lock."""

    def __init__(self, keys: wire.Keys, scene_hz: float | None = None):
        self.keys = keys
        self.scene_gap_ns = int(1e9 / scene_hz) if scene_hz else 0
        self.scene_at = 0  # log time of the last scene
        self.map: dict[str, Any] | None = None
        self.positions: list[list[int]] = []
        self.carrying: list[bool] = []
        self.trails: list[list[list[int]]] = []
        self.windows: dict[int, int] = {}  # rover -> vision radius, from its vision's size
        self.t = 0  # decisions applied in the running episode
        self.seen: dict[tuple[str, int], tuple[int, int]] = {}  # (kind, rover) -> (decision, first log time)
        self.hops: dict[tuple[int, int], set[str]] = {}  # (decision, rover) -> kinds seen
        self.last_scene: bytes | None = None

    # ---- the messages ------------------------------------------------------------------------
    def feed(self, key: str, data: bytes, log_time: int) -> list[tuple[str, bytes]]:
        """(topic, encoded message) for each Foxglove message this wire message makes."""
        kind = self.keys.kind_of(key)
        if kind not in SHOWN:
            return []  # not drawn (control, sync, acks, backfills, unknown keys): not even decoded
        try:
            msg = wire.decode(data, kind)
        except wire.WireError:
            return []
        b, did = msg.body, msg.did
        if kind == "map":
            return self._on_map(b, log_time)
        if kind == "event":
            return self._on_event(b, did, log_time)
        if kind in HOPS:
            return self._on_hop(kind, b, did, log_time)
        if kind == "start":
            return [self._log(log_time, "episode", f"episode {b['episode']} starts: seed {b['seed']}, "
                                                   f"{b['n_rovers']} rovers, map {b['map_hash'][:12]}")]
        if kind == "result":
            m = b["metrics"]
            return [self._log(log_time, "episode", f"episode {b['episode']} ends: " + ", ".join(
                f"{k} {v}" for k, v in m.items()))]
        if kind == "stats":
            return self._on_stats(b, log_time)
        if kind == "values":
            return [("/values", json.dumps(values_row(b, did)).encode())]
        if kind == "belief":
            return self._on_belief(b, log_time)
        if kind == "liveliness" and not b["alive"]:
            role = self.keys.role_of_alive(b["key"]) or b["key"]
            return [self._log(log_time, "link", f"{role} is gone (liveliness lost)", fm.LogLevel.Warning)]
        return []

    def _on_map(self, b: dict[str, Any], log_time: int) -> list[tuple[str, bytes]]:
        self.map, self.t = b, 0
        self.positions = [list(s) for s in b["starts"]]
        self.carrying = [False] * len(self.positions)
        self.trails = [[list(s)] for s in b["starts"]]
        self.seen.clear()
        self.hops.clear()
        return [("/map", self.grid(log_time)), self._scene(log_time)]

    def _on_event(self, e: dict[str, Any], did: int, log_time: int) -> list[tuple[str, bytes]]:
        if self.map is None or e["episode"] != self.map["episode"] or len(e["positions"]) != len(self.positions):
            return []  # the map of this episode never came: nothing to draw on
        self.positions, self.carrying, self.t = e["positions"], e["carrying"], e["t"] + 1
        for trail, p in zip(self.trails, self.positions):
            if trail[-1] != p:
                trail.append(p)
                del trail[:-TRAIL]
        out = [] if (log_time - self.scene_at < self.scene_gap_ns and not e["terminated"] and not e["truncated"]) \
            else [self._scene(log_time)]
        response = {"episode": e["episode"], "decision": did, **{p: e[p] for p in _RESPONSE_PARTS},
                    "transport_us": e["response_us"] - e["coord_us"]}
        line = (f"episode {e['episode']} decision {did}: rover {e['rover']} {wire.ACTION_NAMES[e['action']]} -> "
                f"{wire.EVENT_NAMES[e['event']]}, reward {e['reward']:.2f}, response {e['response_us']} us")
        return out + [("/response", json.dumps(response).encode()), self._log(log_time, "decision", line)]

    def _on_hop(self, kind: str, b: dict[str, Any], did: int, log_time: int) -> list[tuple[str, bytes]]:
        k = b["rover"]
        if kind == "vision":
            self.windows[k] = math.isqrt(len(b["vision"]) // 5) // 2
        hops = self.hops.setdefault((did, k), set())
        hops.add(kind)
        first = self.seen.get((kind, k))
        if first is None or first[0] != did:
            self.seen[(kind, k)] = (did, log_time)
            if kind != "cmd":
                return []
            return [("/decision", json.dumps({
                "episode": self.map["episode"] if self.map else -1, "decision": did, "rover": k,
                "action": wire.ACTION_NAMES[b["action"]], "action_id": b["action"], "guard": b["guard"],
                "policy_us": b["policy_us"]}).encode())]
        after_ms = (log_time - first[1]) / 1e6
        if after_ms < ECHO_GAP_S * 1e3 or b.get("turn", k) != k:
            return []  # a copy (--copies, a duplicating link), or the same re-send to a rover not on turn
        missing = next((h for h in HOPS if h not in hops), None)
        lost = f"; not seen yet: {missing} on {wire.link_name(missing, k)}" if missing else ""
        return [self._log(log_time, "link", f"decision {did}: {kind} of rover {k} again after {after_ms:.0f} ms "
                                            f"(re-sent){lost}", fm.LogLevel.Warning)]

    def _on_belief(self, b: dict[str, Any], log_time: int) -> list[tuple[str, bytes]]:
        m = self.map
        if m is None or b["episode"] != m["episode"] or len(b["grid"]) != m["height"] * m["width"]:
            return []  # not this episode's map: nothing to draw it on
        return [(BELIEF.format(i=b["rover"]), self._grid(log_time, m["width"], "known", b["grid"]))]

    def _on_stats(self, b: dict[str, Any], log_time: int) -> list[tuple[str, bytes]]:
        parts = {part: b["counters"].get(part) for part in ("dropped", "duplicates", "sent", "recv")}
        notable = {f"{part}:{name}": n for part, counts in parts.items() if isinstance(counts, dict)  # any sender's map
                   for name, n in counts.items()
                   if part in ("dropped", "duplicates") or str(name).startswith(("retransmits", "safe_stops"))}
        if not notable:
            return []
        return [self._log(log_time, "link", f"{b['role']} on finish: " + ", ".join(
            f"{k} {v}" for k, v in sorted(notable.items())), fm.LogLevel.Warning)]

    # ---- the Foxglove messages -----------------------------------------------------------------
    def grid(self, log_time: int) -> bytes:
        """The running episode's terrain (also what the viewer re-sends to a client that joins late)."""
        return self._grid(log_time, self.map["width"], "terrain", self.map["grid"])

    @staticmethod
    def _grid(log_time: int, width: int, field: str, data: bytes) -> bytes:
        return fm.Grid(timestamp=_stamp(log_time), frame_id=FRAME, column_count=width,
                       cell_size=fm.Vector2(x=1.0, y=1.0), row_stride=width, cell_stride=1,
                       fields=[fm.PackedElementField(name=field, offset=0, type=fm.PackedElementFieldNumericType.Uint8)],
                       data=data).encode()

    def _scene(self, log_time: int) -> tuple[str, bytes]:
        b, ts, self.scene_at = self.map, _stamp(log_time), log_time
        meta = [fm.KeyValuePair(key="episode", value=str(b["episode"])), fm.KeyValuePair(key="t", value=str(self.t))]
        site = fm.SceneEntity(
            timestamp=ts, frame_id=FRAME, id="site", metadata=meta,
            cubes=[_cube(m, 0.05, 0.8, COLORS[i % len(COLORS)], 0.4) for i, m in enumerate(b["mines"])]
            + [_cube(b["blender"], 0.1, 0.9, (1.0, 0.84, 0.0))],
            lines=[_square(b["blender"], b["zone_radius"], (1.0, 0.84, 0.0))])
        rovers = []
        for i, (p, trail) in enumerate(zip(self.positions, self.trails)):
            rgb = COLORS[i % len(COLORS)]
            lines = [fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, thickness=0.1, color=_color(rgb),
                                      points=[fm.Point3(x=c + 0.5, y=r + 0.5, z=0.25) for r, c in trail])]
            if i in self.windows:
                lines.append(_square(p, self.windows[i], rgb, 0.04))
            rovers.append(fm.SceneEntity(
                timestamp=ts, frame_id=FRAME, id=f"rover/{i}", metadata=meta,
                cubes=[_cube(p, 0.3, 0.75 if self.carrying[i] else 0.6, rgb)], lines=lines,
                texts=[fm.TextPrimitive(pose=_pose(p[1] + 0.5, p[0] + 0.5, 0.9), billboard=True, font_size=14,
                                        scale_invariant=True, color=_color((1, 1, 1)),
                                        text=f"{i}{'*' if self.carrying[i] else ''}")]))
        self.last_scene = fm.SceneUpdate(entities=[site] + rovers).encode()
        return "/scene", self.last_scene

    def _log(self, log_time: int, name: str, text: str, level: fm.LogLevel = fm.LogLevel.Info) -> tuple[str, bytes]:
        return "/events", fm.Log(timestamp=_stamp(log_time), level=level, name=name, message=text).encode()
