"""One rover's process (SPEC §6): it senses (its vision from the world), reports its
observation to the coordinator, and executes the commands addressed to it by
forwarding them to the world. With no command it does nothing, i.e. it holds its
position (safe stop); a silence longer than --hold-s during an episode is logged.

One blocking recv() loop on the rover's own keys (vision and cmd) keeps the hot path
to a decode, a check and a put per message.

    python -m rover_agent.agent --rover 0 -e tcp/127.0.0.1:7447
"""
from __future__ import annotations

import argparse
import logging
import sys
import threading
import time

import zenoh

from worldsim import wire
from worldsim.server import add_run_args, limits_of, run_config
from worldsim.wire import DONE_RUNNING, Limits, WireError, rover_role
from worldsim.zenoh_session import (Node, SessionError, Shutdown, add_zenoh_args, install_shutdown_handlers,
                                    request_shutdown, setup_logging)

log = logging.getLogger("lunarfleet.rover")


class RoverAgent:
    def __init__(self, node: Node, rover: int, limits: Limits, expect: list[str], hold_s: float):
        self.node, self.i, self.limits, self.expect, self.hold_s = node, rover, limits, expect, hold_s
        self.keys, self.counters = node.keys, node.counters
        k = self.keys
        self.obs_key, self.act_key = k.obs(rover), k.act(rover)
        self.obs_pub, self.act_pub = node.publisher(self.obs_key), node.publisher(self.act_key)
        self.stats_pub = node.publisher(k.stats(node.role))
        # its own obs/act never come back (REMOTE); anything else on rover/<i>/* is checked by kind
        self.inbox = node.subscriber(k.rover_inbox(rover), allowed_origin=zenoh.Locality.REMOTE)
        self.control = node.session.declare_subscriber(k.control, self._on_control)
        self.last_vision = self.last_cmd = wire.NO_DECISION
        self.active = False
        self.last_heard = time.monotonic()
        threading.Thread(target=self._watchdog, name="hold", daemon=True).start()

    def _on_control(self, sample: zenoh.Sample) -> None:
        try:
            msg = wire.decode(sample.payload.to_bytes(), "control")
        except WireError as e:
            self.counters.drop(str(sample.key_expr), e)
            return
        self.counters.recv["control"] += 1
        if msg.body["op"] == "finish":
            self.stats_pub.put(wire.encode("stats", wire.NO_DECISION,
                                           {"role": self.node.role, "counters": self.counters.snapshot()},
                                           self.node.role))
        elif msg.body["op"] == "exit":
            request_shutdown()

    def _watchdog(self) -> None:
        holding = False
        while True:
            time.sleep(self.hold_s / 2)
            silent = self.active and time.monotonic() - self.last_heard > self.hold_s
            if silent and not holding:
                self.counters.recv["holds"] += 1
                log.warning("rover %d: no command for %.1f s: holding position", self.i, self.hold_s)
            holding = silent

    def run(self, start_timeout: float) -> None:
        self.node.presence.wait_for(self.expect, start_timeout, self.node.role)
        i, counters, limits = self.i, self.counters, self.limits
        while True:
            sample = self.inbox.recv()
            t0 = time.perf_counter_ns()
            key = str(sample.key_expr)
            leaf = key.rsplit("/", 1)[-1]
            if leaf not in ("vision", "cmd"):
                counters.drop(key, "wrong_key", "a rover only takes vision and cmd")
                continue
            try:
                msg = wire.decode(sample.payload.to_bytes(), leaf, limits)
            except WireError as e:
                counters.drop(key, e)
                continue
            counters.recv[leaf] += 1
            b = msg.body
            if b["rover"] != i:
                counters.drop(key, "rover_mismatch", f"body says rover {b['rover']}")
                continue
            self.last_heard = time.monotonic()
            if leaf == "vision":
                if msg.did < self.last_vision:
                    counters.drop(key, "stale", f"vision for decision {msg.did} after {self.last_vision}")
                    continue
                if msg.did == self.last_vision:
                    counters.duplicates["vision"] += 1  # the world re-sent it: report again
                self.last_vision = msg.did
                self.active = b["done"] == DONE_RUNNING
                self.obs_pub.put(wire.encode("obs", msg.did, b, self.node.role))
                counters.sent[self.obs_key] += 1
            else:
                if msg.did < self.last_cmd:
                    counters.drop(key, "stale", f"command for decision {msg.did} after {self.last_cmd}")
                    continue
                if msg.did == self.last_cmd:
                    counters.duplicates["cmd"] += 1  # the coordinator re-sent it: forward again
                self.last_cmd = msg.did
                body = {"rover": i, "action": b["action"], "policy_us": b["policy_us"], "coord_us": b["coord_us"],
                        "rover_us": (time.perf_counter_ns() - t0) // 1000, "guard": b["guard"]}
                self.act_pub.put(wire.encode("act", msg.did, body, self.node.role))
                counters.sent[self.act_key] += 1


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rover", type=int, required=True, help="this rover's id (0-based)")
    add_run_args(p)
    p.add_argument("--hold-s", type=float, default=5.0, help="log a safe stop after this long without a message")
    add_zenoh_args(p)
    p.set_defaults(func=run)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("rover", help="run one rover agent process", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    configure_parser(p)


def run(args: argparse.Namespace) -> int:
    setup_logging(args.verbose)
    install_shutdown_handlers()
    node = None
    try:
        cfg = run_config(args.preset, args.rovers)
        if not 0 <= args.rover < cfg.n_rovers:
            raise ValueError(f"--rover {args.rover} is invalid: the run has rovers 0..{cfg.n_rovers - 1}")
        role = rover_role(args.rover)
        node = Node(args, role)
        expect = ["world", "coordinator"] + (["recorder"] if args.expect_recorder else [])
        agent = RoverAgent(node, args.rover, limits_of(cfg), expect, args.hold_s)
        node.announce()
        agent.run(args.start_timeout)
    except (SessionError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except Shutdown as s:
        log.info("rover %d shutting down on %s", args.rover, s)
    finally:
        if node is not None:
            node.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m rover_agent.agent", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    configure_parser(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
