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
  (`lunarfleet netns nfqueue`) that holds each packet and accepts it after the delay.
  The daemon speaks nfnetlink_queue over a raw netlink socket (stdlib only, no C extension),
  one socket per namespace, opened with setns(2).

The kernel's random drop is not seeded (the message-level impairment is); delay jitter is.

The fleet run inside the namespaces, and its command, are `lunarfleet/netns.py`
(`lunarfleet netns probe|run|cleanup`).

Needs root, `ip` (iproute2) with netns and veth, and iptables or nft (`apt-get install
iptables`); delay also needs the kernel's nfnetlink_queue (or netem). Where something is
missing it says which and exits with code 3.
"""
from __future__ import annotations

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
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

NS_PREFIX = "lfk"  # every namespace this module creates starts with it (cleanup relies on that)
SUBNET = "10.201.0"
IFACE = "eth0"  # the link's end inside each member namespace


class NotPermitted(RuntimeError):
    """This machine (or user) cannot build namespaces / filter rules / queues; the message says what."""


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


def setns(fd: int) -> None:
    """setns(2) for the calling thread's network namespace (os.setns is Python 3.12+)."""
    if _libc.setns(fd, CLONE_NEWNET) != 0:
        e = ctypes.get_errno()
        raise OSError(e, f"setns: {os.strerror(e)}")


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
