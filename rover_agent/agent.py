"""One rover's process (SPEC §6): it senses (its vision from the world), reports its
observation to the coordinator, and executes the commands addressed to it by
forwarding them to the world.

It moves only on a command that is the coordinator's, for this rover, and for a
decision inside the live window: within one cycle of the fleet (n_rovers decisions) of
the newest decision it has seen the state of — the coordinator cannot command a decision
whose state this rover has not been sent, and it is sent its state at least once a cycle
(after each of its own decisions). Visions take the same window. Anything outside it is
counted (`stale`, `out_of_window`) and dropped, and moves no state: an id from far in the
future cannot make it drop the real messages that follow. Inside the window a message
older than the newest is still taken (a report, a forwarded command not forwarded yet),
so that one forged id inside the window cannot make the real ones look stale either; the
world applies only the pending decision, once. A re-sent command is forwarded again (the
world applies it once). When its turn has come and no command follows within --hold-s,
or the coordinator's liveliness is gone, it holds position (safe stop), says so in
its log and counters, and re-sends its report until a command comes.

A restarted agent knows nothing: it takes no command before the world has re-sent
its vision. The world does so when it sees the agent's liveliness come back, and when the
agent asks (`hello`, every HELLO_S until a vision comes and, on board, the start of the episode
it is in): a token restarted before the router saw the old one go is its twin, and nobody is
told it came back.

In decentralized mode (`--fleet-mode decentralized`) there are no reports and no commands: the
rover passes every vision it is sent on to the other rovers (its share, `rover/<i>/share`), takes
theirs, runs the policy on board (`rover_agent.onboard`) and puts its act for its own turns itself
(and, for a policy that plans once a round, the round plan its turn made: `rover/<i>/plan`);
a re-sent vision of a decision it has decided is answered with its act again. It re-shares its
latest state when a rover comes back, so that a restarted rover learns the fleet again.

    python -m rover_agent.agent --rover 0 -e tcp/127.0.0.1:7447
"""
from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from collections import OrderedDict
from contextlib import ExitStack

import zenoh

from policies.base import default_policy_timeout, on_board_refusal, warm_up
from policies.registry import load_policy
from radio import timeline, wire
from radio.cli_types import non_negative_int, positive_s
from radio.lifecycle import POLICY_FAILED, Shutdown, add_subcommand, main_of, request_shutdown, run_process
from radio.reliability import Echo, Resender
from radio.run_flags import DECENTRALIZED, ROVER, add_run_args
from radio.session import Node, add_zenoh_args, receive
from radio.wire import DONE_RUNNING, Limits, WireError, rover_role
from worldsim.config import PRESETS
from worldsim.run import limits_of, run_config

from .onboard import Onboard

log = logging.getLogger("lunarfleet.rover")
COORDINATOR = "coordinator"
RESHARES = 3  # decentralized mode: how often a rover shares a decision's state again on its re-sent vision
BELIEF_PERIOD_S = 0.5  # decentralized mode: how often a rover shows the live view what it knows of the map


class RoverAgent:
    def __init__(self, node: Node, rover: int, limits: Limits, expect: list[str], hold_s: float):
        self.node, self.i, self.limits, self.expect, self.hold_s = node, rover, limits, expect, hold_s
        self.window = limits.n_rovers or 1  # one cycle: how far ahead of its known state a command may be
        self.keys, self.counters = node.keys, node.counters
        k = self.keys
        self.obs_key, self.act_key = k.obs(rover), k.act(rover)
        self.obs_pub, self.act_pub = node.publisher(self.obs_key), node.publisher(self.act_key)
        self.hello_key = k.hello(rover)
        self.hello_pub = node.publisher(self.hello_key)
        self._hello_at: float | None = None  # when it last asked for its state (None: not running yet)
        self.stats_pub = node.publisher(k.stats(node.role))
        # its own obs/act never come back (REMOTE); anything else on rover/<i>/* is checked by kind
        self.inbox = node.subscriber(k.rover_inbox(rover), allowed_origin=zenoh.Locality.REMOTE)
        self.control = node.session.declare_subscriber(k.control, self._on_control)
        self.decision = wire.NO_DECISION  # the newest decision whose state this rover has seen
        self.forwarded = wire.NO_DECISION  # the newest decision whose command was forwarded
        self.acts: OrderedDict[int, bytes] = OrderedDict()  # the acts of the commands forwarded last, by decision
        self._echo_obs, self._echo_act = Echo(node.echo_gap_s), Echo(node.echo_gap_s)
        self._lock = threading.Lock()
        self.awaiting: int | None = None  # a decision of this rover's turn, no command yet
        self.awaiting_since = 0.0
        self.holding = False
        self.policy_failed = ""  # the one line of a policy on board that failed
        # the rover's own request: its report, re-sent while its turn's command does not come
        self.resender = Resender(self.counters, "obs", initial_s=hold_s, min_s=min(0.05, hold_s), max_s=max(1.0, hold_s))
        node.presence.on_change = self._on_presence
        self.onboard: Onboard | None = None  # decentralized mode: the policy on board (`decide_on_board`)
        self._seen: set[str] = set()  # rovers whose liveliness came up once: a second time is a restart
        self.last_share = b""
        self._reshared: OrderedDict[int, int] = OrderedDict()  # recent decisions: how often each was shared again
        self._shared = wire.NO_DECISION  # the newest decision it shared (last_share's)
        threading.Thread(target=self._watchdog, name="hold", daemon=True).start()

    def decide_on_board(self, onboard: Onboard) -> None:
        """Decentralized mode: share every vision, take the others' shares and the episode
        starts, and let `onboard` decide this rover's turns."""
        k = self.keys
        self.onboard = onboard
        # a decision may go ahead without this rover's share (stale, after the wait), so its newest vision
        # can be older than in centralized mode, where the world re-sends it until it is reported: it is
        # at least its own last turn's, and every legitimate id lies within two cycles of that (an
        # episode may end before its next turn, and the next one begin)
        self.window *= 2
        self.share_key = k.share(self.i)
        self.share_pub = self.node.publisher(self.share_key)
        # read by a thread of its own from a ring (a blocking recv(), as the main loop reads its inbox):
        # measured faster than a Python callback subscriber on the decision path
        self.share_sub = self.node.subscriber(k.all_share, allowed_origin=zenoh.Locality.REMOTE)
        self.start_sub = self.node.session.declare_subscriber(k.start, self._on_start)
        self.history_sub = self.node.session.declare_subscriber(k.history, self._on_history)
        self.belief_pub = self.node.publisher(k.belief(self.i))
        self.plan_key = k.plan(self.i)
        self.plan_pub = self.node.publisher(self.plan_key)
        self.plan_sub = self.node.session.declare_subscriber(k.all_plan, self._on_plan,
                                                             allowed_origin=zenoh.Locality.REMOTE)
        threading.Thread(target=self._shares, name="shares", daemon=True).start()
        threading.Thread(target=self._beliefs, name="beliefs", daemon=True).start()

    def _beliefs(self) -> None:
        """What this rover knows of the map, for the live view: at most every BELIEF_PERIOD_S, off the decision path."""
        while not self.node.session.is_closed():
            time.sleep(BELIEF_PERIOD_S)
            try:
                self._put_belief()
            except zenoh.ZError:  # the session closed under it: the process is ending
                return

    def _put_belief(self) -> None:
        body = self.onboard.belief()
        if body is not None:
            self.belief_pub.put(wire.encode("belief", body["fed"], body, self.node.role))
            self.counters.sent[self.keys.belief(self.i)] += 1

    def _shares(self) -> None:
        """The other rovers' shares, in order, until the session closes."""
        while True:
            try:
                sample = receive(self.share_sub, self.node.spin_s)
            except zenoh.ZError:  # the session closed under it: the process is ending
                return
            self.on_share(str(sample.key_expr), sample.payload.to_bytes(), time.perf_counter_ns())

    def _on_start(self, sample: zenoh.Sample) -> None:
        msg = wire.receive_from(str(sample.key_expr), sample.payload.to_bytes(), "start", "world", self.counters,
                                self.limits)
        if not isinstance(msg, str):
            self.onboard.start(msg.body["episode"], msg.body["seed"], msg.body["did0"])

    def _on_history(self, sample: zenoh.Sample) -> None:
        self.on_history(str(sample.key_expr), sample.payload.to_bytes())

    def on_history(self, key: str, data: bytes) -> str:
        """The world's history of the running episode: this rover's, restarted mid-episode, replayed on board
        (the world puts it after the episode's start and before the vision, on the same session: in order)."""
        msg = wire.receive_from(key, data, "history", "world", self.counters, self.limits)
        if isinstance(msg, str):
            return msg
        if msg.body["for"] != self.node.role:
            return "not_mine"
        return self.onboard.history(msg.body)

    def on_share(self, key: str, data: bytes, t_in: int | None = None) -> str:
        """Another rover's share: checked (its key, body and sender name one rover, not this one;
        its decision inside the window) and handed to the policy on board."""
        msg = wire.receive_from_rover(key, data, "share", self.keys, self.limits, self.counters)
        if isinstance(msg, str):
            return msg
        j = msg.body["rover"]
        if j == self.i:  # a share in this rover's name that it did not send
            self.counters.drop(key, "wrong_sender", f"share of rover {j} sent by {msg.sender!r:.30}")
            return "wrong_sender"
        if self.decision != wire.NO_DECISION and msg.did > self.decision + self.window:
            self.counters.drop(key, "out_of_window", f"share for decision {msg.did}, {self.decision} is known")
            return "out_of_window"
        timeline.mark("share_in", msg.did, t_in)
        return self.onboard.on_state(j, msg.did, msg.ts, msg.body)

    def _on_plan(self, sample: zenoh.Sample) -> None:
        self.on_plan(str(sample.key_expr), sample.payload.to_bytes())

    def on_plan(self, key: str, data: bytes) -> str:
        """Another rover's round plan: checked as a share is, its values' count too, and handed to the policy
        on board."""
        msg = wire.receive_from_rover(key, data, "plan", self.keys, self.limits, self.counters)
        if isinstance(msg, str):
            return msg
        j = msg.body["rover"]
        if j == self.i:
            self.counters.drop(key, "wrong_sender", f"plan of rover {j} sent by {msg.sender!r:.30}")
            return "wrong_sender"
        if len(msg.body["q"]) != self.limits.n_rovers * wire.N_ACTIONS:
            self.counters.drop(key, "bad_size", f"{len(msg.body['q'])} values for {self.limits.n_rovers} rovers")
            return "bad_size"
        if self.decision != wire.NO_DECISION and msg.did > self.decision + self.window:
            self.counters.drop(key, "out_of_window", f"plan for decision {msg.did}, {self.decision} is known")
            return "out_of_window"
        return self.onboard.on_plan(j, msg.did, msg.body)

    def send_plan(self, did: int, body: dict) -> None:
        """The round plan this rover's turn made (`Onboard`'s SendPlan), to the fleet."""
        self.plan_pub.put(wire.encode("plan", did, body, self.node.role))
        self.counters.sent[self.plan_key] += 1

    def send_act(self, did: int, action: int, policy_us: int, onboard_us: int, guarded: bool, report_ns: int,
                 report_us: int) -> None:
        """The act of this rover's own decision (`Onboard`'s SendAct): no command crossed, so no rover
        nor command time."""
        self._put_act(did, action, policy_us, onboard_us, 0, guarded, report_ns, report_us, 0, 0, 0)

    def _put_act(self, did: int, action: int, policy_us: int, coord_us: int, rover_us: int, guard: bool,
                 report_ns: int, report_us: int, cmd_us: int, cmd_try: int, vision_try: int) -> None:
        """The act of decision `did`, kept for re-sends and put: one body whether the rover forwards
        the coordinator's command (echoing its send numbers) or decided on board."""
        body = {"rover": self.i, "action": action, "policy_us": policy_us, "coord_us": coord_us, "rover_us": rover_us,
                "guard": guard, "report_ns": report_ns, "report_us": report_us, "cmd_us": cmd_us, "cmd_try": cmd_try,
                "vision_try": vision_try}
        act = self.acts[did] = wire.encode("act", did, body, self.node.role)
        while len(self.acts) > 2 * self.window + 2:  # older ones are outside the window: stale anyway
            self.acts.popitem(last=False)
        self.forwarded = max(self.forwarded, did)
        self._echo_act.due(did)
        timeline.mark("act_put", did)
        self.act_pub.put(act)
        self.counters.sent[self.act_key] += 1

    def on_board_failure(self, line: str) -> None:
        """The policy on board failed: one line, and this rover stops with POLICY_FAILED (the run with it)."""
        print(f"error: {line}", file=sys.stderr, flush=True)
        log.error("%s", line)
        self.policy_failed = line
        request_shutdown()

    def _on_control(self, sample: zenoh.Sample) -> None:
        msg = wire.receive_from(str(sample.key_expr), sample.payload.to_bytes(), "control", COORDINATOR, self.counters)
        if isinstance(msg, str):
            return
        if msg.body["op"] == "finish":
            if self.onboard is not None:
                self._put_belief()  # the last of what it knew, before its counters
            self.stats_pub.put(wire.finish_answer(msg, self.node.role, self.counters.snapshot()))
        elif msg.body["op"] == "exit":
            request_shutdown()

    def _on_presence(self, role: str, alive: bool) -> None:
        if self.onboard is not None and role.startswith("rover/"):
            self.onboard.presence(int(role.split("/")[1]), alive)
            if alive and role in self._seen and self.last_share:
                self.share_pub.put(self.last_share)  # a restarted rover learns this one's state again
                self.counters.sent["resync:share"] += 1
                # and the re-sent visions that follow are shared again anew: the re-shares spent while it
                # was down reached nobody, so a lost share here would have left its turn stale
                self._reshared.clear()
            self._seen.add(role)
        if role == COORDINATOR and self.onboard is None:
            self.resender.hold(not alive)
            if not alive:
                self._hold("the coordinator's liveliness is gone")

    def _unsynced(self) -> bool:
        return self.decision == wire.NO_DECISION or (self.onboard is not None and self.onboard.needs_start())

    def _hold(self, why: str) -> None:
        with self._lock:
            if self.holding:
                return
            self.holding = True
        self.counters.recv["safe_stops"] += 1
        log.warning("rover %d: safe stop, holding position: %s", self.i, why)

    def _watchdog(self) -> None:
        while True:
            time.sleep(min(self.hold_s / 4, 0.05))
            with self._lock:
                late = self.awaiting is not None and time.monotonic() - self.awaiting_since > self.hold_s
                awaiting = self.awaiting
            if late:
                self._hold(f"no command for decision {awaiting} within {self.hold_s:.2f} s")
            self._ask_for_state()

    def _ask_for_state(self) -> None:
        """Unsynced (no vision from the world yet; on board, states of an episode whose start it lacks): say
        `hello` every HELLO_S, so the world re-sends them (on board, the episode's start and history too)."""
        now = time.monotonic()
        if self._hello_at is None or now - self._hello_at < wire.HELLO_S or not self._unsynced():
            return
        self._hello_at = now
        try:
            self.hello_pub.put(wire.encode("hello", wire.NO_DECISION, {"rover": self.i}, self.node.role))
        except zenoh.ZError:  # the session closed under it: the process is ending
            return
        self.counters.sent[self.hello_key] += 1

    def _resume(self) -> None:
        with self._lock:
            was, self.holding = self.holding, False
        if was:
            log.info("rover %d: commands again, safe stop over", self.i)

    def run(self, start_timeout: float) -> None:
        self.node.presence.wait_for(self.expect, start_timeout, self.node.role)
        self._hello_at = time.monotonic() - wire.HELLO_S  # every subscriber is up: ask at once
        while True:
            sample = receive(self.inbox, self.node.spin_s)
            self.on_inbox(str(sample.key_expr), sample.payload.to_bytes())

    def on_inbox(self, key: str, data: bytes) -> str:
        """One message on this rover's keys: a vision or a command, checked; returns what happened."""
        t0, t_ns = time.perf_counter_ns(), time.time_ns()
        leaf = key.rsplit("/", 1)[-1]
        if leaf not in ("vision", "cmd") or (leaf == "cmd" and self.onboard is not None):
            self.counters.drop(key, "wrong_key", "a rover only takes vision and cmd (on board: vision only)")
            return "wrong_key"
        try:
            msg = wire.decode(data, leaf, self.limits)
        except WireError as e:
            self.counters.drop(key, e)
            return e.reason
        self.counters.recv[leaf] += 1
        if msg.body["rover"] != self.i:
            self.counters.drop(key, "rover_mismatch", f"body says rover {msg.body['rover']}")
            return "rover_mismatch"
        timeline.mark(f"{leaf}_in", msg.did, t0)
        return self.on_vision(key, msg) if leaf == "vision" else self.on_cmd(key, msg, t0, t_ns)

    def on_vision(self, key: str, msg: wire.Msg) -> str:
        b, counters = msg.body, self.counters
        if msg.sender != "world":
            counters.drop(key, "not_the_world", f"vision from {msg.sender!r:.30}")
            return "not_the_world"
        synced = self.decision != wire.NO_DECISION
        if synced and msg.did < self.decision - self.window:
            counters.drop(key, "stale", f"vision for decision {msg.did} after {self.decision}")
            return "stale"
        if synced and msg.did > self.decision + self.window:
            counters.drop(key, "out_of_window", f"vision for decision {msg.did}, {self.decision} is known")
            return "out_of_window"
        outcome = "reported"
        if msg.did <= self.decision:
            counters.duplicates["vision"] += 1  # the world re-sent it: report again (once per copy burst)
            outcome = "duplicate"
        self.decision = max(self.decision, msg.did)
        if self.onboard is not None:
            return self._share(msg, outcome)
        data = wire.encode("obs", msg.did, b, self.node.role)
        if self._echo_obs.due(msg.did):
            timeline.mark("obs_put", msg.did)
            self.obs_pub.put(data)
            counters.sent[self.obs_key] += 1
        with self._lock:
            if b["done"] == DONE_RUNNING and b["turn"] == self.i and msg.did > self.forwarded:
                if self.awaiting != msg.did:
                    self.awaiting, self.awaiting_since = msg.did, time.monotonic()
                    self.resender.arm(msg.did, lambda _k: self.obs_pub.put(data))
            elif self.awaiting is not None and msg.did > self.awaiting:
                self.awaiting = None  # the decision it waited for is past
                self.resender.clear()
        return outcome

    def _share(self, msg: wire.Msg, outcome: str) -> str:
        """Decentralized mode: pass the vision on to the fleet (where it changed: the others wait
        for those), answer a re-sent vision of a decision decided already with its act again, hand
        the rest to the policy on board. Not every re-sent vision is shared again: the world re-sends
        every vision of a decision until its act comes, and at a slow turn (the first round plan on
        large64) each re-send re-shared to every rover made 64 x 63 messages a time, which starved the
        turn (23 s, past the policy timeout). So a re-sent vision is shared again at most
        RESHARES times per decision (the world re-sends the decision before's with the pending one's, so
        two decisions' counts are live at once): a share lost that many times and once more leaves the
        decision stale (under 10% loss, once in 10^RESHARES+1 needed shares)."""
        again = outcome == "duplicate"
        n = self._reshared.get(msg.did, 0)
        if (self.i in msg.body["updated"] and not (again and n >= RESHARES)
                and self._echo_obs.due(msg.did)):  # else its state is known: unchanged
            if again:
                self._reshared[msg.did] = n + 1
                while len(self._reshared) > 4:
                    self._reshared.popitem(last=False)
            data = wire.encode("share", msg.did, msg.body, self.node.role)
            timeline.mark("share_put", msg.did)
            self.share_pub.put(data)
            self.counters.sent[self.share_key] += 1
            if msg.did >= self._shared:
                self._shared, self.last_share = msg.did, data
        if msg.did in self.acts:
            if self._echo_act.due(msg.did):
                self.act_pub.put(self.acts[msg.did])
                self.counters.sent["retransmits:act-on-vision"] += 1
            return "duplicate"
        self.onboard.on_state(self.i, msg.did, msg.ts, msg.body)
        return outcome

    def on_cmd(self, key: str, msg: wire.Msg, t0: int, t_ns: int) -> str:
        b, counters = msg.body, self.counters
        if msg.sender != COORDINATOR:
            counters.drop(key, "not_the_coordinator", f"command from {msg.sender!r:.30}")
            return "not_the_coordinator"
        if self.decision == wire.NO_DECISION:
            counters.drop(key, "unsynced", f"command for decision {msg.did} before any state from the world")
            return "unsynced"
        if msg.did in self.acts:
            counters.duplicates["cmd"] += 1  # the coordinator re-sent it: its act may be lost, forward again
            if self._echo_act.due(msg.did):  # naming the sends it answers now
                self.act_pub.put(wire.resent(self.acts[msg.did], cmd_try=b["try"], vision_try=b["vision_try"]))
                counters.sent[self.act_key] += 1
            return "duplicate"
        if msg.did < self.decision - self.window:
            counters.drop(key, "stale", f"command for decision {msg.did}; decision {self.decision} is known")
            return "stale"
        if msg.did >= self.decision + self.window:
            counters.drop(key, "out_of_window", f"command for decision {msg.did}; decision {self.decision} is known")
            return "out_of_window"
        self._put_act(msg.did, b["action"], b["policy_us"], b["coord_us"], (time.perf_counter_ns() - t0) // 1000,
                      b["guard"], b["report_ns"], b["report_us"], max(0, t_ns - msg.ts) // 1000, b["try"], b["vision_try"])
        # a report re-sent after the command went out is answered by a re-sent, numbered command, so the
        # command's first send, after a re-send of ours, says that re-send was (nearly always) spurious:
        # where it was the first report that got lost, a timer made too patient costs nothing, as the
        # world's re-sent vision repairs that loss too; a re-sent command may answer either: Karn's rule
        self.resender.answered(msg.did, 0 if b["try"] == 0 else None)
        with self._lock:
            if self.awaiting is not None and self.awaiting <= msg.did:
                self.awaiting = None
        self._resume()
        return "forwarded"


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rover", type=non_negative_int, required=True, help="this rover's id (0-based)")
    add_run_args(p, ROVER, PRESETS)
    p.add_argument("--policy", default="rainbow-e2e",
                   help="decentralized mode: the policy this rover runs on board (a name, checkpoint or module:Class; "
                        "one that needs the full map is refused)")
    p.add_argument("--hold-s", type=positive_s, default=0.5,
                   help="safe stop (hold position, say so, re-send the report) after this long without the command "
                        "of this rover's turn")
    add_zenoh_args(p)
    p.set_defaults(func=run)


def register(sub: argparse._SubParsersAction) -> None:
    add_subcommand(sub, "rover", "run one rover agent process", __doc__, configure_parser)


def run(args: argparse.Namespace) -> int:
    def work(closing: ExitStack) -> None:
        cfg = run_config(args.preset, args.rovers)
        if not 0 <= args.rover < cfg.n_rovers:
            raise ValueError(f"--rover {args.rover} is invalid: the run has rovers 0..{cfg.n_rovers - 1}")
        node = Node(args, rover_role(args.rover))
        closing.callback(node.close)
        expect = ["world", "coordinator"] + (["recorder"] if args.expect_recorder else [])
        if args.hold_s <= 0:
            raise ValueError(f"--hold-s {args.hold_s} is invalid: must be > 0")
        nonlocal agent
        agent = RoverAgent(node, args.rover, limits_of(cfg), expect, args.hold_s)
        if args.fleet_mode == DECENTRALIZED:
            policy = load_policy(args.policy)
            refusal = on_board_refusal(policy, args.policy)
            if refusal:
                raise ValueError(refusal)
            # a policy that plans once a round: rover 0's turn starts every round while nothing is lost, so rover 0
            # alone warms its planner up; the others take its plans and would hold the planner's compiled kernels
            # (numba, ~60 MiB a rover) for nothing; a lost plan makes one there, its first slower by the import
            if args.rover == 0 or not callable(getattr(policy, "starts_round", None)):
                warm_up(policy, cfg, 0)
            agent.decide_on_board(Onboard(args.rover, cfg, policy, node.counters, agent.send_act,
                                          agent.on_board_failure, args.share_wait, not args.no_blender_sync,
                                          args.policy_timeout or default_policy_timeout(cfg), agent.send_plan))
        node.announce()
        print(f"READY {node.role}", flush=True)  # the launcher starts the next rover (`Launch.start_rovers`)
        agent.run(args.start_timeout)

    def on_shutdown(s: Shutdown) -> int:
        return POLICY_FAILED if agent is not None and agent.policy_failed else 0

    agent: RoverAgent | None = None
    return run_process(rover_role(args.rover), args.verbose, work, on_shutdown)


def main(argv: list[str] | None = None) -> int:
    return main_of("python -m rover_agent.agent", __doc__, configure_parser, argv)


if __name__ == "__main__":
    sys.exit(main())
