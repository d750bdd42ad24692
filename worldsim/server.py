"""The world server: the one true state of the fleet's world (SPEC §6).

It waits for the coordinator's `episode` control, generates the map of (preset, seed),
publishes each rover's vision for the decision to come, and blocks on the rovers'
`act` messages. Each decision id is applied exactly once (duplicates, stale and
future ids are counted and dropped), then the next visions go out first (the hot
path), then the event with the state after the decision. The visions of the pending
decision are re-sent on an adaptive timeout (`radio.reliability`), so a lost
message costs time, not the episode.

It is also what a restarted process resynchronises from: a rover whose liveliness
comes back gets its vision of the pending decision again, and a (re)started
coordinator's `sync` is answered with the results of the finished episodes, the
running episode's start and map, and every rover's vision of the pending decision.

It can be restarted itself (`--journal FILE`): its state is a function of the config, the seeds and
the decisions applied, so it journals (`radio.journal`) each episode's `start`, the coordinator's
`ready`, every decision's `event` — before anything that shows the decision applied goes out — and
each `result`. A restarted world replays the journal into the running episode, numbers its messages
on from the highest sequence number the journal or the recorder holds (re-sending the recorder, as
backfill, the journaled messages it lacks), and sends the rovers their visions of the pending
decision: the fleet carries on from it, the decision ids resumed, none applied twice.

In decentralized mode (`--fleet-mode decentralized`) the rovers decide on board: the rover whose
turn it is is sent its vision of every decision too (it is how it learns that its turn has come;
`updated` still names only the rovers whose state changed, whose shares the others wait for),
and a rover that comes back is sent the running episode's start again (its policy resets on it).

Response time is measured here, on one clock: from publishing the state a decision
is based on to applying that decision's action. The act carries the parts measured
elsewhere (policy compute and the coordinator's and rover's residence times).

    python -m worldsim.server --preset paper -l tcp/127.0.0.1:7447
"""
from __future__ import annotations

import argparse
import logging
import queue
import sys
import threading
import time
from collections import OrderedDict
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from radio import timeline, wire
from radio.cli_types import positive_int
from radio.journal import Journal, Record, Spool, open_journal
from radio.lifecycle import add_subcommand, main_of, run_process
from radio.reliability import Resender
from radio.retention import Retention
from radio.run_flags import DECENTRALIZED, add_run_args, rto_of
from radio.session import DEFAULT_ENDPOINT, Node, add_zenoh_args, receive
from radio.wire import DONE_RUNNING, DONE_SUCCESS, DONE_TRUNCATED, rover_role

from .config import PRESETS, ConfigError, WorldConfig
from .engine import World, replay
from .run import RESPONSE_PARTS, limits_of, run_config, summarize_us

ROLE = "world"
log = logging.getLogger("lunarfleet.world")


def changed_rovers(world: World, i: int, old: tuple[int, int]) -> list[int]:
    """Rovers whose reported state changes with rover i's decision from cell `old`: i itself,
    and those whose vision window saw i leave or arrive."""
    new = tuple(world.positions[i].tolist())
    if new == old:
        return [i]
    n = world.cfg.vision_radius
    return [j for j, (r, c) in enumerate(world.positions.tolist())
            if j == i or max(abs(r - old[0]), abs(c - old[1])) <= n or max(abs(r - new[0]), abs(c - new[1])) <= n]


def history_body(cfg: WorldConfig, role: str, episode: int, seed: int, did0: int, actions: list[int]) -> dict[str, Any]:
    """The `history` of an episode whose decisions from did0 applied `actions`, for `role`'s policy
    restarted mid-episode: its memory (a belief map, visit counts, a seeded RNG) is the whole stream
    of observations, so the restart replays every decision before the pending one on the states the
    world sent for it (every rover's first, then those each decision changed: `changed_rovers`), as
    the policy first saw them. Rebuilt from the seed and the actions (as the journal is replayed),
    not kept."""
    past = World.from_seed(cfg, seed)
    cols: dict[str, list[Any]] = {"decisions": [], "rovers": [], "positions": [], "carrying": []}
    visions = bytearray()

    def sent(did: int, rovers: list[int]) -> None:
        for j in rovers:
            for name, value in zip(cols, (did, j, past.positions[j].tolist(), bool(past.carrying[j]))):
                cols[name].append(value)
            visions.extend(past.vision(j).tobytes())
    sent(did0, list(range(cfg.n_rovers)))
    for k, action in enumerate(actions):
        i = int(past.turn)
        old = tuple(past.positions[i].tolist())
        past.step(action)
        sent(did0 + k + 1, changed_rovers(past, i, old))
    return {"for": role, "episode": episode, "did0": did0, "pending": did0 + len(actions), "actions": list(actions),
            "mines": past.map.mines.tolist(), "blender": past.map.blender.tolist(), **cols, "visions": bytes(visions)}


# a late copy of an act (a re-send crossed the decision it repeats) is known as one this many decisions on
RECENT_ACTS = 64
# the run's end waits this long for the recorder to hold every world message (a restart takes ~2 s;
# the coordinator waits 15 s for the counters); at `exit`, for the counters' own answers
DRAIN_S, EXIT_DRAIN_S = 8.0, 1.0


def done_code(world: World) -> int:
    return DONE_SUCCESS if world.terminated else DONE_TRUNCATED if world.truncated else DONE_RUNNING


@dataclass
class Journaled:
    """What a world's journal says of its run: the finished episodes' results, the running
    episode's start, `ready` and events, and what a restart numbers on from."""

    results: list[bytes] = field(default_factory=list)
    start: wire.Msg | None = None  # the running episode's (None between episodes)
    start_data: bytes = b""
    ready_ns: int | None = None  # when the coordinator said `ready` (None: not yet)
    events: list[wire.Msg] = field(default_factory=list)
    applied: int = 0  # decisions applied in the whole run
    next_did: int = 0
    max_seq: int = 0
    world_records: list[Record] = field(default_factory=list)  # the journaled world messages (backfill)


def read_run(records: list[Record], cfg: WorldConfig) -> Journaled:
    """The journal's records as the run they describe; ConfigError if it is another world's."""
    j = Journaled()
    for rec in records:
        kind, did, ts, _, body = wire.decode_header(rec.data)
        j.max_seq = max(j.max_seq, rec.seq)
        if rec.seq:
            j.world_records.append(rec)
        if kind == "start":
            if body["config"] != cfg.to_dict():
                raise ConfigError("the journal is another world's run (its config differs): give a fresh --journal")
            j.start, j.start_data, j.ready_ns, j.events = wire.Msg(kind, did, ts, ROLE, body), rec.data, None, []
        elif kind == "control":
            j.ready_ns = ts
        elif kind == "event":
            j.events.append(wire.Msg(kind, did, ts, ROLE, body))
            j.applied += 1
        elif kind == "result":
            j.results.append(rec.data)
            j.next_did = (j.events[-1].did if j.events else j.start.did) + 2
            j.start, j.events = None, []
    return j


class WorldServer:
    def __init__(self, node: Node, cfg: WorldConfig, preset_name: str, expect: list[str], rto_s: tuple[float, float, float],
                 on_board: bool = False, journal: Journal | None = None, journaled: Journaled | None = None):
        self.node, self.cfg, self.preset_name, self.expect = node, cfg, preset_name, expect
        self.journal, self.journaled = journal, journaled  # journaled: a restart's run so far
        self.on_board = on_board  # decentralized mode: the rovers decide
        self.keys, self.counters = node.keys, node.counters
        self.limits = limits_of(cfg)
        k = self.keys
        self.vision_pubs = [node.publisher(k.vision(i)) for i in range(cfg.n_rovers)]
        # results wait for room rather than being dropped: a restarted coordinator is sent a page of them at once
        self.pubs = {name: node.publisher(key, block=name == "result") for name, key in
                     (("start", k.start), ("map", k.map), ("event", k.event), ("result", k.result),
                      ("sync", k.sync), ("history", k.history), ("stats", k.stats(ROLE)))}
        self.act_sub = node.subscriber(k.all_act)
        self._controls: queue.Queue[tuple[wire.Msg, bytes]] = queue.Queue()
        self.control_sub = node.session.declare_subscriber(k.control, self._on_control)
        self.hello_sub = node.session.declare_subscriber(k.all_hello, self._on_hello)
        # every message is numbered; with a recorder in the run, kept until the recorder says it is on disk
        self._seq_lock = threading.Lock()
        self.seq = 0
        self.retain = "recorder" in expect
        self.retention = Retention(node.publisher(k.backfill, block=True), self.counters, ROLE)
        self.ack_sub = node.session.declare_subscriber(k.recorder_ack, self._on_ack)
        self._recorder_high: int | None = None  # the recorder's highest sequence number, from its (re)send request
        self._asked = threading.Condition()
        self.finished = False  # `finish` answered: the coordinator's `exit` may follow
        self.next_did = 0
        self.resender = Resender(self.counters, "vision", *rto_s)
        # guarded by _lock: what a resynchronising process needs, shared with Zenoh's threads
        self._lock = threading.Lock()
        self._world: World | None = None
        self._episode = (0, 0, 0)  # (episode, seed, did0) of the running episode
        self._did = 0  # the decision awaited
        self._updated: list[int] = []  # the rovers whose state changed with the decision before it
        self._announce: list[tuple[str, str, bytes]] = []  # the running episode's map and start messages
        self._results = Spool()  # every finished episode's result message, on disk (a long run's are many)
        self.applied = 0  # World.step calls: equals the decisions made if no action was ever applied twice
        self._t_pub = 0  # when the pending decision's visions went out (ns)
        self._t_pub_ns = 0  # the same, as time.time_ns (the clock of the messages' send times)
        self._t_go_ns = 0  # when the episode's first visions went out (or, resumed, its `ready` came)
        self._restored = journaled is None  # a restart answers `sync` only once the journal is replayed
        self._sync_asked = False
        self._sync_from = 0
        self._parts: dict[str, list[int]] = {}
        self._actions: list[int] = []
        self._answers = 0  # the send number of the command whose act was applied last (the visions echo it)
        self._recent: OrderedDict[int, int] = OrderedDict()  # the last decisions applied (any episode): id -> action
        self._pending: dict[int, bytes] = {}  # the visions the resender re-sends (guarded by _lock)
        self._pending_did = wire.NO_DECISION  # ... of this decision

    # ---- publishing ----------------------------------------------------------------------
    def _emit(self, pub: Any, key: str, data: bytes, journal: bool = False) -> None:
        """Every put of the world: numbered (the attachment), counted, and kept for the recorder
        until it acknowledges it, so that a recorder that dies loses nothing (`_on_ack`); with
        `journal`, journaled with its number first (what a restart rebuilds from)."""
        self._send(pub, key, data, self._number(key, data, journal))

    def _number(self, key: str, data: bytes, journal: bool) -> int:
        """A message's sequence number, taken (journaled, kept for the recorder) before it is put."""
        with self._seq_lock:
            self.seq += 1
            if journal and self.journal is not None:
                self.journal.append(self.seq, data)
            if self.retain:
                self.retention.keep(self.seq, key, data)
            return self.seq

    def _send(self, pub: Any, key: str, data: bytes, seq: int) -> None:
        pub.put(data, attachment=wire.seq_attachment(seq))
        self.counters.sent[key] += 1

    def _put(self, name: str, key: str, kind: str, did: int, body: dict[str, Any], journal: bool = False) -> bytes:
        data = wire.encode(kind, did, body, ROLE)
        self._emit(self.pubs[name], key, data, journal)
        return data

    def _on_ack(self, sample: Any) -> None:
        self.on_ack(str(sample.key_expr), sample.payload.to_bytes())

    def on_ack(self, key: str, data: bytes) -> str:
        """The recorder has these world messages on disk: forget them (`radio.retention`: what it
        asked for or overlooked is re-sent to it alone, as backfill)."""
        msg = wire.receive_from(key, data, "ack", "recorder", self.counters)
        if isinstance(msg, str):
            return msg
        resent = self.retention.acked(msg.body["seqs"], msg.body["resend"])
        if resent and msg.body["resend"]:
            log.warning("re-sent %d world messages the (re)started recorder had not acknowledged", resent)
        elif resent:  # routine on impaired links: a vision the link lost never reached the recorder either
            log.info("re-sent %d world messages the recorder overlooked", resent)
        if msg.body["resend"]:
            with self._asked:
                self._recorder_high = msg.body["high"]
                self._asked.notify_all()
        return "resend" if msg.body["resend"] else "acked"

    def _vision_msg(self, world: World, j: int, did: int, updated: list[int], done: int) -> bytes:
        m = world.map
        body = {"rover": j, "episode": self._episode[0], "t": int(world.t), "turn": int(world.turn),
                "pos": world.positions[j].tolist(), "carrying": bool(world.carrying[j]), "mine": m.mines[j].tolist(),
                "blender": m.blender.tolist(), "vision": world.vision(j).tobytes(), "updated": updated, "done": done,
                "try": 0, "answers": self._answers}
        return wire.encode("vision", did, body, ROLE)

    def _send_visions(self, out: list[tuple[int, bytes]]) -> None:
        for j, data in out:
            self._emit(self.vision_pubs[j], self.keys.vision(j), data)

    def _publish_visions(self, world: World, rovers: list[int], did: int, done: int, also: tuple[int, ...] = ()) -> int:
        """Send the state decision `did` is based on to `rovers` (`updated`: their state changed) and
        to `also` (the turn rover on board, whose state did not), re-sent until answered; returns the
        publish time (ns)."""
        out = [(j, self._vision_msg(world, j, did, rovers, done)) for j in rovers + list(also)]
        self._updated = rovers
        t_pub, self._t_pub_ns = time.perf_counter_ns(), time.time_ns()
        timeline.mark("visions_put", did, t_pub)
        self._send_visions(out)
        # final visions too: until the next control; each re-send numbered, so that its answer says which it answers
        self._arm_visions(did, out)
        return t_pub

    def _arm_visions(self, did: int, out: list[tuple[int, bytes]], then: tuple[bytes, int] | None = None) -> None:
        """Re-send decision `did`'s visions `out` (and `then`, a result and its number) until answered. The
        re-sends read `self._pending`, to which `on_presence` adds a returning rover's vision: its one send
        may be lost, and a rover that never hears from the world drops every command as unsynced.

        On board the decision before's visions go with them: the rover whose turn that was acted at once, so
        they were never re-sent, and its share of that state, if lost, would never be made again; the turn
        rover now, which must feed its policy that decision first, would wait it out and decide stale."""
        before = self._pending if self.on_board and did == self._pending_did + 1 else {}
        pending = self._pending = dict(out)
        self._pending_did = did

        def resend(k: int) -> None:
            with self._lock:
                items = list(pending.items()) + list(before.items())
            self._send_visions([(j, wire.resent(data, **{"try": k})) for j, data in items])
            if then is not None:
                self._send(self.pubs["result"], self.keys.result, *then)
        self.resender.arm(did, resend)

    # ---- resynchronisation (Zenoh's threads) ---------------------------------------------
    def on_presence(self, role: str, alive: bool) -> None:
        if role == "coordinator":
            self.resender.hold(not alive)  # nobody to answer while no coordinator runs
            return
        if not alive or not role.startswith("rover/"):
            return
        self.resync_rover(int(role.split("/")[1]))

    def _on_hello(self, sample: Any) -> None:
        self.on_hello(str(sample.key_expr), sample.payload.to_bytes())

    def on_hello(self, key: str, data: bytes) -> str:
        """A rover that has no state yet asks for it: answered as its liveliness coming back is."""
        msg = wire.receive_from_rover(key, data, "hello", self.keys, self.limits, self.counters)
        if isinstance(msg, str):
            return msg
        return "resynced" if self.resync_rover(msg.body["rover"]) else "no_episode"

    def resync_rover(self, j: int) -> bool:
        """Re-send rover j (back, or asking) its vision of the pending decision, with the others until the
        decision is answered (on board, the episode's start and history first); False if none is pending."""
        role = rover_role(j)
        with self._lock:
            world = self._world
            if world is None or world.done or j >= self.cfg.n_rovers:
                return False
            # the pending decision's `updated` (and j, which reports): the coordinator must still wait for
            # the reports of the rovers that changed, not decide on their old states with this one
            data = self._vision_msg(world, j, self._did, sorted(set(self._updated) | {j}), DONE_RUNNING)
            if self.on_board:  # its policy resets on the episode's start, and replays the episode so far
                for name, key, announced in self._announce:
                    self._emit(self.pubs[name], key, announced)
                self._emit(self.pubs["history"], self.keys.history, self._history_msg(world, role))
            self._pending[j] = data  # re-sent with the others until the decision is answered
        self.counters.sent["resync:rover"] += 1
        log.info("%s is back or asks: re-sent its vision of decision %d", role, self._did)
        self._send_visions([(j, data)])
        return True

    def _on_control(self, sample: Any) -> None:
        self.on_control(str(sample.key_expr), sample.payload.to_bytes())

    def on_control(self, key: str, data: bytes) -> str:
        """A control message: `sync` answered at once (from Zenoh's thread), the rest queued
        for the main loop."""
        msg = wire.receive_from(key, data, "control", "coordinator", self.counters)
        if isinstance(msg, str):
            return msg
        if msg.body["op"] == "sync":
            with self._lock:
                self._sync_asked = not self._restored  # a restart answers once it knows where the run stands
                self._sync_from = msg.body["episode"]  # the first finished result the coordinator asks for
            if not self._sync_asked:
                self._answer_sync()
            return "sync"
        self._controls.put((msg, data))
        return "queued"

    def _answer_sync(self) -> None:
        """Tell a (re)started coordinator where the run stands: the page of finished results it asked
        for and their count; after the last page, the running episode's map and start, then every
        rover's vision of the pending decision."""
        with self._lock:
            world, (episode, seed, did0), did = self._world, self._episode, self._did
            n, first = len(self._results), self._sync_from
            running = world is not None and not world.done
            resume = running and first + wire.SYNC_PAGE >= n  # the last page: the running episode follows it
            for k in range(first, min(n, first + wire.SYNC_PAGE)):
                self._emit(self.pubs["result"], self.keys.result, self._results[k])
            if resume:
                for name, key, data in self._announce:
                    self._emit(self.pubs[name], key, data)
                if not self.on_board:  # its policy replays the episode so far
                    self._emit(self.pubs["history"], self.keys.history, self._history_msg(world, "coordinator"))
                rovers = list(range(self.cfg.n_rovers))
                out = [(j, self._vision_msg(world, j, did, rovers, DONE_RUNNING)) for j in rovers]
            body = {"episode": episode if running else n, "seed": seed, "running": running,
                    "did0": did0 if running else self.next_did, "pending": did if running else self.next_did,
                    "completed": n}
            self._put("sync", self.keys.sync, "sync", wire.NO_DECISION, body)
            self.counters.sent["resync:coordinator"] += 1
        log.info("sync: %s", body)
        if resume:
            self._send_visions(out)
            self._arm_visions(did, out)

    def _history_msg(self, world: World, role: str) -> bytes:
        """The running episode so far, for `role`'s policy restarted mid-episode (`history_body`); the
        caller holds _lock."""
        episode, seed, did0 = self._episode
        self.counters.sent["resync:history"] += 1
        return wire.encode("history", wire.NO_DECISION,
                           history_body(self.cfg, role, episode, seed, did0, self._actions), ROLE)

    # ---- an episode ----------------------------------------------------------------------
    def _map_msg(self, episode: int, seed: int, world: World) -> bytes:
        cfg, m = self.cfg, world.map
        return wire.encode("map", wire.NO_DECISION,
                           {"episode": episode, "seed": seed, "height": cfg.height, "width": cfg.width,
                            "grid": m.grid.astype(np.int8).tobytes(), "starts": m.starts.tolist(),
                            "mines": m.mines.tolist(), "blender": m.blender.tolist(), "zone_radius": m.zone_radius,
                            "hash": m.hash()}, ROLE)

    def begin_episode(self, episode: int, seed: int) -> World:
        """The episode's world, announced (map, start; the start journaled); acts wait for `go`."""
        cfg, keys = self.cfg, self.keys
        world = World.from_seed(cfg, seed)
        m = world.map
        did0 = did = self.next_did
        with self._lock:
            self._episode, self._did = (episode, seed, did0), did
            map_msg = self._map_msg(episode, seed, world)
            self._emit(self.pubs["map"], keys.map, map_msg)
            self._announce = [
                ("map", keys.map, map_msg),
                ("start", keys.start, self._put("start", keys.start, "start", did0,
                    {"episode": episode, "seed": seed, "did0": did0, "preset": self.preset_name,
                     "config": cfg.to_dict(), "map_hash": m.hash(), "n_rovers": cfg.n_rovers}, journal=True))]
        log.info("episode %d: seed %d, map %s, first decision %d", episode, seed, m.hash(), did0)
        return world

    def go(self, world: World) -> None:
        """Send the first decision's visions: from now on acts are taken."""
        self._parts = {name: [] for name in RESPONSE_PARTS}
        self._actions = []
        self._t_go_ns = time.time_ns()
        with self._lock:
            self._world = world
            self._pending = {}  # the last episode's final visions are not re-sent with this one's first
            self._t_pub = self._publish_visions(world, list(range(self.cfg.n_rovers)), self._did, DONE_RUNNING)

    def run_episode(self, episode: int, seed: int) -> None:
        world = self.begin_episode(episode, seed)
        self._await_ready(episode)
        self.go(world)
        self.play(world)

    def play(self, world: World) -> None:
        """Take acts until the episode is done, then announce its result (journaled)."""
        while not world.done:
            sample = receive(self.act_sub, self.node.spin_s)
            self.on_act(str(sample.key_expr), sample.payload.to_bytes())
        wall_ms = (time.time_ns() - self._t_go_ns) / 1e6
        parts, (episode, seed, _) = self._parts, self._episode
        with self._lock:
            self.next_did = self._did + 1  # the final visions carried that id; no decision ever uses it
            self._results.append(self._put(
                "result", self.keys.result, "result", wire.NO_DECISION,
                {"episode": episode, "seed": seed, "metrics": world.metrics.to_dict(), "map_hash": world.map.hash(),
                 "actions": self._actions, "response": {**parts, "summary": summarize_us(parts["response_us"])},
                 "wall_ms": wall_ms}, journal=True))
        log.info("episode %d done: %s in %d decisions, %.0f ms", episode,
                 "success" if world.terminated else "truncated", world.t, wall_ms)

    # ---- a restart: the journal replayed ---------------------------------------------------
    def _await_recorder_high(self, timeout: float) -> int:
        """The recorder's highest world sequence number, from the request it makes of every world that
        comes up (0 without a recorder, or none within `timeout`)."""
        if not self.retain:
            return 0
        with self._asked:
            if not self._asked.wait_for(lambda: self._recorder_high is not None, timeout):
                log.warning("no word from the recorder in %.0f s: numbering on from the journal", timeout)
                return 0
            return self._recorder_high

    def resume(self, j: Journaled, timeout: float) -> None:
        """Rebuild the run from its journal: number on past every message the journal or the recorder
        holds (the journaled ones the recorder lacks re-sent to it), then answer a waiting `sync` and
        pick up the running episode (or re-announce the last result: it may not have gone out)."""
        high = self._await_recorder_high(timeout)
        keys = {"start": self.keys.start, "event": self.keys.event, "result": self.keys.result}
        lacking = [(r.seq, keys[wire.decode_header(r.data)[0]], r.data) for r in j.world_records if r.seq > high]
        with self._seq_lock:
            self.seq = max(j.max_seq, high)
            if self.retain and lacking:
                self.retention.resend(lacking)
        world = self._rebuild_episode(j) if j.start is not None else None
        playing = world is not None and j.ready_ns is not None  # its decisions had begun: it runs on
        with self._lock:
            self._results, self.next_did, self.applied = Spool(j.results), j.next_did, j.applied
            if playing:  # before a waiting sync is answered, or it says no episode is running
                self._world, self._t_go_ns = world, j.ready_ns
            self._restored, asked = True, self._sync_asked
        log.warning("restarted from the journal: %d episodes done, %s; numbering on from %d", len(j.results),
                    f"episode {self._episode[0]} at decision {self._did}" if world else "none running", self.seq)
        if asked:
            self._answer_sync()
        if world is None:
            if j.results:
                self._resend_end(j.results[-1])
            return
        if j.ready_ns is None:  # the coordinator re-sends `ready` until the first report: no vision went out
            for name, key, data in self._announce:
                self._emit(self.pubs[name], key, data)
            self._await_ready(self._episode[0])
            self.go(world)
        else:
            with self._lock:
                rovers = list(range(self.cfg.n_rovers))
                self._t_pub = self._publish_visions(world, rovers, self._did, done_code(world))
        self.play(world)

    def _resend_end(self, result: bytes) -> None:
        """A restart between episodes: the last episode's final visions (its world rebuilt from the result's
        seed and actions) and its result, re-sent until the coordinator's next control. The first world may
        have died before either reached the coordinator, which then waits for the episode's end for ever."""
        b = wire.decode(result, "result").body
        world = replay(self.cfg, b["seed"], b["actions"])
        did, n = self.next_did - 1, self.cfg.n_rovers
        seq = self._number(self.keys.result, result, journal=False)
        with self._lock:
            self._episode = (b["episode"], b["seed"], did - len(b["actions"]))
            out = [(j, self._vision_msg(world, j, did, list(range(n)), done_code(world))) for j in range(n)]
        self._send_visions(out)
        self._send(self.pubs["result"], self.keys.result, result, seq)
        self._arm_visions(did, out, then=(result, seq))

    def _rebuild_episode(self, j: Journaled) -> World:
        """The running episode's world, its journaled decisions applied again (each checked against the
        state its event recorded); the response parts the events carry restored (not the hops)."""
        st = j.start.body
        world = World.from_seed(self.cfg, st["seed"])
        self._parts = {name: [] for name in RESPONSE_PARTS}
        for ev in j.events:
            world.step(ev.body["action"])
            if world.positions.tolist() != ev.body["positions"]:
                raise RuntimeError(f"the journal's decision {ev.did} does not replay: it is not this world's")
            for name in ("response_us", "policy_us", "coord_us", "rover_us"):
                self._parts[name].append(ev.body[name])
        self._actions = [ev.body["action"] for ev in j.events]
        with self._lock:
            self._episode, self._did = (st["episode"], st["seed"], st["did0"]), st["did0"] + len(j.events)
            self._announce = [("map", self.keys.map, self._map_msg(st["episode"], st["seed"], world)),
                              ("start", self.keys.start, j.start_data)]
        return world

    def on_act(self, key: str, data: bytes) -> str:
        """One act message of the running episode: applied once if it is the pending decision's,
        from the rover whose turn it is; otherwise counted and dropped. Returns what happened."""
        t_in = time.perf_counter_ns()
        counters, world, did, did0 = self.counters, self._world, self._did, self._episode[2]
        msg = wire.receive_from_rover(key, data, "act", self.keys, self.limits, counters)
        if isinstance(msg, str):
            return msg
        b = msg.body
        i = b["rover"]
        if self._recent.get(msg.did) == b["action"]:
            counters.duplicates["act"] += 1  # a late copy of an applied decision's act (a re-send crossed it)
            return "duplicate"
        if world is None or world.done:
            counters.drop(key, "no_episode", "no decision is pending")
            return "no_episode"
        if msg.did != did:  # no act can name a decision whose visions were not sent yet: that one lies
            reason = "stale" if msg.did < did else "out_of_window"
            counters.drop(key, reason, f"decision {msg.did}, pending {did}")
            return reason
        if i != world.turn:
            counters.drop(key, "not_your_turn", f"decision {did} is rover {world.turn}'s")
            return "not_your_turn"
        timeline.mark("act_in", did, t_in)
        response_us = (time.perf_counter_ns() - self._t_pub) // 1000
        # the four hops (world -> rover -> coordinator -> rover -> world), from the senders' clocks
        hops = {"vision_us": max(0, b["report_ns"] - self._t_pub_ns) // 1000, "report_us": b["report_us"],
                "cmd_us": b["cmd_us"], "act_us": max(0, time.time_ns() - msg.ts) // 1000}
        # on board: no command answers; a re-sent command's act waited on the coordinator's repair
        self.resender.answered(did, None if self.on_board else b["vision_try"], repaired=b["cmd_try"] > 0)
        with self._lock:
            old = tuple(world.positions[i].tolist())
            res = world.step(b["action"])
            self.applied += 1
            self._actions.append(b["action"])
            self._recent[did] = b["action"]
            while len(self._recent) > RECENT_ACTS:
                self._recent.popitem(last=False)
            done = done_code(world)
            self._did = did + 1
            self._answers = b["cmd_try"]  # the next visions answer this send of the command
            timeline.mark("applied", did)
            # the event journaled first: nothing shows the decision applied before the journal holds it; put
            # after the visions, the next decision's critical path (the coordinator and the recorder read it)
            event = wire.encode("event", did,
                      {"episode": self._episode[0], "t": int(world.t) - 1, "rover": i, "action": b["action"],
                       "event": int(res.event), "entered": bool(res.entered_zone), "reward": float(res.reward),
                       "positions": world.positions.tolist(), "carrying": world.carrying.tolist(),
                       "arrived": world.arrived.tolist(), "turn": int(world.turn),
                       "terminated": bool(world.terminated), "truncated": bool(world.truncated),
                       "response_us": response_us, "policy_us": b["policy_us"], "coord_us": b["coord_us"],
                       "rover_us": b["rover_us"]}, ROLE)
            event_seq = self._number(self.keys.event, event, journal=True)
            to, turn = changed_rovers(world, i, old), int(world.turn)
            # on board, the rover whose turn it is learns it from its vision (no one waits for its share)
            also = (turn,) if self.on_board and done == DONE_RUNNING and turn not in to else ()
            self._t_pub = self._publish_visions(world, to, did + 1, done, also)
            self._send(self.pubs["event"], self.keys.event, event, event_seq)
        for name in ("policy_us", "coord_us", "rover_us"):
            self._parts[name].append(b[name])
        for name, us in hops.items():
            self._parts[name].append(us)
        self._parts["response_us"].append(response_us)
        return "applied"

    def _control(self) -> tuple[wire.Msg, bytes]:
        """The next control message, decoded and as received."""
        while True:
            try:
                got = self._controls.get(timeout=0.5)  # a timeout keeps SIGTERM's Shutdown prompt
                break
            except queue.Empty:
                continue
        self.resender.clear()  # the coordinator has moved on: nothing to re-send
        return got

    def _await_ready(self, episode: int) -> None:
        """Wait for the coordinator's `ready` (its policy is reset: planning time is not response
        time); journaled, since a restart must know whether the first visions may have gone out.
        `exit` is not taken here: it comes only after `finish`."""
        while True:
            msg, data = self._control()
            op = msg.body["op"]
            if op == "ready" and msg.body["episode"] == episode:
                if self.journal is not None:
                    self.journal.append(0, data)
                return
            if op == "episode" and msg.body["episode"] == episode:  # re-sent, or a restarted coordinator asks again
                self.counters.duplicates["control"] += 1
                for name, key, data in self._announce:
                    self._emit(self.pubs[name], key, data)
                continue
            if op in ("episode", "ready") and msg.body["episode"] < episode:  # a late copy of a re-sent request
                self.counters.duplicates["control"] += 1
                continue
            self.counters.drop(self.keys.control, "unexpected", f"control {op} while episode {episode} starts")

    def serve(self, start_timeout: float) -> None:
        """Answer control messages until `exit` (a restart first takes up where its journal ends)."""
        self.node.presence.wait_for(self.expect, start_timeout, ROLE)
        if self.journaled is not None:
            self.resume(self.journaled, start_timeout)
        while True:
            msg, _ = self._control()
            op = msg.body["op"]
            if op == "episode":
                if msg.body["episode"] < len(self._results):  # a re-sent request for an episode run already
                    self.counters.duplicates["control"] += 1
                    continue
                if msg.body["episode"] != len(self._results):
                    self.counters.drop(self.keys.control, "unexpected",
                                       f"episode {msg.body['episode']} asked, {len(self._results)} is next")
                    continue
                self.finished = False
                self.run_episode(msg.body["episode"], msg.body["seed"])
            elif op == "finish":
                if not self.finished:  # first asked: the counters are the run's once the recording holds them
                    self.retention.drain(DRAIN_S)
                snap = self.counters.snapshot()
                snap["recv"]["applied"] = self.applied
                snap["sent"]["seq"] = self.seq
                self._emit(self.pubs["stats"], self.keys.stats(ROLE), wire.finish_answer(msg, ROLE, snap))
                self.finished = True
            elif op == "exit" and self.finished:
                self.retention.drain(EXIT_DRAIN_S)  # the counters' answers
                return
            elif op == "ready" and msg.body["episode"] < len(self._results):
                self.counters.duplicates["control"] += 1  # re-sent after the episode had started
            else:
                self.counters.drop(self.keys.control, "unexpected", f"control {op} between episodes")


def register(sub: argparse._SubParsersAction) -> None:
    add_subcommand(sub, "world", "run the world server process", __doc__, configure_parser)


def configure_parser(p: argparse.ArgumentParser) -> None:
    add_run_args(p, ROLE, PRESETS)
    p.add_argument("--max-decisions", type=positive_int, help="episode decision cap (default: the preset's)")
    p.add_argument("--journal", type=Path, metavar="FILE",
                   help="journal the decisions applied here; if FILE holds a run, resume it (a restarted world)")
    p.add_argument("--journal-fsync", action="store_true",
                   help="fsync every journal record (survives an OS crash too; costs a disk flush per decision)")
    add_zenoh_args(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    def work(closing: ExitStack) -> None:
        cfg = run_config(args.preset, args.rovers, args.max_decisions)
        node = Node(args, ROLE, listen_default=[DEFAULT_ENDPOINT], connect_default=[])
        closing.callback(node.close)
        expect = [rover_role(i) for i in range(cfg.n_rovers)] + ["coordinator"] + (["recorder"] if args.expect_recorder else [])
        journal, journaled = None, None
        if args.journal:
            journal, records = open_journal(args.journal, args.journal_fsync)
            closing.callback(journal.close)
            journaled = read_run(records, cfg) if records else None
        server = WorldServer(node, cfg, args.preset, expect, rto_of(args), args.fleet_mode == DECENTRALIZED,
                             journal, journaled)
        node.presence.on_change = server.on_presence
        node.announce()
        print(f"READY {ROLE}", flush=True)
        server.serve(args.start_timeout)

    return run_process(ROLE, args.verbose, work)


def main(argv: list[str] | None = None) -> int:
    return main_of("python -m worldsim.server", __doc__, configure_parser, argv)


if __name__ == "__main__":
    sys.exit(main())
