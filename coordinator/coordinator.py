"""The coordinator process: the paper's centralized cycling decision maker (SPEC §6).

In decentralized mode (`--fleet-mode decentralized`) the rovers run the policy on board and the
coordinator only drives the episodes (episode, ready, finish, exit) and watches liveliness; the
blender is synchronised by each rover applying the same guard on the same information.

It drives the episodes (control `episode` to the world), gathers what the rovers
report for each decision, builds the centralized observation (Eq. 12 + turn) from
those reports alone — the world's full map is read only to hand it to a policy with
`needs_full_map` — runs the policy for the rover whose turn it is, synchronises the
blender, and sends that rover its command. It waits for every process's liveliness
token before starting and stops the run, naming the process, if one disappears.

    python -m coordinator.coordinator --policy bfs --episodes 3 --seed 1000 --summary out/run.json
"""
from __future__ import annotations

import argparse
import json
import logging
import secrets
import sys
import threading
import time
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from coordinator import served_policy
from policies.base import (Policy, PolicyError, action_values, checked_act, checked_reset, default_policy_timeout,
                           warm_up)
from policies.registry import known_policies, load_policy
from radio import timeline, wire
from radio.cli_types import non_negative_int, positive_int, positive_s
from radio.lifecycle import POLICY_FAILED, Shutdown, add_subcommand, main_of, request_shutdown, run_process
from radio.reliability import Echo, Resender
from radio.run_flags import DECENTRALIZED, add_run_args, rto_of
from radio.session import Node, SessionError, add_zenoh_args, receive
from radio.wire import Limits, Msg, WireError, rover_role
from worldsim.config import PRESETS, WorldConfig
from worldsim.knowledge import ObsAssembler, blender_guard, history_states
from worldsim.maps import Map
from worldsim.run import EpisodeLog, episodes_path, limits_of, progress_path, run_config

ROLE = "coordinator"
# the ring of a key the world puts on once per episode or per restart (start, map, sync, history), each
# message read as it comes (a lost one is asked for again: `control_resender`). A Zenoh ring fills a new
# slot (~256 B, kept) with every message however soon it is read, so the default ring (8,192) on such a
# key grew the coordinator by ~8 MiB (start and map) over a run's first 8,192 episodes (benchmarks/bench_memory.py)
ANNOUNCE_RING = 16
SYNC_RESULT_WAIT_S = 2.0  # a sync page's results: none for this long, and the page is asked for again
log = logging.getLogger("lunarfleet.coordinator")


class DecisionState:
    """What the coordinator knows during an episode: the reports merged so far."""

    def __init__(self, cfg: WorldConfig, episode: int, did0: int, did: int):
        n = cfg.n_rovers
        self.episode, self.did0, self.did = episode, did0, did
        self.limits, self.zone_radius = limits_of(cfg), cfg.zone_radius
        self.obs = ObsAssembler(cfg)
        self.positions, self.carrying, self.blender = [[0, 0] for _ in range(n)], [False] * n, [0, 0]
        self.known: set[int] = set()  # rovers whose state has been reported
        self.need: set[int] = set()  # rovers the world says changed with the last decision
        self.got: set[int] = set()  # rovers that reported for the pending decision
        self.last_cmd: tuple[int, int, bytes] | None = None  # (decision, rover, wire bytes) of the last command
        self.report = (0, 0)  # the latest report's send time (ns) and one-way latency (us): timing, in cmd
        self.report_try = 0  # the send number of the vision that report answered (the command echoes it)
        self.finished = False


class Coordinator:
    def __init__(self, node: Node, n_rovers: int, policy: Policy | None, expect: list[str], blender_sync: bool,
                 rto_s: tuple[float, float, float] = (0.2, 0.05, 2.0), rejoin_timeout: float = 60.0,
                 policy_timeout_s: float | None = None):
        self.node, self.n, self.policy, self.expect, self.blender_sync = node, n_rovers, policy, expect, blender_sync
        self.policy_timeout_s = policy_timeout_s
        self._answered: dict[str, int] = {}  # `finish`: role -> the nonce its taken answer echoed
        self.keys, self.counters = node.keys, node.counters
        k = self.keys
        self.obs_sub = node.subscriber(k.all_obs)
        self.start_sub = node.subscriber(k.start, ANNOUNCE_RING)
        # the default ring: a restarted coordinator is re-sent every finished episode's result at once
        self.result_sub = node.subscriber(k.result)
        self.sync_sub = node.subscriber(k.sync, ANNOUNCE_RING)
        # declared before `sync` is asked: the world answers a restart taking over an episode with its history
        self.history_sub = node.subscriber(k.history, ANNOUNCE_RING) if policy is not None else None
        # None: decentralized mode, the policy is on board the rovers
        self.map_sub = node.subscriber(k.map, ANNOUNCE_RING) if policy is not None and policy.needs_full_map else None
        self.cmd_pubs = [node.publisher(k.cmd(i)) for i in range(n_rovers)]
        self.control_pub = node.publisher(k.control)
        self.values_pub = node.publisher(k.values)
        self.resender = Resender(self.counters, "cmd", *rto_s)
        # the control plane's requests (episode, ready) are re-sent until the world's answer shows them; it is
        # never impaired, so its timeout is a patient one (a re-send is only a counted duplicate, though)
        self.control_resender = Resender(self.counters, "control", 1.0, 0.5, 2.0)
        self.rejoin_timeout = rejoin_timeout
        self.finishing = False
        self.lost: list[str] = []
        self.down: dict[str, float] = {}  # role -> when its liveliness went
        self.pending_rover: int | None = None  # the rover whose command is outstanding
        self.decision: DecisionState | None = None
        self.echo = Echo(node.echo_gap_s)
        self.guard_overrides = 0
        threading.Thread(target=self._rejoin_watch, name="rejoin", daemon=True).start()

    def on_presence(self, role: str, alive: bool) -> None:
        """Liveliness: a rover (or the world) that goes pauses the decisions that need it until it,
        or its restart, is back (a restarted world rebuilds the run from its journal and re-sends the
        pending decision's visions); one that stays away past --rejoin-timeout ends the run."""
        if role not in self.expect or self.finishing:
            return
        pending = role == "world" or (self.pending_rover is not None and role == rover_role(self.pending_rover))
        if alive:
            if self.down.pop(role, None) is not None:
                self.counters.recv[f"rejoined:{role}"] += 1
                log.warning("%s is back: resuming", role)
                if pending:
                    self.resender.hold(False)  # re-send the command now
            return
        self.down[role] = time.monotonic()
        self.counters.recv[f"lost:{role}"] += 1
        log.warning("%s disappeared: pausing the decisions that need it (up to %.0f s)", role, self.rejoin_timeout)
        if pending:
            self.resender.hold(True)

    def _rejoin_watch(self) -> None:
        while True:
            time.sleep(0.2)
            late = [r for r, t in list(self.down.items()) if time.monotonic() - t > self.rejoin_timeout]
            if late and not self.finishing:
                log.error("%s did not come back within %.0f s: stopping the run", late[0], self.rejoin_timeout)
                self.lost.append(late[0])
                request_shutdown()
                return

    def _control(self, op: str, episode: int = 0, seed: int = 0, nonce: int = 0, resend: bool = False) -> None:
        """Put a control message; with `resend`, re-send it until `control_resender.answered((op, episode))`."""
        body = {"op": op, "episode": episode, "seed": seed, "nonce": nonce}
        data = wire.encode("control", wire.NO_DECISION, body, ROLE)

        def send() -> None:
            self.control_pub.put(data)
            self.counters.sent[self.keys.control] += 1
        send()
        if resend:
            self.control_resender.arm((op, episode), lambda _k: send())

    def _recv(self, sub: zenoh.Subscriber, kind: str, episode: int | None, limits: Limits = Limits(),
              timeout: float | None = None) -> Msg | None:
        """The next valid `kind` message (of this episode, unless None); others are counted and dropped.
        With `timeout`, None once that long passes without one."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            sample = sub.recv() if deadline is None else sub.try_recv()
            if sample is None:
                if time.monotonic() > deadline:
                    return None
                time.sleep(0.005)
                continue
            key = str(sample.key_expr)
            msg = wire.receive_from(key, sample.payload.to_bytes(), kind, "world", self.counters, limits)
            if isinstance(msg, str):
                continue
            if episode is None or msg.body["episode"] == episode:
                return msg
            if msg.body["episode"] < episode:  # the world re-sends a finished episode's result until our next control
                self.counters.duplicates[kind] += 1
                continue
            self.counters.drop(key, "wrong_episode", f"{kind} of episode {msg.body['episode']}, running {episode}")

    @staticmethod
    def _episode_summary(result: dict[str, Any]) -> dict[str, Any]:
        m = result["metrics"]
        log.info("episode %d (seed %d): %s after %d decisions", result["episode"], result["seed"],
                 "success" if m["success"] else "failure", m["decisions"])
        return {"episode": result["episode"], "seed": result["seed"], "map_hash": result["map_hash"], "metrics": m,
                "wall_ms": result["wall_ms"], "response": result["response"], "actions": result["actions"]}

    def sync(self, done: EpisodeLog) -> dict[str, Any]:
        """Ask the world where the run stands: its sync body, the finished episodes' results into
        `done`. A fresh run answers episode 0, not running; a restarted coordinator learns what its
        predecessor did. Each request is re-sent until answered: one sent as the world died (a soak's
        kills) reached nobody, and the restarted coordinator waited for its answer for ever. A page whose
        results stop coming short of its count (a burst of them dropped on the way) is asked for again."""
        first = 0
        while True:  # a page of results a request: a long run's would overflow the result ring at once
            self._control("sync", first, resend=True)
            sync = self._recv(self.sync_sub, "sync", None).body
            self.control_resender.answered(("sync", first))
            last = min(sync["completed"], first + wire.SYNC_PAGE)
            if not self._take_results(done, last):
                continue  # the same page again
            if last == sync["completed"]:
                return sync
            first = last

    def _take_results(self, done: EpisodeLog, last: int) -> bool:
        """A sync page's results into `done` until it holds `last` (re-sent before the sync answer: already
        here); False if they stop coming short of it."""
        while len(done) < last:
            msg = self._recv(self.result_sub, "result", None, timeout=SYNC_RESULT_WAIT_S)
            if msg is None:
                log.warning("sync: %d of %d finished results came; asking again", len(done), last)
                return False
            done.add(self._episode_summary(msg.body))
        return True

    def run_episode(self, episode: int, seed: int, resume: dict[str, Any] | None = None) -> dict[str, Any]:
        """One episode; with `resume` (a sync body), take over the running one from its pending decision."""
        if resume is None:
            self._control("episode", episode, seed, resend=True)
        start = self._recv(self.start_sub, "start", episode)
        self.control_resender.answered(("episode", episode))
        cfg = WorldConfig.from_dict(start.body["config"])
        if cfg.n_rovers != self.n:
            raise SessionError(f"the world runs {cfg.n_rovers} rovers, the coordinator expects {self.n}")
        world_map = self._full_map(episode, start.body["map_hash"]) if self.map_sub is not None else None
        if self.policy is None:
            self._drive_on_board(episode, seed, resume)
        elif resume is None:
            checked_reset(self.policy, cfg, world_map, start.body["seed"])
            self._control("ready", episode, seed, resend=True)  # answered by the first report of the episode
            self._decide_all(cfg, episode, start.body["did0"], start.body["did0"])
        else:
            checked_reset(self.policy, cfg, world_map, start.body["seed"])
            self._replay_history(cfg, episode, resume["pending"])
            log.warning("resuming episode %d at decision %d", episode, resume["pending"])
            self._decide_all(cfg, episode, start.body["did0"], resume["pending"])
        return self._episode_summary(self._recv(self.result_sub, "result", episode).body)

    def _replay_history(self, cfg: WorldConfig, episode: int, pending: int) -> None:
        """A restart taking over a running episode: its policy's memory rebuilt from the world's history
        (sent with its `sync` answer, `replay_history`); a decision that comes out other than the one applied
        is counted (`replayed_differently`) and the episode goes on from the world's state."""
        while True:
            h = self._recv(self.history_sub, "history", episode, limits_of(cfg)).body
            if h["for"] == ROLE and h["pending"] == pending:
                break
        differ = replay_history(self.policy, cfg, h, self.blender_sync, self.policy_timeout_s)
        self.counters.recv["replayed_decisions"] += pending - h["did0"]
        if differ:
            self.counters.recv["replayed_differently"] += differ
            log.warning("%d of %d decisions replayed came out differently: %s is not a function of its seed and "
                        "observations, so its memory is not the one it had", differ, pending - h["did0"],
                        self.policy.name)

    def _drive_on_board(self, episode: int, seed: int, resume: dict[str, Any] | None) -> None:
        """Decentralized mode: say `ready` (the rovers reset their policies on the world's start)
        until the world's first event of the episode shows it begun; the rovers decide from there."""
        if resume is not None:
            return
        events = self.node.subscriber(self.keys.event)  # declared before asking: its answer cannot be missed
        try:
            self._control("ready", episode, seed, resend=True)
            self._recv(events, "event", episode)
            self.control_resender.answered(("ready", episode))
        finally:
            events.undeclare()

    def _full_map(self, episode: int, expect_hash: str) -> Map:
        b = self._recv(self.map_sub, "map", episode).body
        grid = np.frombuffer(b["grid"], dtype=np.int8).reshape(b["height"], b["width"]).copy()
        m = Map(grid, np.array(b["starts"], dtype=np.int64), np.array(b["mines"], dtype=np.int64),
                np.array(b["blender"], dtype=np.int64), b["zone_radius"], b["seed"])
        if m.hash() != expect_hash:
            raise SessionError(f"map of episode {episode} has hash {m.hash()}, the world announced {expect_hash}")
        return m

    def _send_cmd(self, rover: int, data: bytes) -> None:
        self.cmd_pubs[rover].put(data)
        self.counters.sent[self.keys.cmd(rover)] += 1

    def _decide_all(self, cfg: WorldConfig, episode: int, did0: int, did: int) -> None:
        """The decision loop from decision `did` until the world reports the episode done."""
        self.decision = DecisionState(cfg, episode, did0, did)
        while not self.decision.finished:
            sample = receive(self.obs_sub, self.node.spin_s)
            self.on_obs(str(sample.key_expr), sample.payload.to_bytes(), time.perf_counter_ns())
        self.pending_rover = None

    def on_obs(self, key: str, data: bytes, t_in: int | None = None) -> str:
        """One rover report: merged into the pending decision's state; when the decision is
        ready, decide and command (re-sent until the next decision's reports show it applied).

        Every report of decision d describes the world's one state before d, so reports are
        merged: d is ready once every rover the world named as changed has reported and the
        coordinator knows every rover's state (after a restart it knows none). Returns what
        happened to the report."""
        st, n, counters = self.decision, self.n, self.counters
        msg = wire.receive_from_rover(key, data, "obs", self.keys, st.limits, counters)
        if isinstance(msg, str):
            return msg
        b = msg.body
        i = b["rover"]
        if b["episode"] < st.episode:  # the world re-sent the last episode's final visions until it heard of this one
            counters.duplicates["obs"] += 1
            return "duplicate"
        if b["episode"] != st.episode:
            counters.drop(key, "wrong_episode", f"report of episode {b['episode']}, running {st.episode}")
            return "wrong_episode"
        self.control_resender.answered(("ready", st.episode))  # the world has begun the episode
        if msg.did != st.did:
            if st.last_cmd is not None and msg.did == st.last_cmd[0]:
                counters.duplicates["obs"] += 1  # the world re-sent this decision's visions: so do we the command
                # once per re-sent vision: on the report of the rover it is for (the others' reports of the
                # same send would re-send it again, each numbered, and make its answer look late)
                if i == st.last_cmd[1] and self.echo.due(msg.did):
                    counters.sent["retransmits:cmd-on-report"] += 1
                    # a re-send of its own, answering this report's send of the vision: numbered, as it may be
                    # the one that repairs a lost act
                    k = self.resender.resend_number(msg.did)
                    self._send_cmd(st.last_cmd[1], wire.resent(st.last_cmd[2], vision_try=b["try"],
                                                               **{"try": self.resender.tries if k is None else k}))
                return "duplicate"
            if st.did0 <= msg.did < st.did:
                counters.duplicates["obs"] += 1  # a late echo of a decided decision's re-sent vision
                return "duplicate"
            # the world sends no vision of a decision before the one pending is applied: a later id lies
            reason = "stale" if msg.did < st.did else "out_of_window"
            counters.drop(key, reason, f"report for decision {msg.did}, pending {st.did}")
            return reason
        if st.last_cmd is not None:
            # a report of the next decision: the command was applied (a re-sent vision's report: the world
            # repaired a loss after it)
            self.resender.answered(st.last_cmd[0], b["answers"], repaired=b["try"] > 0)
            st.last_cmd = None
        if i in st.got:
            counters.duplicates["obs"] += 1
        st.need |= set(b["updated"])
        st.obs.report(i, b["vision"], b["pos"], b["mine"], b["blender"], b["carrying"])
        st.report, st.report_try = (msg.ts, max(0, time.time_ns() - msg.ts) // 1000), b["try"]
        st.positions[i], st.carrying[i], st.blender = b["pos"], b["carrying"], b["blender"]
        st.got.add(i)
        st.known.add(i)
        if not st.need <= st.got or len(st.known) < n:
            return "merged"
        if b["done"] != wire.DONE_RUNNING:
            st.finished = True
            return "done"
        turn = (st.did - st.did0) % n  # cycling order; the world's turn must agree
        if b["turn"] != turn:
            counters.drop(key, "wrong_turn", f"decision {st.did}: report says rover {b['turn']}'s turn, cycling {turn}")
            return "wrong_turn"
        timeline.mark("obs_in", st.did, t_in)  # the report that completed the decision
        self._decide(st, turn)
        return "decided"

    def _decide(self, st: "DecisionState", turn: int) -> None:
        t_all = time.perf_counter_ns()
        obs = st.obs.build(turn)
        t0 = time.perf_counter_ns()
        timeline.mark("policy_start", st.did, t0)
        action = checked_act(self.policy, obs, self.policy_timeout_s)
        timeline.mark("policy_end", st.did)
        policy_us = (time.perf_counter_ns() - t0) // 1000
        guarded = False
        if self.blender_sync:
            action, guarded = blender_guard(action, turn, st.positions, st.carrying, st.blender, st.zone_radius)
            self.guard_overrides += guarded
        body = {"rover": turn, "action": action, "policy_us": policy_us,
                "coord_us": (time.perf_counter_ns() - t_all) // 1000, "guard": guarded,
                "report_ns": st.report[0], "report_us": st.report[1], "try": 0, "vision_try": st.report_try}
        data = wire.encode("cmd", st.did, body, ROLE)
        self.echo.due(st.did)  # the first send counts as the echo of the reports that made it
        timeline.mark("cmd_put", st.did)
        self._send_cmd(turn, data)
        self.pending_rover = turn
        self.resender.arm(st.did, lambda k: self._send_cmd(turn, wire.resent(data, **{"try": k})))
        self.resender.hold(rover_role(turn) in self.down or "world" in self.down)  # re-sent when they are back
        st.last_cmd = (st.did, turn, data)
        self._send_values(st, turn, action)
        st.did, st.need, st.got = st.did + 1, set(), set()

    def _send_values(self, st: "DecisionState", turn: int, action: int) -> None:
        """The policy's value per action behind this decision, put after its command (so the command
        does not wait for it) and never re-sent: it is for the live view and the recording, not the fleet."""
        found = action_values(self.policy)
        if found is None or len(found[1]) != wire.N_ACTIONS or not np.isfinite(found[1]).all():
            return
        body = {"episode": st.episode, "rover": turn, "action": action, "meaning": found[0],
                "values": [float(v) for v in found[1]]}
        self.values_pub.put(wire.encode("values", st.did, body, ROLE))
        self.counters.sent[self.keys.values] += 1

    def finish(self, roles: list[str], timeout: float) -> dict[str, Any]:
        """Every process's counters, asked for now and taken only from now: a stats message is
        taken from the key of its role (`stats/<role>`, which only that role may put under the
        ACL), naming that role as its body and sender, echoing this request's nonce, while that
        role is alive. Two different answers for one role to one request: one is forged
        (`forged_stats`, which fails the run). Re-asked once per second (a new nonce) until every
        role has answered or `timeout` passes; the roles that never answered are listed."""
        sub = self.node.subscriber(self.keys.all_stats)  # declared before asking: nothing older is read
        stats: dict[str, Any] = {}
        self._answered = {}
        deadline, nonce, asked = time.monotonic() + timeout, 0, 0.0
        try:
            while set(roles) - set(stats) and time.monotonic() < deadline:
                if time.monotonic() - asked > 1.0:
                    nonce, asked = secrets.randbits(62), time.monotonic()
                    self._control("finish", nonce=nonce)
                sample = sub.try_recv()
                if sample is None:
                    time.sleep(0.002)
                    continue
                self.on_stats(str(sample.key_expr), sample.payload.to_bytes(), nonce, stats)
        finally:
            sub.undeclare()
        missing = sorted(set(roles) - set(stats))
        if missing:
            log.warning("no counters from %s within %.0f s", ", ".join(missing), timeout)
        out = dict(stats)
        out[ROLE] = self.counters.snapshot()
        return out

    def on_stats(self, key: str, data: bytes, nonce: int, stats: dict[str, Any]) -> str:
        """One answer to `finish` (see `finish`); stats maps role -> the counters taken."""
        try:
            msg = wire.decode(data, "stats")
        except WireError as e:
            self.counters.drop(key, e)
            return e.reason
        role = self.keys.role_of_stats(key)
        if msg.body["role"] != role or msg.sender != role or role not in self.expect:
            self.counters.drop(key, "forged_stats", f"stats of {msg.body['role']!r:.30} from {msg.sender!r:.30}")
            return "forged_stats"
        if msg.body["nonce"] != nonce:
            self.counters.drop(key, "stale_answer", "stats answering an earlier request")
            return "stale_answer"
        if role not in self.node.presence.alive:
            self.counters.drop(key, "forged_stats", f"stats of {role}, which is not alive")
            return "forged_stats"
        if role in stats and self._answered.get(role) == nonce:
            if stats[role] != msg.body["counters"]:
                self.counters.drop(key, "forged_stats", f"two different answers for {role}")
                return "forged_stats"
            self.counters.duplicates["stats"] += 1
            return "duplicate"
        # first answer to this request; a role that answered an earlier one was asked again (another
        # role had not answered yet) and counts the re-ask itself: its newer counters replace the older
        stats[role], self._answered[role] = msg.body["counters"], nonce
        return "taken"


def replay_history(policy: Policy, cfg: WorldConfig, history: dict[str, Any], blender_sync: bool,
                   timeout_s: float | None = None) -> int:
    """Decide again every decision of a `history` before its pending one, on the observation each was
    based on (the states the world sent for it merged into the ones before, as the coordinator's reports
    are), so that a policy reset mid-episode has the memory it had; returns how many came out other than
    the action applied (0 for a policy that is a function of its seed and its observations)."""
    states, obs, n, did0 = history_states(history, cfg), ObsAssembler(cfg), cfg.n_rovers, history["did0"]
    positions, carrying, differ = [[0, 0] for _ in range(n)], [False] * n, 0
    for d in range(did0, history["pending"]):
        for r, s in states.get(d, []):
            obs.report(r, s["vision"], s["pos"], s["mine"], s["blender"], s["carrying"])
            positions[r], carrying[r] = s["pos"], s["carrying"]
        turn = (d - did0) % n
        action = checked_act(policy, obs.build(turn), timeout_s)
        if blender_sync:
            action = blender_guard(action, turn, positions, carrying, history["blender"], cfg.zone_radius)[0]
        differ += action != history["actions"][d - did0]
    return differ


def protocol_counts(stats: dict[str, Any], decisions: int) -> dict[str, Any]:
    """What the links and the protocol did, summed over the processes: re-sends by what was
    re-sent, duplicates by kind, stale and other drops, safe stops, impairment fates, and the
    world's count of applied actions against the decisions made (equal: none applied twice)."""
    def total(section: str, prefix: str = "") -> dict[str, int]:
        out: dict[str, int] = {}
        for c in stats.values():
            for k, v in c.get(section, {}).items():
                if k.startswith(prefix):
                    out[k[len(prefix):]] = out.get(k[len(prefix):], 0) + v
        return dict(sorted(out.items()))

    applied = stats.get("world", {}).get("recv", {}).get("applied")
    dropped = total("dropped")
    forged = {reason: n for reason, n in dropped.items() if reason in wire.FORGED_REASONS}
    return {"forged": forged, "retransmits": total("sent", "retransmits:"), "duplicates": total("duplicates"),
            "stale_dropped": dropped.get("stale", 0), "dropped": dropped,
            "safe_stops": total("recv", "safe_stops").get("", 0),
            "lost": total("recv", "lost:"), "rejoined": total("recv", "rejoined:"),
            "resyncs": total("sent", "resync:"), "impaired": total("impaired"),
            "applied": applied, "double_applied": None if applied is None else applied - decisions,
            # decentralized mode: the rovers' decisions on board, those taken on what had come after
            # --share-wait (by their age in decisions), and shares that came after their decision
            "decided_on_board": total("recv", "decided").get("", 0),
            "stale_decisions": total("recv", "stale_decisions").get("", 0), "stale_age": total("recv", "stale_age:"),
            "late_shares": total("recv", "late_shares").get("", 0),
            "held_for_down": total("recv", "held_for_down").get("", 0)}


def run_summary(episodes: EpisodeLog, stats: dict[str, Any], meta: dict[str, Any]) -> dict[str, Any]:
    """The run's summary, from the streamed episodes' counts and histograms (each episode's own line
    is in `episodes.path`): response-time percentiles and parts, the response histogram, throughput, drops."""
    decisions, wall_s, parts = episodes.decisions, episodes.wall_ms / 1e3, episodes.parts
    return {**meta,
            "episodes_done": len(episodes), "episodes_file": str(episodes.path) if episodes.path else None,
            "success_rate": episodes.successes / len(episodes) if len(episodes) else 0.0,
            "decisions": decisions, "wall_s": round(wall_s, 3),
            "decisions_per_s": round(decisions / wall_s, 1) if wall_s > 0 else 0.0,
            "response_us": parts["response_us"].summary(),
            "response_hist_us": parts["response_us"].to_dict(),
            "response_parts_us": {"policy": parts["policy_us"].summary(),
                                  "coordinator": parts["coord_us"].summary(),
                                  "rover": parts["rover_us"].summary(),
                                  "transport": parts["transport_us"].summary(),
                                  # one-way, each from its sender's send time to its receiver's decode
                                  "hop_vision": parts["vision_us"].summary(),
                                  "hop_report": parts["report_us"].summary(),
                                  "hop_cmd": parts["cmd_us"].summary(),
                                  "hop_act": parts["act_us"].summary()},
            "protocol": protocol_counts(stats, decisions),
            "dropped": {role: c.get("dropped", {}) for role, c in stats.items() if c.get("dropped")},
            "duplicates": {role: c.get("duplicates", {}) for role, c in stats.items() if c.get("duplicates")},
            "stats": stats}


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--policy", default="rainbow", help=f"a policy name ({', '.join(known_policies())}), a checkpoint "
                                                   "path, module:Class or file.py:Class (docs/policies.md)")
    p.add_argument("--episodes", type=positive_int, default=1, help="episodes to run, one map each")
    p.add_argument("--seed", type=non_negative_int, default=1000, help="episode k uses map and policy seed SEED + k")
    p.add_argument("--summary", type=Path, help="write the run summary (JSON) here")
    p.add_argument("--rejoin-timeout", type=positive_s, default=60.0,
                   help="seconds to wait for a rover (or recorder) that disappeared before stopping the run")
    add_run_args(p, ROLE, PRESETS)
    add_zenoh_args(p)
    p.set_defaults(func=run)


PROGRESS_EVERY_S = 0.1  # off the decision path: a crash is named at most this stale a decision


def write_progress(coord: "Coordinator", path: Path, done: EpisodeLog) -> None:
    """{episodes_done, episode, decision} into `path`."""
    st = coord.decision
    write_whole(path, json.dumps({"episodes_done": len(done), "episode": st.episode if st else None,
                                  "decision": st.did - st.did0 if st else None}))


def report_progress(coord: "Coordinator", path: Path, done: EpisodeLog) -> None:
    """`write_progress` every PROGRESS_EVERY_S, forever (a daemon thread)."""
    while True:
        write_progress(coord, path, done)
        time.sleep(PROGRESS_EVERY_S)


def write_whole(path: Path, text: str) -> None:
    """Write by rename, so a reader never sees half a file; each thread through its own temporary file
    (the progress thread and the last word may write at once)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{threading.get_ident()}.tmp")
    tmp.write_text(text)
    tmp.replace(path)


def register(sub: argparse._SubParsersAction) -> None:
    add_subcommand(sub, "coordinator", "run the coordinator process", __doc__, configure_parser)


def play_episodes(coord: "Coordinator", args: argparse.Namespace, sync: dict[str, Any], done: EpisodeLog) -> str:
    """Run the episodes still to play into `done`; a policy that fails stops them: its one-line
    reason (the policy, the decision, the error) is returned, '' when every episode ran."""
    for k in range(sync["episode"], args.episodes):
        resume = sync if sync["running"] and k == sync["episode"] else None
        try:
            done.add(coord.run_episode(k, args.seed + k, resume))
        except PolicyError as e:
            at = coord.decision.did - coord.decision.did0 if coord.decision is not None else 0
            return f"policy {args.policy} failed at episode {k}, decision {at}: {e}"
    return ""


def run(args: argparse.Namespace) -> int:
    coord: Coordinator | None = None  # set once the node is up; its presence callback and Shutdown read it

    def work(closing: ExitStack) -> None:
        nonlocal coord
        if args.episodes < 1:
            raise ValueError(f"--episodes {args.episodes} is invalid: must be >= 1")
        cfg = run_config(args.preset, args.rovers)
        on_board = args.fleet_mode == DECENTRALIZED
        served_policy.register()
        policy = None if on_board else load_policy(args.policy)
        if policy is not None:
            warm_up(policy, cfg, args.seed)
        expect = ["world"] + [rover_role(i) for i in range(cfg.n_rovers)] + (["recorder"] if args.expect_recorder else [])
        node = Node(args, ROLE, on_presence=lambda role, up: coord is not None and coord.on_presence(role, up))
        closing.callback(node.close)
        coord = Coordinator(node, cfg.n_rovers, policy, expect, not args.no_blender_sync, rto_of(args),
                            args.rejoin_timeout, args.policy_timeout or default_policy_timeout(cfg))
        closing.callback(setattr, coord, "finishing", True)  # its presence callback must not stop a run that ended
        node.announce()
        node.presence.wait_for(expect, args.start_timeout, ROLE)
        t0 = time.perf_counter()
        done = EpisodeLog(episodes_path(args.summary) if args.summary else None)
        closing.callback(done.close)
        sync = coord.sync(done)
        if sync["completed"] or sync["running"]:
            log.warning("taking over a run in progress: %d episodes done, %s", sync["completed"],
                        f"episode {sync['episode']} at decision {sync['pending']}" if sync["running"] else "none running")
        if args.summary:
            threading.Thread(target=report_progress, args=(coord, progress_path(args.summary), done), daemon=True,
                             name="progress").start()
        failure = play_episodes(coord, args, sync, done)
        if args.summary:
            write_progress(coord, progress_path(args.summary), done)  # the last word, whatever the thread's timing
        # it waits only as long as the answers take; after a failed policy the world is mid-episode and answers none
        stats = {} if failure else coord.finish([r for r in expect], timeout=15.0)
        coord.finishing = True
        overrides = coord.guard_overrides + sum(c.get("recv", {}).get("guard_overrides", 0) for c in stats.values())
        meta = {"prefix": node.keys.prefix, "preset": args.preset, "policy": args.policy, "n_rovers": cfg.n_rovers,
                "mode": args.fleet_mode, "seed": args.seed, "blender_sync": coord.blender_sync, "guard_overrides": overrides,
                "took_over": sync, "run_wall_s": round(time.perf_counter() - t0, 3)}
        summary = run_summary(done, stats, meta) | {"failure": failure}
        if args.summary:  # written whole (rename) before `exit`: the launcher reads its existence as the run's end
            write_whole(args.summary, json.dumps(summary, indent=1))
        r = summary["response_us"]
        print(f"{len(done)} episodes, success {summary['success_rate']:.0%}, {summary['decisions']} decisions, "
              f"{summary['decisions_per_s']:.0f} decisions/s, response p50 {r.get('p50')} us p99 {r.get('p99')} us",
              flush=True)
        for _ in range(3):  # re-sent: nothing answers an exit
            coord._control("exit")
            time.sleep(0.05)
        if failure:
            print(f"error: {failure}", file=sys.stderr, flush=True)
            return POLICY_FAILED

    def on_shutdown(s: Shutdown) -> int:
        if coord is not None and coord.lost:
            print(f"error: {', '.join(coord.lost)} disappeared during the run", file=sys.stderr)
            return 3
        log.info("shutting down on %s", s)
        return 130

    return run_process(ROLE, args.verbose, work, on_shutdown)


def main(argv: list[str] | None = None) -> int:
    return main_of("python -m coordinator.coordinator", __doc__, configure_parser, argv)


if __name__ == "__main__":
    sys.exit(main())
