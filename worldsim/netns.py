"""Kernel-level network impairment for the fleet: network namespaces, veth, a bridge, and the
kernel's own packet filter (SPEC §6, "real kernel-level impairment").

The in-process impairment of the fleet perturbs messages inside the Zenoh sessions; this module
perturbs *packets* in the kernel instead, so the fleet's transport (TCP, UDP or QUIC under Zenoh)
reacts as it would on a real lossy, slow radio link: TCP retransmits, stalls and reorders
bytes, and the fleet only sees the consequences. It answers "what does 5 % loss cost over
TCP?", which message-level impairment cannot.

Topology (one namespace per process, so every hop crosses exactly one impaired link)::

    lfk<id>-world  10.201.0.1  eth0 ─┐
    lfk<id>-coord  10.201.0.2  eth0 ─┤  veth   lfk<id>-hub: bridge br0
    lfk<id>-r0     10.201.0.10 eth0 ─┤
    lfk<id>-r1     10.201.0.11 eth0 ─┘

Every process listens on its own namespace address (`-l tcp/10.201.0.X:0`), so the direct
peer-to-peer links that Zenoh's gossip opens run over the bridge too, never over loopback.
Each member's impairment is that of *its* link, for what it sends: a message from A to B is
impaired once, by A's link, so one decision (world→rover→coordinator→rover→world) crosses four
impaired links. Delay is applied at A's egress (OUTPUT); drops at the receiver's ingress
(INPUT, matched on A's address), because a drop in OUTPUT fails A's sendmsg() with EPERM (Zenoh's
UDP link closes on it, TCP hears of the loss at once), while a real lossy link fails silently.

- loss: `iptables -m statistic --mode random --probability P -j DROP` (or nft `numgen random`);
- partition: DROP everything to and from the member, from START (seconds after the rovers and
  the coordinator are launched) for DURATION seconds;
- delay (and jitter): netem where the kernel has it; otherwise an NFQUEUE rule
  (`-j NFQUEUE --queue-num 0 --queue-bypass`) and the small daemon in this module
  (`python -m worldsim.netns nfqueue`) that holds each packet and accepts it after the delay.
  The daemon speaks nfnetlink_queue over a raw netlink socket (stdlib only, no C extension),
  one socket per namespace, opened with setns(2).

The kernel's random drop is not seeded (the message-level impairment is); delay jitter is.

    python -m worldsim.netns probe                       # what this machine permits
    python -m worldsim.netns run --delay-ms 10 --json    # one bfs episode over 10 ms links
    python -m worldsim.netns run --loss 0.05 --retransmit-ms 200
    python -m worldsim.netns run --partition r1@1.0+2.0  # cut rover 1 off for 2 s after 1 s
    python -m worldsim.netns cleanup                     # remove namespaces left by a killed run

Needs root, `ip` (iproute2) with netns and veth, and iptables or nft (`apt-get install
iptables`); delay also needs the kernel's nfnetlink_queue (or netem). Where something is
missing it says which and exits with code 3.
"""
from __future__ import annotations

import argparse
import ctypes
import errno
import heapq
import json
import os
import random
import re
import select
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

NS_PREFIX = "lfk"  # every namespace this module creates starts with it (cleanup relies on that)
SUBNET = "10.201.0"
WORLD_PORT = 7447
IFACE = "eth0"  # the link's end inside each member namespace
EXIT_NOT_PERMITTED = 3
EXIT_RUN_FAILED = 2
HOPS_PER_DECISION = 4  # world→rover→coordinator→rover→world

ROOT = Path(__file__).resolve().parents[1]


class NotPermitted(RuntimeError):
    """This machine (or user) cannot build namespaces / filter rules / queues; the message says what."""


class RunFailed(RuntimeError):
    """The fleet did not finish inside the namespaces; the message names the process and its log tail."""


class Interrupted(Exception):
    """SIGINT / SIGTERM during a run: tear down, then leave with 130."""


# --------------------------------------------------------------------------------------------
# small helpers

def sh(argv: Sequence[str], check: bool = True, input_text: str | None = None,
       timeout: float = 20.0) -> subprocess.CompletedProcess:
    """Run a tool; on failure raise RuntimeError with its stderr (the tools' messages are clear)."""
    r = subprocess.run(list(argv), capture_output=True, text=True, input=input_text, timeout=timeout)
    if check and r.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)}: {(r.stderr or r.stdout).strip() or f'exit {r.returncode}'}")
    return r


def in_ns(ns: str, *argv: str) -> list[str]:
    return ["ip", "netns", "exec", ns, *argv]


_libc = ctypes.CDLL(None, use_errno=True)
CLONE_NEWNET = 0x40000000
PR_SET_PDEATHSIG = 1


def setns(fd: int) -> None:
    """setns(2) for the calling thread's network namespace (os.setns is Python 3.12+)."""
    if _libc.setns(fd, CLONE_NEWNET) != 0:
        e = ctypes.get_errno()
        raise OSError(e, f"setns: {os.strerror(e)}")


def _die_with_parent() -> None:
    """preexec_fn: the child gets SIGTERM if this process dies, so no fleet outlives a crash."""
    _libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


# --------------------------------------------------------------------------------------------
# nfnetlink_queue: the delaying daemon

NETLINK_NETFILTER = 12
NFNL_SUBSYS_QUEUE = 3
NFQNL_MSG_PACKET, NFQNL_MSG_VERDICT, NFQNL_MSG_CONFIG = 0, 1, 2
NFQNL_CFG_CMD_BIND, NFQNL_CFG_CMD_UNBIND = 1, 2
NFQNL_COPY_META = 1
NFQA_CFG_CMD, NFQA_CFG_PARAMS, NFQA_CFG_QUEUE_MAXLEN = 1, 2, 3
NFQA_PACKET_HDR, NFQA_VERDICT_HDR = 1, 2
NLM_F_REQUEST, NLM_F_ACK = 1, 4
NLMSG_ERROR = 2
NF_ACCEPT = 1
QUEUE_MAXLEN = 20000


def _attr(kind: int, payload: bytes) -> bytes:
    n = 4 + len(payload)
    return struct.pack("=HH", n, kind) + payload + b"\0" * (-n % 4)


def _nfq_msg(msg: int, queue: int, attrs: bytes, flags: int = NLM_F_REQUEST, seq: int = 0) -> bytes:
    body = struct.pack("=BBH", socket.AF_UNSPEC, 0, socket.htons(queue)) + attrs
    return struct.pack("=IHHII", 16 + len(body), (NFNL_SUBSYS_QUEUE << 8) | msg, flags, seq, 0) + body


def _iter_nlmsgs(buf: bytes) -> Iterable[tuple[int, bytes]]:
    off = 0
    while off + 16 <= len(buf):
        length, kind, _flags, _seq, _pid = struct.unpack_from("=IHHII", buf, off)
        if length < 16:
            return
        yield kind, buf[off + 16:off + length]
        off += (length + 3) & ~3


def _iter_attrs(buf: bytes, off: int = 4) -> Iterable[tuple[int, bytes]]:
    while off + 4 <= len(buf):
        n, kind = struct.unpack_from("=HH", buf, off)
        if n < 4:
            return
        yield kind & 0x3FFF, buf[off + 4:off + n]
        off += (n + 3) & ~3


class NfQueue:
    """One bound queue in one namespace: receive packet ids, hand back verdicts."""

    def __init__(self, netns: str | None, queue_num: int = 0):
        self.netns, self.queue_num, self.seq = netns, queue_num, 0
        own = os.open("/proc/thread-self/ns/net", os.O_RDONLY)
        try:
            if netns:
                fd = os.open(f"/run/netns/{netns}", os.O_RDONLY)
                try:
                    setns(fd)
                finally:
                    os.close(fd)
            self.sock = socket.socket(socket.AF_NETLINK, socket.SOCK_RAW, NETLINK_NETFILTER)
        finally:
            if netns:
                setns(own)
            os.close(own)
        for opt in (33, socket.SO_RCVBUF):  # 33: SO_RCVBUFFORCE (root); a burst must not overflow it
            try:
                self.sock.setsockopt(socket.SOL_SOCKET, opt, 8 << 20)
                break
            except OSError:
                continue
        self.sock.bind((0, 0))
        self._config(_attr(NFQA_CFG_CMD, struct.pack("!BxH", NFQNL_CFG_CMD_BIND, 0)))
        self._config(_attr(NFQA_CFG_PARAMS, struct.pack("!IB", 0, NFQNL_COPY_META)))
        self._config(_attr(NFQA_CFG_QUEUE_MAXLEN, struct.pack("!I", QUEUE_MAXLEN)))
        self.sock.setblocking(False)

    def _config(self, attrs: bytes) -> None:
        self.seq += 1
        self.sock.send(_nfq_msg(NFQNL_MSG_CONFIG, self.queue_num, attrs, NLM_F_REQUEST | NLM_F_ACK, self.seq))
        for kind, body in _iter_nlmsgs(self.sock.recv(65536)):
            if kind == NLMSG_ERROR:
                code = -struct.unpack_from("=i", body)[0]
                if code:
                    raise OSError(code, f"nfnetlink_queue config on queue {self.queue_num} "
                                        f"in {self.netns or 'this namespace'}: {os.strerror(code)}")

    def fileno(self) -> int:
        return self.sock.fileno()

    def packet_ids(self) -> list[int]:
        """Ids of the packets queued since the last call (non-blocking)."""
        ids = []
        while True:
            try:
                buf = self.sock.recv(1 << 16)
            except BlockingIOError:
                return ids
            except OSError as e:
                if e.errno == errno.ENOBUFS:  # the kernel dropped queue messages: those packets are lost
                    continue
                raise
            for kind, body in _iter_nlmsgs(buf):
                if kind & 0xFF != NFQNL_MSG_PACKET or kind >> 8 != NFNL_SUBSYS_QUEUE:
                    continue
                for akind, val in _iter_attrs(body):
                    if akind == NFQA_PACKET_HDR:
                        ids.append(struct.unpack_from("!I", val)[0])
                        break

    def accept(self, packet_id: int) -> None:
        msg = _nfq_msg(NFQNL_MSG_VERDICT, self.queue_num, _attr(NFQA_VERDICT_HDR, struct.pack("!II", NF_ACCEPT,
                                                                                               packet_id)))
        while True:
            try:
                self.sock.send(msg)
                return
            except BlockingIOError:
                select.select([], [self.sock], [], 0.01)

    def close(self) -> None:
        try:
            self.sock.setblocking(True)
            self.sock.send(_nfq_msg(NFQNL_MSG_CONFIG, self.queue_num,
                                    _attr(NFQA_CFG_CMD, struct.pack("!BxH", NFQNL_CFG_CMD_UNBIND, 0))))
        except OSError:
            pass
        self.sock.close()


@dataclass
class DelaySpec:
    """Delay of one namespace's queue: fixed part plus seeded normal jitter (order kept)."""
    netns: str
    delay_ms: float
    jitter_ms: float = 0.0


def run_delay_daemon(specs: Sequence[DelaySpec], seed: int = 0, queue_num: int = 0,
                     ready_line: bool = True) -> dict[str, Any]:
    """Hold every queued packet for its link's delay, then accept it; until SIGTERM/SIGINT.

    One thread, one heap of release times: a packet's release is max(arrival + delay + jitter,
    the previous packet's release), so jitter never reorders a link (as netem without `reorder`
    would with rate limits). Returns the counts when stopped."""
    queues = {s.netns: NfQueue(s.netns, queue_num) for s in specs}
    spec_of = {s.netns: s for s in specs}
    rngs = {s.netns: random.Random(f"{seed}:{s.netns}") for s in specs}
    last_release = {s.netns: 0.0 for s in specs}
    counts = {s.netns: 0 for s in specs}
    heap: list[tuple[float, int, str, int]] = []
    order = 0
    stop = {"flag": False}

    def on_signal(signum, _frame):
        stop["flag"] = True

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    if ready_line:
        print("READY nfqueue", flush=True)
    by_fd = {q.fileno(): q for q in queues.values()}
    try:
        while not stop["flag"]:
            now = time.monotonic()
            while heap and heap[0][0] <= now:
                _, _, ns, pid = heapq.heappop(heap)
                queues[ns].accept(pid)
            timeout = max(0.0, heap[0][0] - time.monotonic()) if heap else 0.2
            try:
                ready, _, _ = select.select(list(by_fd), [], [], timeout)
            except InterruptedError:
                continue
            now = time.monotonic()
            for fd in ready:
                q = by_fd[fd]
                s = spec_of[q.netns]
                for pid in q.packet_ids():
                    d = s.delay_ms + (rngs[q.netns].gauss(0.0, s.jitter_ms) if s.jitter_ms else 0.0)
                    release = max(now + max(d, 0.0) / 1e3, last_release[q.netns])
                    last_release[q.netns] = release
                    order += 1
                    counts[q.netns] += 1
                    heapq.heappush(heap, (release, order, q.netns, pid))
    finally:
        for _, _, ns, pid in heap:  # let nothing hang in the kernel
            queues[ns].accept(pid)
        for q in queues.values():
            q.close()
        for s, h in old.items():
            signal.signal(s, h)
    return {"delayed_packets": counts}


# --------------------------------------------------------------------------------------------
# packet filter backends (iptables or nft) inside one namespace
#
# Loss and partitions drop at the *receiving* namespace's ingress (INPUT, matched on the sender's
# address), delay queues at the sender's egress (OUTPUT). Why not drop at egress: a packet dropped
# in OUTPUT fails the sender's sendmsg() with EPERM; Zenoh's UDP link closes on that error, and
# TCP learns of the loss at once instead of by timeout. A real lossy link fails silently, and so
# does a drop at the receiver. A packet from A to B is still impaired exactly once, by A's link.

_COMMENT = re.compile(r"/\* (\S+) \*/")


class Filter:
    """The rules of one member namespace (see above); counters keyed by rule comment."""

    name = "?"

    def __init__(self, ns: str):
        self.ns = ns

    def setup(self, loss_from: dict[str, tuple[str, float]], queue: bool) -> None:
        """loss_from: sender name -> (its address, its link's loss probability)."""
        raise NotImplementedError

    def partition_add(self, tag: str, src: str | None) -> None:
        """Drop what arrives from src (everything when None) until partition_del(tag)."""
        raise NotImplementedError

    def partition_del(self, tag: str) -> int:
        """Remove tag's partition rules; returns the packets they dropped."""
        raise NotImplementedError

    def counters(self) -> dict[str, int]:
        """Packets per rule comment: lf-egress, lf-delay, lf-loss-<sender>, lf-part-<tag>."""
        raise NotImplementedError


class IptablesFilter(Filter):
    name = "iptables"

    def ipt(self, *args: str) -> str:
        return sh(in_ns(self.ns, "iptables", "-w", *args)).stdout

    def setup(self, loss_from: dict[str, tuple[str, float]], queue: bool) -> None:
        self.ipt("-N", "LF_PART")
        self.ipt("-A", "INPUT", "-i", IFACE, "-j", "LF_PART")
        for sender, (addr, p) in loss_from.items():
            self.ipt("-A", "INPUT", "-i", IFACE, "-s", addr, "-m", "statistic", "--mode", "random", "--probability",
                     f"{p:.6f}", "-m", "comment", "--comment", f"lf-loss-{sender}", "-j", "DROP")
        self.ipt("-A", "OUTPUT", "-o", IFACE, "-m", "comment", "--comment", "lf-egress")
        if queue:
            self.ipt("-A", "OUTPUT", "-o", IFACE, "-m", "comment", "--comment", "lf-delay", "-j", "NFQUEUE",
                     "--queue-num", "0", "--queue-bypass")

    def _chain(self, chain: str) -> list[tuple[int, int, str]]:
        """(line number, packets, comment) of each commented rule of chain."""
        out = []
        for ln in self.ipt("-L", chain, "-v", "-n", "-x", "--line-numbers").splitlines()[2:]:
            parts, m = ln.split(), _COMMENT.search(ln)
            if m and len(parts) > 1 and parts[0].isdigit():
                out.append((int(parts[0]), int(parts[1]), m.group(1)))
        return out

    def partition_add(self, tag: str, src: str | None) -> None:
        self.ipt("-A", "LF_PART", *(["-s", src] if src else []), "-m", "comment", "--comment", f"lf-part-{tag}",
                 "-j", "DROP")

    def partition_del(self, tag: str) -> int:
        rules = [r for r in self._chain("LF_PART") if r[2] == f"lf-part-{tag}"]
        for num, _, _ in sorted(rules, reverse=True):
            self.ipt("-D", "LF_PART", str(num))
        return sum(r[1] for r in rules)

    def counters(self) -> dict[str, int]:
        c: dict[str, int] = {}
        for chain in ("INPUT", "OUTPUT", "LF_PART"):
            for _, pkts, comment in self._chain(chain):
                c[comment] = c.get(comment, 0) + pkts
        return c


class NftFilter(Filter):
    name = "nft"

    def nft(self, script: str) -> None:
        sh(in_ns(self.ns, "nft", "-f", "-"), input_text=script)

    def setup(self, loss_from: dict[str, tuple[str, float]], queue: bool) -> None:
        inp = [f'iifname "{IFACE}" jump part']
        for sender, (addr, p) in loss_from.items():
            inp.append(f'iifname "{IFACE}" ip saddr {addr} numgen random mod 1000000 < {int(round(p * 1e6))} '
                       f'counter drop comment "lf-loss-{sender}"')
        out = [f'oifname "{IFACE}" counter comment "lf-egress"']
        if queue:
            out.append(f'oifname "{IFACE}" counter queue num 0 bypass comment "lf-delay"')
        self.nft("table inet lunarfleet {\n chain part { }\n"
                 " chain in { type filter hook input priority 0; policy accept;\n  " + "\n  ".join(inp) + "\n }\n"
                 " chain out { type filter hook output priority 0; policy accept;\n  " + "\n  ".join(out) + "\n }\n}\n")

    def _rules(self) -> list[dict[str, Any]]:
        out = sh(in_ns(self.ns, "nft", "-j", "-a", "list", "table", "inet", "lunarfleet")).stdout
        return [x["rule"] for x in json.loads(out)["nftables"] if "rule" in x]

    @staticmethod
    def _packets(rule: dict[str, Any]) -> int:
        return sum(e["counter"]["packets"] for e in rule.get("expr", []) if isinstance(e, dict) and "counter" in e)

    def partition_add(self, tag: str, src: str | None) -> None:
        self.nft(f"add rule inet lunarfleet part {f'ip saddr {src} ' if src else ''}counter drop "
                 f'comment "lf-part-{tag}"\n')

    def partition_del(self, tag: str) -> int:
        rules = [r for r in self._rules() if r.get("comment") == f"lf-part-{tag}"]
        for r in rules:
            self.nft(f"delete rule inet lunarfleet part handle {r['handle']}\n")
        return sum(self._packets(r) for r in rules)

    def counters(self) -> dict[str, int]:
        c: dict[str, int] = {}
        for r in self._rules():
            if r.get("comment"):
                c[r["comment"]] = c.get(r["comment"], 0) + self._packets(r)
        return c


FILTERS: dict[str, type[Filter]] = {"iptables": IptablesFilter, "nft": NftFilter}

# --------------------------------------------------------------------------------------------
# what the machine permits

def probe(check_netem: bool = True) -> dict[str, Any]:
    """Try each ingredient for real in a throwaway namespace; `missing` lists what is not there,
    each with the reason (the test's skip message and the CLI's error are built from it)."""
    res: dict[str, Any] = {"root": os.geteuid() == 0, "ip": bool(shutil.which("ip")),
                           "iptables": bool(shutil.which("iptables")), "nft": bool(shutil.which("nft")),
                           "netns": False, "veth": False, "statistic": False, "nfqueue": False, "netem": False,
                           "nft_drop": False, "nft_queue": False, "filter": None, "missing": [], "notes": []}
    miss = res["missing"]
    if not res["root"]:
        miss.append("not root (network namespaces and packet filter rules need CAP_NET_ADMIN)")
        return res
    if not res["ip"]:
        miss.append("no `ip` command (apt-get install iproute2)")
        return res
    ns = f"{NS_PREFIX}probe{os.getpid()}"
    r = sh(["ip", "netns", "add", ns], check=False)
    if r.returncode != 0:
        miss.append(f"`ip netns add` not permitted: {r.stderr.strip()}")
        return res
    res["netns"] = True
    try:
        sh(in_ns(ns, "ip", "link", "set", "lo", "up"), check=False)
        r = sh(["ip", "-n", ns, "link", "add", "lfa", "type", "veth", "peer", "name", "lfb"], check=False)
        res["veth"] = r.returncode == 0
        if not res["veth"]:
            miss.append(f"no veth: {r.stderr.strip()}")
        if res["iptables"]:
            r = sh(in_ns(ns, "iptables", "-w", "-A", "OUTPUT", "-o", "lo", "-m", "statistic", "--mode", "random",
                         "--probability", "0.01", "-j", "DROP"), check=False)
            res["statistic"] = r.returncode == 0
            q = sh(in_ns(ns, "iptables", "-w", "-A", "OUTPUT", "-o", "lfa", "-j", "NFQUEUE", "--queue-num", "0",
                         "--queue-bypass"), check=False)
            if res["statistic"] and q.returncode == 0:
                res["filter"] = "iptables"
            else:
                res["notes"].append(f"iptables rules refused: {(r.stderr or q.stderr).strip()}")
        if res["nft"]:  # nft's own queue statement needs nft_queue, which a kernel may lack (this one does)
            r = sh(in_ns(ns, "nft", "-f", "-"), check=False, input_text=(
                "table inet lfprobe {\n chain o {\n  type filter hook output priority 0;\n"
                '  oifname "lo" numgen random mod 100 < 1 drop\n }\n}\n'))
            q = sh(in_ns(ns, "nft", "add", "rule", "inet", "lfprobe", "o", "oifname", "lfa", "queue", "num", "0",
                         "bypass"), check=False) if r.returncode == 0 else r
            res["nft_drop"], res["nft_queue"] = r.returncode == 0, q.returncode == 0
            if res["filter"] is None and r.returncode == 0:
                res["filter"], res["statistic"] = "nft", True
            if q.returncode != 0:
                res["notes"].append(("nft queue statement refused (no nft_queue in this kernel?): " if r.returncode == 0
                                     else "nft rules refused: ") + (r.stderr or q.stderr).strip().splitlines()[0])
        if res["filter"] is None:
            if not (res["iptables"] or res["nft"]):
                miss.append("no iptables or nft (apt-get install -y iptables)")
            else:
                miss.append("the kernel refused the random-drop / NFQUEUE rules (xt_statistic, xt_NFQUEUE or "
                            "nft numgen/queue missing): " + "; ".join(res["notes"]))
        try:
            NfQueue(ns, 0).close()
            res["nfqueue"] = True
        except OSError as e:
            res["notes"].append(f"nfnetlink_queue: {e}")
        if check_netem:
            r = sh(in_ns(ns, "tc", "qdisc", "add", "dev", "lo", "root", "netem", "delay", "1ms"), check=False) \
                if shutil.which("tc") else None
            res["netem"] = bool(r and r.returncode == 0)
            if not res["netem"]:
                res["notes"].append("no netem qdisc" + (f" ({r.stderr.strip()})" if r else " (no tc)"))
        if not (res["nfqueue"] or res["netem"]):
            miss.append("no way to delay packets: the kernel has neither nfnetlink_queue (NFQUEUE) nor netem "
                        "(" + "; ".join(res["notes"]) + ")")
    finally:
        sh(["ip", "netns", "del", ns], check=False)
    return res


# --------------------------------------------------------------------------------------------
# topology

@dataclass
class Impairment:
    """What one member's link does to the packets it sends (and, for a partition, receives)."""
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    loss: float = 0.0
    partitions: list[tuple[float, float]] = field(default_factory=list)  # (start_s, duration_s) from fleet start


@dataclass
class Member:
    name: str  # world, coord, r0, r1, ...
    ns: str
    addr: str
    impairment: Impairment = field(default_factory=Impairment)
    filter: Filter | None = None


class Topology:
    """The namespaces of one run; `build` creates them, `teardown` removes every trace (idempotent)."""

    def __init__(self, n_rovers: int, run_id: str | None = None, filter_kind: str = "iptables"):
        self.id = run_id or f"{os.getpid()}x{random.randrange(16**3):03x}"
        self.hub = f"{NS_PREFIX}{self.id}-hub"
        names = ["world", "coord"] + [f"r{i}" for i in range(n_rovers)]
        addrs = [f"{SUBNET}.1", f"{SUBNET}.2"] + [f"{SUBNET}.{10 + i}" for i in range(n_rovers)]
        self.members = {n: Member(n, f"{NS_PREFIX}{self.id}-{n}", a) for n, a in zip(names, addrs)}
        self.filter_kind = filter_kind
        self.created: list[str] = []
        self.netem: list[str] = []
        self.partitioned: set[str] = set()
        self.partition_drops: dict[str, int] = {}

    def build(self) -> None:
        sh(["ip", "netns", "add", self.hub])
        self.created.append(self.hub)
        sh(["ip", "-n", self.hub, "link", "add", "br0", "type", "bridge"])
        sh(["ip", "-n", self.hub, "link", "set", "br0", "up"])
        sh(["ip", "-n", self.hub, "link", "set", "lo", "up"])
        for m in self.members.values():
            sh(["ip", "netns", "add", m.ns])
            self.created.append(m.ns)
            sh(["ip", "-n", m.ns, "link", "set", "lo", "up"])
            sh(["ip", "-n", self.hub, "link", "add", f"v{m.name}", "type", "veth", "peer", "name", IFACE,
                "netns", m.ns])
            sh(["ip", "-n", self.hub, "link", "set", f"v{m.name}", "master", "br0", "up"])
            sh(["ip", "-n", m.ns, "addr", "add", f"{m.addr}/24", "dev", IFACE])
            sh(["ip", "-n", m.ns, "link", "set", IFACE, "up"])

    def impair(self, delay_via: str, rto_min_ms: float | None = None) -> None:
        """Install each member's rules; delay by netem (tc) or by NFQUEUE (the daemon, started by the caller)."""
        for m in self.members.values():
            imp = m.impairment
            m.filter = FILTERS[self.filter_kind](m.ns)
            loss_from = {o.name: (o.addr, o.impairment.loss) for o in self.members.values()
                         if o is not m and o.impairment.loss > 0}
            m.filter.setup(loss_from, queue=delay_via == "nfqueue" and (imp.delay_ms > 0 or imp.jitter_ms > 0))
            if delay_via == "netem" and (imp.delay_ms > 0 or imp.jitter_ms > 0):
                args = ["delay", f"{imp.delay_ms}ms"] + ([f"{imp.jitter_ms}ms"] if imp.jitter_ms else [])
                sh(["ip", "netns", "exec", m.ns, "tc", "qdisc", "add", "dev", IFACE, "root", "netem", *args])
                self.netem.append(m.name)
            if rto_min_ms is not None:
                sh(["ip", "-n", m.ns, "route", "replace", f"{SUBNET}.0/24", "dev", IFACE, "proto", "kernel",
                    "scope", "link", "src", m.addr, "rto_min", f"{rto_min_ms:g}ms"])

    def set_partition(self, member: Member, on: bool) -> None:
        """Cut member off (on) or reconnect it: nothing reaches it, nothing it sends arrives."""
        if on == (member.name in self.partitioned):
            return
        if on:
            self.partitioned.add(member.name)
            for m in self.members.values():
                m.filter.partition_add(member.name, None if m is member else member.addr)
        else:
            self.partitioned.discard(member.name)
            for m in self.members.values():
                self.partition_drops[member.name] = (self.partition_drops.get(member.name, 0)
                                                     + m.filter.partition_del(member.name))

    def delay_specs(self) -> list[DelaySpec]:
        return [DelaySpec(m.ns, m.impairment.delay_ms, m.impairment.jitter_ms) for m in self.members.values()
                if m.impairment.delay_ms > 0 or m.impairment.jitter_ms > 0]

    def counters(self) -> dict[str, dict[str, int]]:
        """Per member's link: packets it sent, queued for delay, lost (dropped at the receivers'
        ingress), cut by partitions; and the kernel's TCP / UDP counters of its namespace."""
        raw: dict[str, dict[str, int]] = {}
        for m in self.members.values():
            try:
                raw[m.name] = m.filter.counters() if m.filter is not None else {}
            except RuntimeError:
                raw[m.name] = {}
        out: dict[str, dict[str, int]] = {}
        for m in self.members.values():
            c = {"egress_packets": raw[m.name].get("lf-egress", 0), "queued": raw[m.name].get("lf-delay", 0),
                 "loss_dropped": sum(r.get(f"lf-loss-{m.name}", 0) for r in raw.values()),
                 "partition_dropped": self.partition_drops.get(m.name, 0)
                 + sum(r.get(f"lf-part-{m.name}", 0) for r in raw.values())}
            c.update(kernel_net_counters(m.ns))
            out[m.name] = c
        return out

    def teardown(self) -> None:
        """Kill whatever still runs in our namespaces, then delete them (veth and bridge go with them)."""
        for ns in reversed(self.created):
            kill_ns_processes(ns)
        for ns in reversed(self.created):
            sh(["ip", "netns", "del", ns], check=False)
        self.created.clear()


KERNEL_COUNTERS = {("Tcp", "RetransSegs"): "tcp_retrans_segs", ("Tcp", "OutSegs"): "tcp_out_segs",
                   ("TcpExt", "TCPTimeouts"): "tcp_timeouts", ("TcpExt", "TCPLossProbes"): "tcp_loss_probes",
                   ("TcpExt", "TCPFastRetrans"): "tcp_fast_retrans", ("Udp", "OutDatagrams"): "udp_out",
                   ("Udp", "InDatagrams"): "udp_in"}


def kernel_net_counters(ns: str) -> dict[str, int]:
    """A few SNMP counters of one namespace (/proc/net/snmp and netstat are per namespace)."""
    r = sh(in_ns(ns, "cat", "/proc/net/snmp", "/proc/net/netstat"), check=False)
    lines = r.stdout.splitlines()
    out: dict[str, int] = {}
    for head, vals in zip(lines[::2], lines[1::2]):
        hk, hv = head.split(), vals.split()
        if not hk or hk[0] != hv[0]:
            continue
        group = hk[0].rstrip(":")
        for k, v in zip(hk[1:], hv[1:]):
            name = KERNEL_COUNTERS.get((group, k))
            if name:
                out[name] = int(v)
    return out


def kill_ns_processes(ns: str) -> None:
    r = sh(["ip", "netns", "pids", ns], check=False)
    for tok in r.stdout.split():
        try:
            os.kill(int(tok), signal.SIGKILL)
        except (ValueError, ProcessLookupError, PermissionError):
            pass


def cleanup_leftovers() -> list[str]:
    """Delete namespaces of runs whose launcher is gone (a SIGKILLed run cannot tear down)."""
    removed = []
    r = sh(["ip", "netns", "list"], check=False)
    for line in r.stdout.splitlines():
        name = line.split()[0] if line.split() else ""
        m = re.match(rf"{NS_PREFIX}(?:probe)?(\d+)", name)
        if not m:
            continue
        pid = int(m.group(1))
        if pid != os.getpid() and Path(f"/proc/{pid}").exists():
            continue  # its launcher still runs
        kill_ns_processes(name)
        sh(["ip", "netns", "del", name], check=False)
        removed.append(name)
    return removed


# --------------------------------------------------------------------------------------------
# the fleet inside the namespaces

@dataclass
class Proc:
    role: str
    ns: str
    argv: list[str]
    log: Path
    popen: subprocess.Popen | None = None

    def start(self, env: dict[str, str]) -> None:
        with open(self.log, "wb") as out:
            self.popen = subprocess.Popen(in_ns(self.ns, *self.argv), stdout=out, stderr=subprocess.STDOUT,
                                          stdin=subprocess.DEVNULL, env=env, cwd=ROOT, preexec_fn=_die_with_parent)

    def poll(self) -> int | None:
        return None if self.popen is None else self.popen.poll()

    def text(self) -> str:
        try:
            return self.log.read_text(errors="replace")
        except OSError:
            return ""

    def tail(self, n: int = 15) -> str:
        return "\n".join(self.text().splitlines()[-n:])

    def stop(self, grace_s: float = 3.0) -> None:
        if self.popen is None or self.popen.poll() is not None:
            return
        self.popen.send_signal(signal.SIGTERM)
        try:
            self.popen.wait(grace_s)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            self.popen.wait(5)


def make_certs(directory: Path, addrs: Sequence[str]) -> dict[str, str]:
    """A throwaway CA and one server certificate for every namespace address (QUIC needs TLS)."""
    if not shutil.which("openssl"):
        raise NotPermitted("QUIC needs TLS certificates and there is no openssl to make them")
    ca_key, ca, key, csr, crt = (directory / n for n in ("ca.key", "ca.pem", "key.pem", "req.csr", "cert.pem"))
    ext = directory / "san.ext"
    ext.write_text("subjectAltName=" + ",".join(f"IP:{a}" for a in addrs) + ",DNS:localhost\n")
    sh(["openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
        "-keyout", str(ca_key), "-out", str(ca), "-days", "2", "-subj", "/CN=lunarfleet-ca"])
    sh(["openssl", "req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-keyout", str(key),
        "-out", str(csr), "-subj", "/CN=lunarfleet"])
    sh(["openssl", "x509", "-req", "-in", str(csr), "-CA", str(ca), "-CAkey", str(ca_key), "-CAcreateserial",
        "-out", str(crt), "-days", "2", "-extfile", str(ext)])
    return {"root_ca_certificate": str(ca), "listen_private_key": str(key), "listen_certificate": str(crt),
            "connect_private_key": str(key), "connect_certificate": str(crt)}


@dataclass
class RunOptions:
    """One fleet run over namespaces (the CLI's `run` and the benchmark build these)."""
    policy: str = "bfs"
    preset: str = "paper"
    episodes: int = 1
    seed: int = 1000
    rovers: int | None = None
    transport: str = "tcp"  # tcp, udp or quic (Zenoh link protocol on every link)
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    loss: float = 0.0
    links: list[str] | None = None  # members the global impairment applies to (default: all)
    link_overrides: dict[str, dict[str, float]] = field(default_factory=dict)
    partitions: list[tuple[str, float, float]] = field(default_factory=list)  # (member, start_s, duration_s)
    delay_via: str = "auto"  # auto, netem, nfqueue
    filter: str = "auto"  # auto, iptables, nft
    retransmit_ms: float | None = None  # the world's first re-send timeout (its --rto-ms)
    rto_min_ms: float | None = None  # the namespaces' TCP rto_min (route attribute)
    timeout_s: float = 120.0
    jitter_seed: int = 0
    logs: Path | None = None
    extra_world: list[str] = field(default_factory=list)


def count_retransmits(summary: dict[str, Any]) -> dict[str, int]:
    """Application-level re-sends per process, from the summary's stats (`retransmits:<kind>`)."""
    out: dict[str, int] = {}
    for role, c in summary.get("stats", {}).items():
        n = sum(v for k, v in c.get("sent", {}).items() if k.startswith("retransmits:"))
        if n:
            out[role] = n
    return out


def _members_for(names: Iterable[str], topo: Topology) -> list[Member]:
    out = []
    for n in names:
        key = {"coordinator": "coord"}.get(n, n)
        key = f"r{key[5:]}" if key.startswith("rover") and key[5:].isdigit() else key
        if key not in topo.members:
            raise ValueError(f"unknown link {n!r}: expected one of {', '.join(topo.members)}")
        out.append(topo.members[key])
    return out


def run_fleet(opt: RunOptions) -> dict[str, Any]:
    """Build the namespaces, impair the links, run the fleet inside, collect, tear down (always).

    Returns the coordinator's summary with a `netns` section: the topology, the impairment as
    applied, the filter's and the kernel's counters per namespace, the delay daemon's counts."""
    info = probe(check_netem=opt.delay_via != "nfqueue")
    need_delay = opt.delay_ms > 0 or opt.jitter_ms > 0 or any(
        o.get("delay_ms", 0) > 0 or o.get("jitter_ms", 0) > 0 for o in opt.link_overrides.values())
    missing = [m for m in info["missing"] if need_delay or not m.startswith("no way to delay")]
    if missing:
        raise NotPermitted("; ".join(missing))
    delay_via = opt.delay_via
    if delay_via == "auto":
        delay_via = "netem" if info["netem"] else "nfqueue"
    if need_delay and delay_via == "netem" and not info["netem"]:
        raise NotPermitted("--delay-via netem: this kernel has no netem qdisc")
    if need_delay and delay_via == "nfqueue" and not info["nfqueue"]:
        raise NotPermitted("--delay-via nfqueue: the kernel refused an nfnetlink_queue bind: "
                           + "; ".join(info["notes"]))
    filt = info["filter"] if opt.filter == "auto" else opt.filter
    if filt == "nft" and not info["nft_drop"] or filt == "iptables" and info["filter"] != "iptables":
        raise NotPermitted(f"--filter {filt}: not usable here (" + "; ".join(info["notes"]) + ")")
    if filt == "nft" and need_delay and delay_via == "nfqueue" and not info["nft_queue"]:
        raise NotPermitted("--filter nft cannot queue packets for the delay daemon on this kernel (no nft_queue; "
                           "iptables-nft's NFQUEUE target works): " + "; ".join(info["notes"]))

    from .config import PRESETS  # here, not at the top: probe and the daemon stay stdlib-only
    n = opt.rovers or PRESETS[opt.preset].n_rovers
    topo = Topology(n, filter_kind=filt)
    for m in _members_for(opt.links or list(topo.members), topo):
        m.impairment = Impairment(opt.delay_ms, opt.jitter_ms, opt.loss)
    for name, o in opt.link_overrides.items():
        (m,) = _members_for([name], topo)
        m.impairment = Impairment(**{**asdict(m.impairment), **o})
    for name, start, dur in opt.partitions:
        (m,) = _members_for([name], topo)
        m.impairment.partitions.append((start, dur))

    logs = opt.logs or Path(tempfile.mkdtemp(prefix=f"lunarfleet-netns-{topo.id}-"))
    logs.mkdir(parents=True, exist_ok=True)
    summary_path = logs / "summary.json"
    prefix = f"lunar/netns{topo.id}"
    proto = opt.transport
    world = topo.members["world"]
    world_ep = f"{proto}/{world.addr}:{WORLD_PORT}"
    net_cfg: list[str] = []
    if proto == "quic":
        certs = make_certs(logs, [m.addr for m in topo.members.values()])
        for k, v in certs.items():
            net_cfg += ["--cfg", f"transport/link/tls/{k}:{json.dumps(v)}"]
    lossy = any(m.impairment.loss > 0 or m.impairment.partitions for m in topo.members.values())
    if proto == "udp" or lossy:
        # The shipped configs give up when the first connect fails within 5 s; a lost handshake
        # does that (Zenoh's UDP open is not retransmitted at all; QUIC's and TCP's back off past 5 s
        # at 10 % loss). Keep retrying instead: the processes wait for each other's liveliness.
        net_cfg += ["--cfg", "connect/exit_on_failure:false"]
    start_timeout = 30.0 + n / 2
    common = ["--prefix", prefix, "--preset", opt.preset, "--start-timeout", str(start_timeout)]
    if opt.rovers:
        common += ["--rovers", str(n)]
    py = [sys.executable, "-m"]
    world_argv = py + ["worldsim.server"] + common + ["-l", world_ep] + net_cfg + opt.extra_world
    if opt.retransmit_ms is not None:
        world_argv += ["--rto-ms", f"{opt.retransmit_ms:g}", "--rto-min-ms", f"{min(50.0, opt.retransmit_ms):g}"]
    procs = [Proc("world", world.ns, world_argv, logs / "world.log")]
    for i in range(n):
        m = topo.members[f"r{i}"]
        procs.append(Proc(f"rover/{i}", m.ns, py + ["rover_agent.agent", "--rover", str(i)] + common +
                          ["-e", world_ep, "-l", f"{proto}/{m.addr}:0"] + net_cfg, logs / f"rover{i}.log"))
    cm = topo.members["coord"]
    coord = Proc("coordinator", cm.ns, py + ["coordinator.coordinator", "--policy", opt.policy, "--episodes",
                                            str(opt.episodes), "--seed", str(opt.seed), "--summary",
                                            str(summary_path)] + common +
                 ["-e", world_ep, "-l", f"{proto}/{cm.addr}:0"] + net_cfg, logs / "coordinator.log")
    procs.append(coord)

    def interrupt(signum, _frame):
        raise Interrupted(signal.Signals(signum).name)

    old = {s: signal.signal(s, interrupt) for s in (signal.SIGINT, signal.SIGTERM)}
    env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"),
               PYTHONPATH=os.pathsep.join([str(ROOT)] + ([os.environ["PYTHONPATH"]] if "PYTHONPATH" in os.environ
                                                         else [])))
    daemon: subprocess.Popen | None = None
    daemon_stats: dict[str, Any] = {}
    counters: dict[str, Any] = {}
    sockets: dict[str, str] = {}
    t0 = time.perf_counter()
    try:
        topo.build()
        topo.impair(delay_via if need_delay else "none", opt.rto_min_ms)
        specs = topo.delay_specs()
        if specs and delay_via == "nfqueue":
            daemon = subprocess.Popen(
                [sys.executable, "-m", "worldsim.netns", "nfqueue", "--seed", str(opt.jitter_seed)]
                + [f"--queue={s.netns}={s.delay_ms}:{s.jitter_ms}" for s in specs],
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env,
                preexec_fn=_die_with_parent)
            line = daemon.stdout.readline()
            if not line.startswith("READY"):
                err = daemon.stderr.read()
                raise NotPermitted(f"the NFQUEUE delay daemon did not start: {line.strip()} {err.strip()}")
        procs[0].start(env)
        deadline = time.monotonic() + 30.0
        while "READY world" not in procs[0].text():
            if procs[0].poll() is not None:
                raise RunFailed(f"world exited with {procs[0].poll()} at start:\n{procs[0].tail()}")
            if time.monotonic() > deadline:
                raise RunFailed(f"world not ready after 30 s:\n{procs[0].tail()}")
            time.sleep(0.02)
        for p in procs[1:]:
            p.start(env)
        t_start = time.monotonic()
        events = sorted([(t_start + s, m, True) for m in topo.members.values() for s, _ in m.impairment.partitions]
                        + [(t_start + s + d, m, False) for m in topo.members.values()
                           for s, d in m.impairment.partitions], key=lambda e: e[0])
        deadline = t_start + opt.timeout_s
        snapshot_at = t_start + 0.3
        while coord.poll() is None:
            dead = [p for p in procs if p is not coord and p.poll() not in (None, 0)]
            if dead:
                raise RunFailed(f"{dead[0].role} exited with {dead[0].poll()} during the run:\n{dead[0].tail()}")
            if daemon is not None and daemon.poll() is not None:
                raise RunFailed(f"the NFQUEUE daemon died: {daemon.stderr.read().strip()}")
            now = time.monotonic()
            while events and events[0][0] <= now:
                _, m, on = events.pop(0)
                topo.set_partition(m, on)
            if now > snapshot_at:  # keep the fullest picture of who talks to whom (gossip links come late)
                snap = {m.name: sh(in_ns(m.ns, "ss", "-tuanp"), check=False).stdout for m in topo.members.values()}
                if sum(v.count("\n") for v in snap.values()) >= sum(v.count("\n") for v in sockets.values()):
                    sockets = snap
                snapshot_at = now + 0.5
            if now > deadline:
                raise RunFailed(f"run not done after {opt.timeout_s:.0f} s:\n{coord.tail()}")
            time.sleep(0.01)
        if coord.poll() != 0:
            raise RunFailed(f"coordinator exited with {coord.poll()}:\n{coord.tail()}")
        end = time.monotonic() + 5.0
        while any(p.poll() is None for p in procs) and time.monotonic() < end:
            time.sleep(0.02)
        counters = topo.counters()
    except RunFailed as e:
        raise RunFailed(f"{e}\n(logs kept in {logs})") from None
    finally:
        for p in procs:
            p.stop()
        if daemon is not None:
            if daemon.poll() is None:
                daemon.send_signal(signal.SIGTERM)
            try:
                out, _ = daemon.communicate(timeout=5)
                stats = [ln for ln in out.splitlines() if ln.startswith("STATS ")]
                daemon_stats = json.loads(stats[-1][6:]) if stats else {}
            except subprocess.TimeoutExpired:
                daemon.kill()
                daemon.communicate()
        topo.teardown()
        for s, h in old.items():
            signal.signal(s, h)
    wall = time.perf_counter() - t0
    summary = json.loads(summary_path.read_text())
    if opt.logs is None:
        shutil.rmtree(logs, ignore_errors=True)  # kept, and named, when the run failed
    delayed = daemon_stats.get("delayed_packets", {})
    members = {}
    for m in topo.members.values():
        members[m.name] = {"netns": m.ns, "addr": m.addr, "impairment": asdict(m.impairment),
                           "counters": counters.get(m.name, {})}
        if m.ns in delayed:
            members[m.name]["counters"]["delayed_packets"] = delayed[m.ns]
    total = {k: sum(c["counters"].get(k, 0) for c in members.values())
             for k in ("loss_dropped", "partition_dropped", "tcp_retrans_segs", "tcp_timeouts", "tcp_loss_probes")}
    summary["netns"] = {
        "transport": proto, "world_endpoint": world_ep, "filter": filt,
        "delay_via": delay_via if need_delay else None, "retransmit_ms": opt.retransmit_ms,
        "rto_min_ms": opt.rto_min_ms, "hops_per_decision": HOPS_PER_DECISION, "links": members, "totals": total,
        "world_retransmits": count_retransmits(summary).get("world", 0),
        "retransmits": count_retransmits(summary),
        "retransmits_total": sum(count_retransmits(summary).values()),
        "duplicates_total": sum(sum(d.values()) for d in summary.get("duplicates", {}).values()),
        "wall_s": round(wall, 2), "sockets": sockets}
    return summary


# --------------------------------------------------------------------------------------------
# CLI

def _parse_link(spec: str) -> tuple[str, dict[str, float]]:
    name, sep, rest = spec.partition(":")
    if not sep:
        raise argparse.ArgumentTypeError(f"--link {spec!r}: expected NAME:key=value,... e.g. r0:delay_ms=20,loss=0.1")
    vals = {}
    for kv in rest.split(","):
        k, _, v = kv.partition("=")
        if k not in ("delay_ms", "jitter_ms", "loss"):
            raise argparse.ArgumentTypeError(f"--link {spec!r}: unknown key {k!r} (delay_ms, jitter_ms, loss)")
        vals[k] = float(v)
    return name, vals


def _parse_partition(spec: str) -> tuple[str, float, float]:
    m = re.fullmatch(r"([\w/]+)@([\d.]+)\+([\d.]+)", spec)
    if not m:
        raise argparse.ArgumentTypeError(f"--partition {spec!r}: expected NAME@START+DURATION, e.g. r1@1.0+2.0")
    return m.group(1), float(m.group(2)), float(m.group(3))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m worldsim.netns", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run the fleet over impaired namespace links; print its summary")
    r.add_argument("--policy", default="bfs")
    r.add_argument("--preset", default="paper")
    r.add_argument("--episodes", type=int, default=1)
    r.add_argument("--seed", type=int, default=1000)
    r.add_argument("--rovers", type=int)
    r.add_argument("--transport", choices=("tcp", "udp", "quic"), default="tcp", help="Zenoh link protocol")
    r.add_argument("--delay-ms", type=float, default=0.0, help="egress delay of each link (one way, per hop)")
    r.add_argument("--jitter-ms", type=float, default=0.0, help="egress delay jitter (normal, seeded; order kept)")
    r.add_argument("--loss", type=float, default=0.0, help="egress drop probability of each link")
    r.add_argument("--links", help="comma-separated members the above apply to: world,coord,r0,... (default all)")
    r.add_argument("--link", action="append", default=[], type=_parse_link, metavar="NAME:key=value,...",
                   help="override one link, e.g. r0:delay_ms=20,loss=0.1 (repeatable)")
    r.add_argument("--partition", action="append", default=[], type=_parse_partition, metavar="NAME@START+DUR",
                   help="drop everything on NAME's link from START s after launch for DUR s (repeatable)")
    r.add_argument("--delay-via", choices=("auto", "netem", "nfqueue"), default="auto",
                   help="how to delay: netem where the kernel has it (auto), else the NFQUEUE daemon")
    r.add_argument("--filter", choices=("auto", "iptables", "nft"), default="auto")
    r.add_argument("--retransmit-ms", type=float, help="the world's first re-send timeout, ms (its --rto-ms; "
                   "default: the world's)")
    r.add_argument("--rto-min-ms", type=float, help="TCP rto_min on the namespace routes (Linux default 200 ms)")
    r.add_argument("--timeout", type=float, default=120.0, help="seconds for the whole run")
    r.add_argument("--logs", type=Path, help="keep the process logs here")
    r.add_argument("--json", action="store_true", help="print the summary as JSON")
    r.add_argument("--out", type=Path, help="also write the summary JSON here")
    sub.add_parser("probe", help="say what this machine permits (JSON)")
    sub.add_parser("cleanup", help="delete namespaces left behind by killed runs")
    d = sub.add_parser("nfqueue", help="the delaying NFQUEUE daemon (started by `run`)")
    d.add_argument("--queue", action="append", required=True, metavar="NETNS=DELAY_MS[:JITTER_MS]")
    d.add_argument("--queue-num", type=int, default=0)
    d.add_argument("--seed", type=int, default=0)
    return p


def print_run(s: dict[str, Any]) -> None:
    r, nn = s["response_us"], s["netns"]
    imp = {k: v["impairment"] for k, v in nn["links"].items()}
    first = next(iter(imp.values()))
    print(f"{s['n_rovers']} rovers, {s['preset']}, {s['policy']} over {nn['transport']} in namespaces "
          f"(delay {first['delay_ms']} ms via {nn['delay_via']}, loss {first['loss']}, filter {nn['filter']}): "
          f"success {s['success_rate']:.0%}, {s['decisions']} decisions, {s['decisions_per_s']:.1f} decisions/s")
    if r.get("n"):
        print(f"  response p50 {r['p50'] / 1e3:.1f} ms, p99 {r['p99'] / 1e3:.1f} ms, max {r['max'] / 1e3:.1f} ms")
    t = nn["totals"]
    print(f"  kernel: dropped {t['loss_dropped']} (loss) + {t['partition_dropped']} (partition); TCP retransmitted "
          f"{t['tcp_retrans_segs']} segments ({t['tcp_timeouts']} timeouts); fleet re-sent "
          f"{nn['retransmits_total']} messages (world {nn['world_retransmits']}), duplicates {nn['duplicates_total']}; "
          f"{nn['wall_s']} s")


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.cmd == "probe":
        info = probe()
        print(json.dumps(info, indent=1))
        return EXIT_NOT_PERMITTED if info["missing"] else 0
    if args.cmd == "cleanup":
        print(json.dumps({"removed": cleanup_leftovers()}))
        return 0
    if args.cmd == "nfqueue":
        specs = []
        for q in args.queue:
            ns, _, rest = q.partition("=")
            d, _, j = rest.partition(":")
            specs.append(DelaySpec(ns, float(d), float(j or 0)))
        try:
            stats = run_delay_daemon(specs, args.seed, args.queue_num)
        except OSError as e:
            print(f"NOT PERMITTED nfqueue: {e}", flush=True)
            return EXIT_NOT_PERMITTED
        print("STATS " + json.dumps(stats), flush=True)
        return 0
    opt = RunOptions(policy=args.policy, preset=args.preset, episodes=args.episodes, seed=args.seed,
                     rovers=args.rovers, transport=args.transport, delay_ms=args.delay_ms, jitter_ms=args.jitter_ms,
                     loss=args.loss, links=args.links.split(",") if args.links else None,
                     link_overrides=dict(args.link), partitions=list(args.partition), delay_via=args.delay_via,
                     filter=args.filter, retransmit_ms=args.retransmit_ms, rto_min_ms=args.rto_min_ms,
                     timeout_s=args.timeout, logs=args.logs)
    try:
        summary = run_fleet(opt)
    except NotPermitted as e:
        print(f"not permitted here: {e}", file=sys.stderr)
        return EXIT_NOT_PERMITTED
    except (RunFailed, RuntimeError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_RUN_FAILED
    except Interrupted as e:
        print(f"{e}: stopped, namespaces removed", file=sys.stderr)
        return 130
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(summary, indent=1))
    if args.json:
        print(json.dumps(summary, indent=1))
    else:
        print_run(summary)
    return 0 if summary.get("success_rate", 0) == 1.0 else 1


if __name__ == "__main__":
    sys.exit(main())
