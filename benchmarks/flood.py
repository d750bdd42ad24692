"""A flooding peer: its own process and Zenoh session beside a running fleet, putting messages on one
rover's keys (the ones rover i may put on under the ACL: obs, act, share, belief) at a fixed rate,
from the fleet's first applied decision until the run's `exit`, SIGTERM or `--seconds`.

What it puts, in turn on each key: bytes that are not msgpack, well-formed messages of the key's
kind claiming rover i for a decision far ahead, and replays of rover i's own first messages on that
key (stale by the time they come back). None may be applied; each is dropped by its receiver under a
reason it counts. At the end it prints one JSON object: what it sent, for how long, at what rate.

    python benchmarks/flood.py --connect tcp/127.0.0.1:7447 --prefix lunar/run1 --rover 0 --rate 50000
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import time
from pathlib import Path

import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from radio import wire  # noqa: E402

LEAVES = ("obs", "act", "share", "belief")  # the keys of rover i that rover i may put on (radio.acl)
BATCH_S = 0.001  # the flood is paced in batches of this length: rate * BATCH_S puts, then a sleep to the next


def forged(kind: str, rover: int) -> bytes:
    """A well-formed message of `kind` in rover i's name for a decision far past any the run reaches."""
    bodies = {"obs": {"rover": rover, "episode": 0, "t": 0, "turn": 0, "pos": [0, 0], "carrying": False,
                      "mine": [0, 0], "blender": [0, 0], "vision": bytes(405), "updated": [], "done": 0},
              "act": {"rover": rover, "action": 1, "policy_us": 5, "coord_us": 5, "rover_us": 5, "guard": False,
                      "report_ns": 5, "report_us": 5, "cmd_us": 5}}
    return wire.encode(kind, 10**9, bodies.get(kind, {"rover": rover}), wire.rover_role(rover))


def open_when_up(connect: str, wait_s: float) -> zenoh.Session:
    """A session to the fleet's endpoint, retried until the fleet listens there (it may start after us)."""
    conf = zenoh.Config()
    conf.insert_json5("connect/endpoints", json.dumps([connect]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    deadline = time.monotonic() + wait_s
    while True:
        try:
            return zenoh.open(conf)
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise SystemExit(f"error: nothing listens on {connect} after {wait_s:.0f} s") from None
            time.sleep(0.1)


class Flood:
    """The flooder's session, its publishers, and the fleet's progress it waits on."""

    def __init__(self, connect: str, prefix: str, rover: int, wait_s: float):
        self.session = open_when_up(connect, wait_s)
        self.keys, self.rover = wire.Keys(prefix), rover
        self.started, self.ended = threading.Event(), threading.Event()
        self.replays: dict[str, bytes] = {}
        keys = self.keys
        self.targets = [keys.rover(rover, leaf) for leaf in LEAVES]
        self.pubs = {k: self.session.declare_publisher(k) for k in self.targets}
        self._subs = [self.session.declare_subscriber(keys.event, lambda _s: self.started.set()),
                      self.session.declare_subscriber(keys.control, self._on_control),
                      self.session.declare_subscriber(keys.rover_inbox(rover), self._on_own,
                                                      allowed_origin=zenoh.Locality.REMOTE)]

    def _on_control(self, sample: zenoh.Sample) -> None:
        try:
            if wire.decode(sample.payload.to_bytes(), "control").body["op"] == "exit":
                self.ended.set()
        except wire.WireError:
            pass

    def _on_own(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if key in self.pubs and key not in self.replays:
            self.replays[key] = sample.payload.to_bytes()

    def messages(self) -> list[tuple[str, bytes]]:
        """One round of the flood: per key, garbage, a forgery and (once seen) a replay."""
        out = []
        for key in self.targets:
            kind = self.keys.kind_of(key)
            out += [(key, b"\xc1flood"), (key, forged(kind, self.rover))]
            if key in self.replays:
                out.append((key, self.replays[key]))
        return out

    def run(self, rate: float, seconds: float | None, wait_s: float) -> dict:
        deadline = time.monotonic() + wait_s
        while not self.started.wait(0.05):
            if self.ended.is_set() or time.monotonic() > deadline:
                raise SystemExit(f"error: no decision of the fleet under {self.keys.prefix} within {wait_s:.0f} s")
        per_batch, sent, t0 = max(1, round(rate * BATCH_S)), 0, time.perf_counter()
        round_, k = self.messages(), 0
        while not self.ended.is_set() and (seconds is None or time.perf_counter() - t0 < seconds):
            for _ in range(per_batch):
                key, data = round_[k % len(round_)]
                self.pubs[key].put(data)
                k += 1
            sent += per_batch
            if k >= 10_000:  # the replays seen since the last round join in
                round_, k = self.messages(), 0
            ahead = t0 + sent / rate - time.perf_counter()
            if ahead > 0:
                time.sleep(ahead)
        wall = time.perf_counter() - t0
        return {"sent": sent, "seconds": round(wall, 2), "rate": round(sent / wall), "target_rate": rate,
                "keys": self.targets, "replayed_keys": sorted(self.replays), "cpu_s": round(sum(os.times()[:2]), 2)}

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.session.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--connect", required=True, help="the fleet's endpoint, e.g. tcp/127.0.0.1:7447")
    ap.add_argument("--prefix", required=True, help="the run's key prefix, e.g. lunar/run1")
    ap.add_argument("--rover", type=int, default=0, help="whose keys to flood")
    ap.add_argument("--rate", type=float, default=50_000.0, help="messages per second")
    ap.add_argument("--seconds", type=float, help="stop after this long (default: at the run's exit)")
    ap.add_argument("--wait-s", type=float, default=120.0, help="how long to wait for the fleet's first decision")
    args = ap.parse_args()
    if args.rate <= 0 or args.rover < 0:
        raise SystemExit("error: --rate must be > 0 and --rover >= 0")
    flood = Flood(args.connect, args.prefix, args.rover, args.wait_s)
    signal.signal(signal.SIGTERM, lambda *_: flood.ended.set())  # the starter's stop: the JSON still comes
    try:
        print(json.dumps(flood.run(args.rate, args.seconds, args.wait_s)), flush=True)
    finally:
        flood.close()


if __name__ == "__main__":
    main()
