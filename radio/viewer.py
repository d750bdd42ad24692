"""The live viewer: a run served over Foxglove's WebSocket protocol while it happens
(`lunarfleet launch --live [HOST:]PORT` starts it; `lunarfleet replay FILE --live` serves a recording).

Its own process with its own Zenoh session, subscribed to the run's keys (`radio.wire`) like the
recorder, and invisible to the fleet: it declares no liveliness token, sends nothing on the
radio, and runs at a lower CPU priority: no fleet process ever waits for it. What it serves
is `radio.foxglove_channels` (/map, /scene, /decision, /values, /response, /events), scenes at most
--scene-hz a second (a screen's pace, not the fleet's 500 decisions/s); a client that reads
too slowly loses the oldest frames (the server's per-client backlog, --backlog), never the
fleet's time. A client that subscribes to /map late gets the running episode's grid and last
scene at once. It leaves --linger-s after the coordinator's `exit`.

    python -m radio.viewer 8765 -e tcp/127.0.0.1:7447 --prefix lunar/demo
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from contextlib import ExitStack

import zenoh

from . import wire
from .cli_types import non_negative_float, non_negative_s, parse_address, positive_int
from .lifecycle import add_subcommand, main_of, run_process
from .live_server import SCENE_HZ, LiveServer, serve
from .session import Node, SessionError, add_zenoh_args

ROLE = "viewer"


class Viewer:
    def __init__(self, node: Node, server: LiveServer):
        self.node, self.server, self.keys = node, server, node.keys
        self.sub = node.subscriber(self.keys.everything, capacity=1 << 16)
        self.live = node.session.liveliness().declare_subscriber(self.keys.all_alive, self._liveliness, history=True)

    def _liveliness(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        body = {"key": key, "alive": sample.kind == zenoh.SampleKind.PUT}
        self.server.feed(key, wire.encode("liveliness", wire.NO_DECISION, body, ROLE))

    def run(self, linger_s: float) -> None:
        deadline = None
        while deadline is None or time.monotonic() < deadline:
            sample = self.sub.recv() if deadline is None else self.sub.try_recv()
            if sample is None:
                time.sleep(0.01)
                continue
            key, data = str(sample.key_expr), sample.payload.to_bytes()
            self.server.feed(key, data)
            if key == self.keys.control and self._is_exit(key, data):
                deadline = time.monotonic() + linger_s

    def _is_exit(self, key: str, data: bytes) -> bool:
        """The coordinator's `exit`, checked like every control message (a forged one is counted, not obeyed)."""
        msg = wire.receive_from(key, data, "control", "coordinator", self.node.counters)
        return not isinstance(msg, str) and msg.body["op"] == "exit"


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("address", metavar="[HOST:]PORT", help="where to serve Foxglove's WebSocket protocol "
                                                          "(HOST default 127.0.0.1; the app's default port is 8765)")
    p.add_argument("--backlog", type=positive_int, default=256, help="frames queued per client before its oldest are dropped")
    p.add_argument("--scene-hz", type=non_negative_float, default=SCENE_HZ,
                   help="most scenes per second (0: one per decision; the other channels carry every decision)")
    p.add_argument("--linger-s", type=non_negative_s, default=1.0, help="keep serving this long after the run's exit")
    p.add_argument("--wait-for-client", action="store_true",
                   help="say READY (and so let `launch --live-wait` start the run) only once a client has subscribed")
    p.add_argument("--nice", type=int, default=10, help="lower the viewer's CPU priority by this much: the fleet first")
    add_zenoh_args(p, decision_loop=False)
    p.set_defaults(func=run)


def register(sub: argparse._SubParsersAction) -> None:
    add_subcommand(sub, "view", "serve a running fleet live to the Foxglove app (WebSocket)", __doc__,
                   configure_parser)


def run(args: argparse.Namespace) -> int:
    def work(closing: ExitStack) -> None:
        parse_address(args.address)
        if args.nice > 0:
            os.nice(args.nice)
        node = Node(args, ROLE)
        closing.callback(node.close)
        server = serve(args.address, node.keys, args.backlog, args.scene_hz or None)
        closing.callback(server.close)
        viewer = Viewer(node, server)
        if args.wait_for_client:  # the run starts once someone watches (READY is what the launcher waits for)
            print(f"SERVING {server.url}: waiting for a Foxglove client", flush=True)
            server.subscribed.wait()
        print(f"READY {ROLE} {server.url}", flush=True)
        viewer.run(args.linger_s)

    return run_process(ROLE, args.verbose, work, errors=(SessionError, ValueError, OSError))


def main(argv: list[str] | None = None) -> int:
    return main_of("python -m radio.viewer", __doc__, configure_parser, argv)


if __name__ == "__main__":
    sys.exit(main())
