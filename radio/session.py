"""Zenoh session setup for every fleet process: the flags Zenoh's own tools take, the
shipped JSON5 configs, clear errors at start, liveliness, and a clean close.

Flags (as in zenoh's examples): -m/--mode, -e/--connect, -l/--listen, -c/--config,
--cfg KEY:VALUE (VALUE is JSON5), --no-multicast-scouting. Without -c, the shipped
config for the mode is used (`zenoh_configs/{peer,client,router}.json5`); `-c NAME`
also accepts those names. The router process is `radio.router` (`lunarfleet router`).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path

import json5
import zenoh

from .cli_types import non_negative_us, positive_int
from .impairment import NO_IMPAIRMENT, DelayLine, ImpairedPublisher, ImpairmentConfig, ImpairmentError, LinkChannel
from .reliability import ECHO_GAP_S
from .wire import ZENOH_ENCODING, Counters, Keys, default_prefix

CONFIG_DIR = Path(__file__).with_name("zenoh_configs")
SHIPPED = {"peer": "peer.json5", "client": "client.json5", "router": "router.json5",
           "acl_peer": "acl_peer.json5", "acl_router": "acl_router.json5",
           "tls_router": "tls_router.json5", "tls_client": "tls_client.json5"}
TLS_KEY = "transport/link/tls/"
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"  # the world server's (or router's) listen endpoint by default
POLICY_ENDPOINT = "tcp/127.0.0.1:7460"  # where `lunarfleet serve-policy` listens, and `--policy zenoh:KEY` connects
RING_CAPACITY = 8192  # samples a subscriber buffers before dropping the oldest

log = logging.getLogger("lunarfleet.zenoh")


class SessionError(RuntimeError):
    """A Zenoh config or connection problem at start; the message says what to fix."""


def add_zenoh_args(p: argparse.ArgumentParser, decision_loop: bool = True) -> None:
    """Zenoh's own flags and the run's key prefix; `decision_loop` adds what only the processes of the
    decision loop (world, rovers, coordinator) act on: link impairment, redundant copies, spinning."""
    g = p.add_argument_group("zenoh")
    g.add_argument("-m", "--mode", choices=("peer", "client", "router"), help="session mode (default: the config's; peer)")
    g.add_argument("-e", "--connect", action="append", default=[], metavar="ENDPOINT",
                   help=f"endpoint to connect to (repeatable; default {DEFAULT_ENDPOINT} except for the world server)")
    g.add_argument("-l", "--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on (repeatable)")
    g.add_argument("-c", "--config", metavar="FILE", help="JSON5 config file, or a shipped one: " + ", ".join(SHIPPED))
    g.add_argument("--cfg", action="append", default=[], metavar="KEY:VALUE",
                   help="set a config key to a JSON5 value, e.g. --cfg transport/link/tx/lease:3000 (repeatable)")
    g.add_argument("--tls-certs", metavar="DIR",
                   help="TLS files from scripts/make_test_certs.sh: DIR/ca.pem and this process's DIR/<role>.pem/.key "
                        "(rover/3 -> rover-3) as the config's root CA and listen/connect certificate (docs/security.md)")
    g.add_argument("--no-multicast-scouting", action="store_true", help="disable multicast scouting (off by default)")
    g.add_argument("--run", default="default", help="run name; keys live under lunar/<run>")
    g.add_argument("--prefix", help="key prefix (overrides --run), e.g. lunar/test42")
    g.add_argument("-v", "--verbose", action="count", default=0, help="log more (-v info, -vv debug)")
    if not decision_loop:
        return
    g.add_argument("--impair", metavar="JSON|FILE", help="link impairment of what this process sends: a JSON5 "
                   "file or inline JSON (see radio/impairment.py; `lunarfleet launch --delay/--loss` builds it)")
    g.add_argument("--copies", type=positive_int, default=1, metavar="N",
                   help="send every decision-loop message N times (redundancy against loss; receivers deduplicate "
                        "by decision id)")
    g.add_argument("--spin-us", type=non_negative_us, default=0.0, metavar="US",
                   help="poll the decision loop's messages for up to US microseconds before sleeping: lower response "
                        "time for CPU (a fleet on a 2-core VM: -25%% at 1000; default 0: sleep at once)")


def prefix_of(args: argparse.Namespace) -> str:
    return args.prefix or default_prefix(args.run)


def _load_config_text(name: str) -> tuple[str, str]:
    path = Path(name)
    if not path.exists() and name in SHIPPED:
        path = CONFIG_DIR / SHIPPED[name]
    if not path.exists():
        raise SessionError(f"Zenoh config file {name!r} not found (shipped configs: {', '.join(SHIPPED)})")
    text = path.read_text()
    try:
        json5.loads(text)
    except ValueError as e:
        raise SessionError(f"Zenoh config {path} is not valid JSON5: {e}") from None
    return str(path), text


def build_config(args: argparse.Namespace, listen_default: Iterable[str] = (),
                 connect_default: Iterable[str] = (), role: str = "router") -> zenoh.Config:
    """The session config from the flags; defaults apply only where neither -c nor the flag sets them."""
    mode = args.mode or "peer"
    path, text = _load_config_text(args.config or mode)
    try:
        conf = zenoh.Config.from_json5(text)
    except zenoh.ZError as e:
        raise SessionError(f"Zenoh refused config {path}: {e}") from None

    def insert(key: str, value: str, origin: str) -> None:
        try:
            conf.insert_json5(key, value)
        except zenoh.ZError as e:
            raise SessionError(f"cannot set Zenoh config {key} = {value} ({origin}): {e}") from None

    if args.mode:
        insert("mode", json.dumps(args.mode), "--mode")
    listen = args.listen or ([] if args.config or mode != "peer" else list(listen_default))
    if listen:
        insert("listen/endpoints", json.dumps(listen), "--listen")
    connect = args.connect or ([] if args.config or mode == "router" else list(connect_default))
    if connect:
        insert("connect/endpoints", json.dumps(connect), "--connect")
    if args.no_multicast_scouting:
        insert("scouting/multicast/enabled", "false", "--no-multicast-scouting")
    if getattr(args, "tls_certs", None):
        certs, cn = Path(args.tls_certs), role.replace("/", "-")
        files = {"root_ca_certificate": certs / "ca.pem"}
        for side in ("listen", "connect"):
            files[f"{side}_certificate"], files[f"{side}_private_key"] = certs / f"{cn}.pem", certs / f"{cn}.key"
        for key, file in files.items():
            if not file.is_file():
                raise SessionError(f"--tls-certs {certs}: no {file.name} for role {role!r} "
                                   f"(make it with scripts/make_test_certs.sh {certs} N_ROVERS)")
            insert(TLS_KEY + key, json.dumps(str(file.resolve())), "--tls-certs")
    for kv in args.cfg:
        key, sep, value = kv.partition(":")
        if not sep or not key:
            raise SessionError(f"--cfg {kv!r}: expected KEY:VALUE with a JSON5 VALUE, e.g. mode:\"client\"")
        try:
            json5.loads(value)
        except ValueError as e:
            raise SessionError(f"--cfg {kv!r}: VALUE is not valid JSON5: {e}") from None
        insert(key, value, "--cfg")
    return conf


def open_session(conf: zenoh.Config, role: str) -> zenoh.Session:
    """zenoh.open with an error that names the endpoints when they cannot be reached."""
    zenoh.try_init_log_from_env()
    try:
        return zenoh.open(conf)
    except zenoh.ZError as e:
        endpoints = conf.get_json("connect/endpoints")
        raise SessionError(f"{role}: cannot open the Zenoh session (connect endpoints {endpoints}): {e}. "
                           "Is the world server (or router) running and listening there?") from None


class Presence:
    """Liveliness of the run's processes: who is up, waiting for some, reporting losses."""

    def __init__(self, session: zenoh.Session, keys: Keys,
                 on_change: Callable[[str, bool], None] | None = None):
        self.keys, self.alive, self.on_change = keys, set(), on_change
        self.seen: set[str] = set()
        self._cond = threading.Condition()
        self._sub = session.liveliness().declare_subscriber(keys.all_alive, self._sample, history=True)

    def _sample(self, sample: zenoh.Sample) -> None:
        role = self.keys.role_of_alive(str(sample.key_expr))
        if role is None:
            return
        up = sample.kind == zenoh.SampleKind.PUT
        with self._cond:
            (self.alive.add if up else self.alive.discard)(role)
            if up:
                self.seen.add(role)
            self._cond.notify_all()
        if self.on_change:
            self.on_change(role, up)

    def wait_for(self, roles: Iterable[str], timeout: float, who: str) -> None:
        """Block until every role's token is seen; SessionError naming the missing ones otherwise.

        `timeout` counts from the last process of the run that came up (any role, not only these), not
        from the start: 66 processes starting on 2 cores come up one by one over minutes, and a fleet that
        is still gathering is not stuck (a rover waiting for the coordinator waits while rovers come up)."""
        roles = set(roles)
        deadline = time.monotonic() + timeout
        with self._cond:
            up, gathered = len(roles & self.alive), len(self.seen)
            while not roles <= self.alive:
                now = time.monotonic()
                if len(self.seen) > gathered:  # progress: the wait starts again
                    up, gathered, deadline = len(roles & self.alive), len(self.seen), now + timeout
                if deadline <= now:
                    missing = sorted(roles - self.alive)
                    raise SessionError(f"{who}: waited {timeout:.0f} s since the last process came up ({up} of "
                                       f"{len(roles)} up) for {', '.join(missing)} to come up on "
                                       f"{self.keys.all_alive}; check that they run with the same --run/--prefix "
                                       "and can reach each other's endpoints")
                self._cond.wait(min(deadline - now, 0.5))


class RepeatingPublisher:
    """Puts each message `copies` times, each meeting its own fate on an impaired link."""

    def __init__(self, pub: zenoh.Publisher | ImpairedPublisher, copies: int):
        self._pub, self._copies = pub, copies

    def put(self, data: bytes, attachment: bytes | None = None) -> None:
        for _ in range(self._copies):
            self._pub.put(data, attachment=attachment)

    def undeclare(self) -> None:
        self._pub.undeclare()


def impairment_of(args: argparse.Namespace) -> ImpairmentConfig:
    """The --impair setting (inline JSON from the launcher, or a JSON5 file); SessionError if bad."""
    text = getattr(args, "impair", None)  # absent on the processes outside the decision loop
    if not text:
        return NO_IMPAIRMENT
    try:
        return ImpairmentConfig.from_json(text) if text.lstrip().startswith("{") else ImpairmentConfig.load(text)
    except (ImpairmentError, ValueError, KeyError, TypeError) as e:
        raise SessionError(f"--impair: {e}") from None


def spin_seconds(spin_us: float) -> float:
    """--spin-us as seconds; ValueError (one line) outside [0, 1e6]."""
    if not 0 <= spin_us <= 1e6:
        raise ValueError(f"--spin-us {spin_us} is invalid: must be in [0, 1e6]")
    return spin_us / 1e6


def receive(sub: zenoh.Subscriber, spin_s: float) -> zenoh.Sample:
    """The next sample of a decision-loop subscriber: polled for up to spin_s (yielding the CPU
    between polls), then waited for. A process that sleeps between messages wakes slowly on a
    VM (a round trip after 1.5 ms idle costs ~1.5x one back to back, and the policy's first
    matrix product ~3x: bench_fleet.py), so `--spin-us` trades CPU for response time."""
    if spin_s > 0:
        deadline = time.perf_counter() + spin_s
        while True:
            sample = sub.try_recv()
            if sample is not None:
                return sample
            if time.perf_counter() > deadline:
                break
            os.sched_yield()
    return sub.recv()


class Node:
    """One fleet process on Zenoh: its session, keys, counters, liveliness token and publishers."""

    def __init__(self, args: argparse.Namespace, role: str, listen_default: Iterable[str] = (),
                 connect_default: Iterable[str] = (DEFAULT_ENDPOINT,),
                 on_presence: Callable[[str, bool], None] | None = None):
        self.role = role
        self.keys = Keys(prefix_of(args))
        self.copies = getattr(args, "copies", 1)  # the decision loop's flags (add_zenoh_args)
        if self.copies < 1:
            raise SessionError(f"--copies {self.copies} is invalid: must be >= 1")
        self.spin_s = spin_seconds(getattr(args, "spin_us", 0.0))  # the flags are checked before the session opens
        self.conf = build_config(args, listen_default, connect_default, role=role)
        self.session = open_session(self.conf, role)
        self.counters = Counters(role)
        self.impairment = impairment_of(args)
        # how often a repeated request is answered again: copies of one message exist only where the run makes them
        self.echo_gap_s = ECHO_GAP_S if self.copies > 1 or self.impairment.duplicates() else 0.0
        self._delay_line: DelayLine | None = None
        self.presence = Presence(self.session, self.keys, on_presence)
        self._token: zenoh.LivelinessToken | None = None

    def subscriber(self, key: str, capacity: int = RING_CAPACITY, **kw) -> zenoh.Subscriber:
        """A subscriber to recv() from. A ring, not a FIFO: a full FIFO blocks Zenoh's receive
        thread, so garbage flooding a key nobody reads at the moment would stall every other
        key of the process (and its close); a ring drops the oldest instead."""
        return self.session.declare_subscriber(key, zenoh.handlers.RingChannel(capacity), **kw)

    def publisher(self, key: str, block: bool = False) -> zenoh.Publisher | ImpairedPublisher:
        """A publisher on key; on an impaired link, one that applies the link's fate to each put.
        Zenoh's default batching: express publishers measured no faster here (benchmarks/results/
        fleet.json) and let the recorder miss messages under load. `block` (a key on no link): a put
        waits for room in a full queue rather than being dropped, as Zenoh's default does."""
        link = self.keys.link_of(key)
        if block and link is not None:
            raise ValueError(f"{key} is on a link: its puts are the link's to lose, not to block")
        pub = self.session.declare_publisher(key, encoding=zenoh.Encoding(ZENOH_ENCODING),
                                             congestion_control=zenoh.CongestionControl.BLOCK if block else None)
        if link is None:
            return pub
        spec = self.impairment.spec(link)
        if spec.active:
            if self._delay_line is None:
                self._delay_line = DelayLine()
            pub = ImpairedPublisher(pub, LinkChannel(spec, self.impairment.seed, link), link, self._delay_line,
                                    self.counters.impaired)
        return RepeatingPublisher(pub, self.copies) if self.copies > 1 else pub

    def announce(self) -> None:
        """Declare this process's liveliness token: do it after declaring the subscribers, so that
        whoever sees the token has seen them too (declarations travel in order)."""
        self._token = self.session.liveliness().declare_token(self.keys.alive(self.role))

    def close(self) -> None:
        try:
            if self._token is not None:
                self._token.undeclare()
            self.session.close()
        except zenoh.ZError as e:
            log.warning("%s: closing the Zenoh session: %s", self.role, e)
