"""A bare relay of the fleet's hops: processes that only forward one message over Zenoh, the yardstick
a fleet's response time is read against (benchmarks/bench_fleet.py).

The origin (the world's place) puts a message on key 0; forwarder k (a rover's or the coordinator's
place) takes key k and puts it on key k+1; the origin takes the last key and sends the next message at
once (decisions back to back). Sessions, subscribers and publishers are the fleet's own: the shipped
peer config (the origin listening, the others connecting, gossip for direct links), ring-channel
subscribers read with a blocking recv(), publishers with the wire's encoding. What a fleet adds on
top is its own work: decoding and checking, assembling, the policy, the other puts of a decision.

    python -m benchmarks.relay 4            # world -> rover -> coordinator -> rover -> world
    python -m benchmarks.relay 3            # world -> rover j -> rover k -> world
    python -m benchmarks.relay forward ENDPOINT KEY_IN KEY_OUT   # one forwarder (started by the relay)
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from radio.session import RING_CAPACITY, build_config, open_session  # noqa: E402
from radio import wire  # noqa: E402
from radio.wire import ZENOH_ENCODING  # noqa: E402

STOP = b"stop"
PAYLOAD_BYTES = 200  # about a vision, report, command or act on the wire (msgpack envelope, 9x9 vision)


def session(listen: list[str], connect: list[str]) -> zenoh.Session:
    """A session as the fleet's processes open theirs (radio.session, the shipped peer config)."""
    flags = argparse.Namespace(mode=None, config=None, listen=listen, connect=connect, cfg=[],
                               no_multicast_scouting=False, tls_certs=None)
    return open_session(build_config(flags), "relay")


def ring(s: zenoh.Session, key: str) -> zenoh.Subscriber:
    return s.declare_subscriber(key, zenoh.handlers.RingChannel(RING_CAPACITY))


def publisher(s: zenoh.Session, key: str) -> zenoh.Publisher:
    return s.declare_publisher(key, encoding=zenoh.Encoding(ZENOH_ENCODING))


def forward(endpoint: str, key_in: str, key_out: str, decode: str = "") -> None:
    """One hop's process: every message on key_in put on key_out, until STOP; as it came, or with
    `decode` ("wire") decoded, checked and encoded again as a fleet's process does."""
    s = session([], [endpoint])
    sub, pub = ring(s, key_in), publisher(s, key_out)
    print("ready", flush=True)
    while True:
        data = sub.recv().payload.to_bytes()
        if decode and data != STOP:
            msg = wire.decode(data, "vision")
            data = wire.encode("vision", msg.did, msg.body, "relay")
        pub.put(data)
        if data == STOP:
            break
    s.close()


def vision_message() -> bytes:
    """A real vision on the wire (530 bytes: the paper world's 9x9 window), for relays that decode."""
    from worldsim.engine import World
    from worldsim.run import run_config
    w = World.from_seed(run_config("paper"), 1000)
    body = {"rover": 0, "episode": 0, "t": 0, "turn": 1, "pos": w.positions[0].tolist(), "carrying": False,
            "mine": w.map.mines[0].tolist(), "blender": w.map.blender.tolist(), "vision": w.vision(0).tobytes(),
            "updated": [0], "done": wire.DONE_RUNNING}
    return wire.encode("vision", 0, body, "world")


def _prime(pub: zenoh.Publisher, sub: zenoh.Subscriber, data: bytes, timeout_s: float = 20.0) -> None:
    """Put until a message comes back round (every forwarder's routes exist), then drain."""
    deadline = time.monotonic() + timeout_s
    while sub.try_recv() is None:
        if time.monotonic() > deadline:
            raise RuntimeError("the relay never came back round")
        pub.put(data)
        time.sleep(0.02)
    time.sleep(0.3)
    while sub.try_recv() is not None:
        pass


def relay(hops: int, messages: int = 2000, payload: int = PAYLOAD_BYTES, listeners: int = 0, busy: int = 0,
          gap_us: float = 0.0, decode: bool = False) -> dict:
    """Round trips of one message through `hops` - 1 forwarding processes, in us; `listeners` more
    processes subscribe to every key and read it (what a recorder or a viewer adds to each put);
    `busy` more processes spin on the CPU meanwhile (what computing beside the hops takes from them);
    the origin idles `gap_us` before each message, uncounted (a fleet's process sleeps about a
    decision between its messages, and on a VM a long sleep wakes slowly); with `decode`, a real
    vision that every forwarder decodes, checks and encodes again (the fleet's wire work per hop)."""
    from tests.fleet_helpers import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = [f"bench/relay/{endpoint.rsplit(':', 1)[1]}/{k}" for k in range(hops)]
    s = session([endpoint], [])
    procs = [_start([keys[k], keys[k + 1]] + (["wire"] if decode else []), endpoint) for k in range(hops - 1)]
    procs += [_start(["listen", keys[0].rsplit("/", 1)[0] + "/*"], endpoint) for _ in range(listeners)]
    spinners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(busy)]
    try:
        pub, sub = publisher(s, keys[0]), ring(s, keys[-1])
        data = vision_message() if decode else bytes(payload)
        _prime(pub, sub, data)
        out = np.empty(messages)
        for i in range(messages):
            if gap_us:
                time.sleep(gap_us / 1e6)
            t = time.perf_counter_ns()
            pub.put(data)
            sub.recv()
            out[i] = (time.perf_counter_ns() - t) / 1000
        pub.put(STOP)
    finally:
        for p in spinners:
            p.kill()
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
        s.close()
    q = np.percentile(out, [50, 90, 99])
    return {"hops": hops, "messages": messages, "payload_bytes": len(data), "decode": decode, "listeners": listeners, "busy": busy, "gap_us": gap_us,
            "p50_us": round(float(q[0]), 1), "p90_us": round(float(q[1]), 1), "p99_us": round(float(q[2]), 1),
            "decisions_per_s": round(float(messages / (out.sum() / 1e6)), 1)}


def _start(role_args: list[str], endpoint: str) -> subprocess.Popen:
    """A forwarder (KEY_IN KEY_OUT) or a listener (listen KEY_EXPR), once its subscriber is declared."""
    cmd = ["listen", endpoint, role_args[1]] if role_args[0] == "listen" else ["forward", endpoint, *role_args]
    p = subprocess.Popen([sys.executable, "-m", "benchmarks.relay", *cmd], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    if p.stdout.readline().strip() != "ready":
        raise RuntimeError(f"relay process {cmd} did not start")
    return p


def listen(endpoint: str, key_expr: str) -> None:
    """A subscriber to every hop's key that reads each message and does nothing with it, until STOP."""
    s = session([], [endpoint])
    sub = ring(s, key_expr)
    print("ready", flush=True)
    while sub.recv().payload.to_bytes() != STOP:
        pass
    s.close()


def main() -> None:
    if sys.argv[1:2] == ["forward"]:
        return forward(*sys.argv[2:6])
    if sys.argv[1:2] == ["listen"]:
        return listen(*sys.argv[2:4])
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("hops", type=int)
    p.add_argument("--messages", type=int, default=2000)
    p.add_argument("--payload", type=int, default=PAYLOAD_BYTES)
    p.add_argument("--listeners", type=int, default=0)
    p.add_argument("--busy", type=int, default=0)
    p.add_argument("--gap-us", type=float, default=0.0)
    p.add_argument("--decode", action="store_true")
    a = p.parse_args()
    print(relay(a.hops, a.messages, a.payload, a.listeners, a.busy, a.gap_us, a.decode))


if __name__ == "__main__":
    main()
