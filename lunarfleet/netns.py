"""`lunarfleet netns`: the whole fleet in network namespaces, over links the kernel impairs
(`radio/kernel_links.py` builds the namespaces, filters and the delay daemon; docs/kernel_impairment.md).

One process per namespace, each behind its own veth link; loss and partitions are the kernel's
packet filter's, delay is netem's or the NFQUEUE daemon's (`lunarfleet netns nfqueue`, started
by `run`), so the fleet's transport reacts as it would on a real lossy, slow radio link.

    lunarfleet netns probe                       # what this machine permits
    lunarfleet netns run --delay 10ms --json    # one bfs episode over 10 ms links
    lunarfleet netns run --loss 0.05 --retransmit 200ms
    lunarfleet netns run --partition r1@1.0+2.0  # cut rover 1 off for 2 s after 1 s
    lunarfleet netns run --two-hosts --episodes 2  # world + router | rovers + coordinator (docs/cluster.md)
    lunarfleet netns cleanup                     # remove namespaces left by a killed run

Needs root, `ip` (iproute2) with netns and veth, and iptables or nft; where something is
missing it says which and exits with code 3.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from lunarfleet.fleet import Child, Fleet, FleetError, Interrupted, interrupted_by_signals
from radio.cli_types import non_negative_int, non_negative_ms, non_negative_s, positive_int, positive_ms, positive_s, probability
from radio.kernel_links import (DelaySpec, Impairment, Member, NotPermitted, Topology, cleanup_leftovers, in_ns, probe,
                                run_delay_daemon, sh)
from radio.lifecycle import add_subcommand, die_with_parent, main_of
from radio.run_flags import RTO_MIN_MS, run_argv, run_values
from worldsim.run import episodes_path, read_episodes

WORLD_PORT = 7447
EXIT_NOT_PERMITTED = 3
EXIT_RUN_FAILED = 2
HOPS_PER_DECISION = 4  # world→rover→coordinator→rover→world

ROOT = Path(__file__).resolve().parents[1]


class RunFailed(RuntimeError):
    """The fleet did not finish inside the namespaces; the message names the process and its log tail."""


# --------------------------------------------------------------------------------------------
# the fleet inside the namespaces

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
    two_hosts: bool = False  # world + router in one namespace, rovers + coordinator in another (docs/cluster.md)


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


def check_permitted(opt: RunOptions) -> tuple[str, str, bool]:
    """(how to delay, which packet filter, whether anything is delayed) as this machine permits
    them for `opt`; NotPermitted names what is missing."""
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
    return delay_via, filt, need_delay


def build_topology(opt: RunOptions, n: int, filt: str) -> Topology:
    """The namespaces (not yet made) with every link's impairment and partitions as `opt` asks."""
    if opt.two_hosts and opt.transport != "tcp":
        raise ValueError("--two-hosts joins the hosts with the shipped router and client configs, which are tcp")
    topo = Topology(0 if opt.two_hosts else n, filter_kind=filt)
    for m in _members_for(opt.links or list(topo.members), topo):
        m.impairment = Impairment(opt.delay_ms, opt.jitter_ms, opt.loss)
    for name, o in opt.link_overrides.items():
        (m,) = _members_for([name], topo)
        m.impairment = Impairment(**{**asdict(m.impairment), **o})
    for name, start, dur in opt.partitions:
        (m,) = _members_for([name], topo)
        m.impairment.partitions.append((start, dur))
    return topo


def net_config(opt: RunOptions, topo: Topology, logs: Path) -> list[str]:
    """The Zenoh config flags every process in the namespaces gets."""
    out: list[str] = []
    if opt.transport == "quic":
        certs = make_certs(logs, [m.addr for m in topo.members.values()])
        for k, v in certs.items():
            out += ["--cfg", f"transport/link/tls/{k}:{json.dumps(v)}"]
    lossy = any(m.impairment.loss > 0 or m.impairment.partitions for m in topo.members.values())
    if opt.transport == "udp" or lossy:
        # The shipped configs give up when the first connect fails within 5 s; a lost handshake
        # does that (Zenoh's UDP open is not retransmitted at all; QUIC's and TCP's back off past 5 s
        # at 10 % loss). Keep retrying instead: the processes wait for each other's liveliness.
        out += ["--cfg", "connect/exit_on_failure:false"]
    return out


def build_fleet(opt: RunOptions, topo: Topology, n: int, world_ep: str, net_cfg: list[str],
                summary_path: Path) -> Fleet:
    """The children, each in its namespace, in start order (the router and the world first, the
    coordinator last); their run flags spelled from radio.run_flags' one declaration."""
    logs = summary_path.parent
    values = run_values(opt, rovers=n if opt.rovers else None, start_timeout=30.0 + n / 2)
    rto = {} if opt.retransmit_ms is None else {"rto_ms": opt.retransmit_ms,
                                                 "rto_min_ms": min(RTO_MIN_MS, opt.retransmit_ms)}  # the world's only
    session = ["--prefix", f"lunar/netns{topo.id}"]
    py = [sys.executable, "-m"]

    def child(role: str, ns: str, argv: list[str], log: str) -> Child:
        return Child(role, in_ns(ns, *py, *argv), logs / log, cwd=ROOT)

    world, cm = topo.members["world"], topo.members["coord"]
    fleet = Fleet()
    if opt.two_hosts:  # as on two machines: the shipped configs unchanged, every process a client of the router
        fleet.children.append(child("router", world.ns, ["radio.router", "-c", "router"] + session, "router.log"))
    world_net = ["-c", "client"] if opt.two_hosts else ["-l", world_ep]  # a client of the router beside it
    fleet.children.append(child("world", world.ns, ["worldsim.server"] + session + run_argv("world", values | rto)
                                + world_net + net_cfg + opt.extra_world, "world.log"))
    for i in range(n):
        m = cm if opt.two_hosts else topo.members[f"r{i}"]
        net = ["-c", "client", "-e", world_ep] if opt.two_hosts else ["-e", world_ep, "-l", f"{opt.transport}/{m.addr}:0"]
        fleet.children.append(child(f"rover/{i}", m.ns, ["rover_agent.agent", "--rover", str(i)] + session
                                    + run_argv("rover", values) + net + net_cfg, f"rover{i}.log"))
    net = ["-c", "client", "-e", world_ep] if opt.two_hosts else ["-e", world_ep, "-l", f"{opt.transport}/{cm.addr}:0"]
    fleet.children.append(child("coordinator", cm.ns, ["coordinator.coordinator", "--policy", opt.policy, "--episodes",
                                                       str(opt.episodes), "--seed", str(opt.seed), "--summary",
                                                       str(summary_path)] + session + run_argv("coordinator", values)
                                + net + net_cfg, "coordinator.log"))
    return fleet


def start_delay_daemon(specs: list[DelaySpec], seed: int, env: dict[str, str]) -> subprocess.Popen:
    """The NFQUEUE daemon, once it says READY; NotPermitted with its own words if it cannot bind."""
    daemon = subprocess.Popen(
        [sys.executable, "-m", "lunarfleet.netns", "nfqueue", "--seed", str(seed)]
        + [f"--queue={s.netns}={s.delay_ms}:{s.jitter_ms}" for s in specs],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env, preexec_fn=die_with_parent)
    line = daemon.stdout.readline()
    if not line.startswith("READY"):
        err = daemon.stderr.read()
        raise NotPermitted(f"the NFQUEUE delay daemon did not start: {line.strip()} {err.strip()}")
    return daemon


def stop_delay_daemon(daemon: subprocess.Popen) -> dict[str, Any]:
    """SIGTERM, then its last STATS line (empty if it printed none or had to be killed)."""
    if daemon.poll() is None:
        daemon.send_signal(signal.SIGTERM)
    try:
        out, _ = daemon.communicate(timeout=5)
    except subprocess.TimeoutExpired:
        daemon.kill()
        daemon.communicate()
        return {}
    stats = [ln for ln in out.splitlines() if ln.startswith("STATS ")]
    return json.loads(stats[-1][6:]) if stats else {}


def watch(fleet: Fleet, topo: Topology, opt: RunOptions, daemon: subprocess.Popen | None,
          env: dict[str, str]) -> dict[str, str]:
    """Start the children and see the run through: the partitions switched on time, any death a
    RunFailed. Returns the fullest snapshot of the namespaces' sockets (who talks to whom)."""
    coord = fleet.children[-1]
    first = [c for c in fleet.children if c.role in ("router", "world")]  # the others connect to them
    for c in first:
        c.start(env)
        c.wait_ready()
    for c in fleet.children[len(first):]:
        c.start(env)
    t_start = time.monotonic()
    events = sorted([(t_start + s, m, True) for m in topo.members.values() for s, _ in m.impairment.partitions]
                    + [(t_start + s + d, m, False) for m in topo.members.values()
                       for s, d in m.impairment.partitions], key=lambda e: e[0])
    deadline, snapshot_at, sockets = t_start + opt.timeout_s, t_start + 0.3, {}
    while coord.poll() is None:
        dead = [c for c in fleet.children if c is not coord and c.poll() not in (None, 0)]
        if dead:
            raise RunFailed(f"{dead[0].role} exited with {dead[0].rc} during the run:\n{dead[0].tail()}")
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
    if coord.rc != 0:
        raise RunFailed(f"coordinator exited with {coord.rc}:\n{coord.tail()}")
    fleet.wait([c for c in fleet.children if c.role != "router"], 5.0)
    return sockets


def fleet_env() -> dict[str, str]:
    """The children's environment: unbuffered logs, one BLAS thread, this tree importable inside the namespaces."""
    return dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"),
                PYTHONPATH=os.pathsep.join([str(ROOT)] + ([os.environ["PYTHONPATH"]] if "PYTHONPATH" in os.environ
                                                          else [])))


def run_fleet(opt: RunOptions) -> dict[str, Any]:
    """Build the namespaces, impair the links, run the fleet inside, collect, tear down (always).

    Returns the coordinator's summary with a `netns` section: the topology, the impairment as
    applied, the filter's and the kernel's counters per namespace, the delay daemon's counts."""
    delay_via, filt, need_delay = check_permitted(opt)
    from worldsim.config import PRESETS  # here, not at the top: probe and the daemon stay stdlib-only
    n = opt.rovers or PRESETS[opt.preset].n_rovers
    topo = build_topology(opt, n, filt)
    logs = opt.logs or Path(tempfile.mkdtemp(prefix=f"lunarfleet-netns-{topo.id}-"))
    logs.mkdir(parents=True, exist_ok=True)
    summary_path = logs / "summary.json"
    world_ep = f"{opt.transport}/{topo.members['world'].addr}:{WORLD_PORT}"
    fleet = build_fleet(opt, topo, n, world_ep, net_config(opt, topo, logs), summary_path)
    daemon: subprocess.Popen | None = None
    daemon_stats: dict[str, Any] = {}
    env = fleet_env()
    t0 = time.perf_counter()
    with interrupted_by_signals():
        try:
            topo.build()
            topo.impair(delay_via if need_delay else "none", opt.rto_min_ms)
            specs = topo.delay_specs()
            if specs and delay_via == "nfqueue":
                daemon = start_delay_daemon(specs, opt.jitter_seed, env)
            sockets = watch(fleet, topo, opt, daemon, env)
            counters = topo.counters()
        except (RunFailed, FleetError) as e:
            raise RunFailed(f"{e}\n(logs kept in {logs})") from None
        finally:
            fleet.stop(3.0)
            if daemon is not None:
                daemon_stats = stop_delay_daemon(daemon)
            topo.teardown()
    wall = time.perf_counter() - t0
    summary = json.loads(summary_path.read_text())
    # a namespace run is a few episodes: they are read back whole, as the launcher's --json lists them
    summary["episodes"] = list(read_episodes(episodes_path(summary_path)))
    if opt.logs is None:
        shutil.rmtree(logs, ignore_errors=True)  # kept, and named, when the run failed
    summary["netns"] = {
        "transport": opt.transport, "world_endpoint": world_ep, "filter": filt, "two_hosts": opt.two_hosts,
        "delay_via": delay_via if need_delay else None, "retransmit_ms": opt.retransmit_ms,
        "rto_min_ms": opt.rto_min_ms, "hops_per_decision": HOPS_PER_DECISION, **link_counts(topo, counters, daemon_stats),
        "world_retransmits": count_retransmits(summary).get("world", 0),
        "retransmits": count_retransmits(summary),
        "retransmits_total": sum(count_retransmits(summary).values()),
        "duplicates_total": sum(sum(d.values()) for d in summary.get("duplicates", {}).values()),
        "wall_s": round(wall, 2), "sockets": sockets}
    return summary


def link_counts(topo: Topology, counters: dict[str, Any], daemon_stats: dict[str, Any]) -> dict[str, Any]:
    """`links`: each member's namespace, address, impairment and counters (the daemon's delayed
    packets among them); `totals`: the counters summed over the members."""
    delayed = daemon_stats.get("delayed_packets", {})
    members = {}
    for m in topo.members.values():
        members[m.name] = {"netns": m.ns, "addr": m.addr, "impairment": asdict(m.impairment),
                           "counters": counters.get(m.name, {})}
        if m.ns in delayed:
            members[m.name]["counters"]["delayed_packets"] = delayed[m.ns]
    total = {k: sum(c["counters"].get(k, 0) for c in members.values())
             for k in ("loss_dropped", "partition_dropped", "tcp_retrans_segs", "tcp_timeouts", "tcp_loss_probes")}
    return {"links": members, "totals": total}


# --------------------------------------------------------------------------------------------
# the command

def _parse_link(spec: str) -> tuple[str, dict[str, float]]:
    """NAME:delay=20ms,jitter=5ms,loss=0.1 -> (NAME, {delay_ms: 20, jitter_ms: 5, loss: 0.1})."""
    name, sep, rest = spec.partition(":")
    if not sep:
        raise argparse.ArgumentTypeError(f"--link {spec!r}: expected NAME:key=value,... e.g. r0:delay=20ms,loss=0.1")
    vals = {}
    for kv in rest.split(","):
        k, _, v = kv.partition("=")
        if k in ("delay", "jitter"):
            vals[f"{k}_ms"] = non_negative_ms(v)
        elif k == "loss":
            vals[k] = probability(v)
        else:
            raise argparse.ArgumentTypeError(f"--link {spec!r}: unknown key {k!r} (delay, jitter, loss)")
    return name, vals


def _parse_partition(spec: str) -> tuple[str, float, float]:
    """NAME@START+DURATION (times as every flag reads them; bare: seconds) -> (NAME, start s, duration s)."""
    m = re.fullmatch(r"([\w/]+)@([^+]+)\+(.+)", spec)
    try:
        return m.group(1), non_negative_s(m.group(2)), positive_s(m.group(3))
    except (AttributeError, argparse.ArgumentTypeError):
        raise argparse.ArgumentTypeError(f"--partition {spec!r}: expected NAME@START+DURATION, e.g. r1@1.0+2.0 "
                                         "or r1@500ms+2s") from None


def configure_parser(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run the fleet over impaired namespace links; print its summary")
    r.add_argument("--policy", default="bfs", help="policy name or checkpoint path, as for launch")
    r.add_argument("--preset", default="paper", help="the world (worldsim/config.py)")
    r.add_argument("--episodes", type=positive_int, default=1, help="episodes to run, one map each")
    r.add_argument("--seed", type=non_negative_int, default=1000, help="episode k runs map seed SEED + k")
    r.add_argument("--rovers", type=positive_int, help="number of rovers (default: the preset's)")
    r.add_argument("--transport", choices=("tcp", "udp", "quic"), default="tcp", help="Zenoh link protocol")
    r.add_argument("--delay", type=non_negative_ms, default=0.0, metavar="DURATION",
                   help="egress delay of each link (one way, per hop), e.g. 20ms (default: 0)")
    r.add_argument("--jitter", type=non_negative_ms, default=0.0, metavar="DURATION",
                   help="egress delay jitter (normal, seeded; order kept), e.g. 5ms (default: 0)")
    r.add_argument("--loss", type=probability, default=0.0, help="egress drop probability of each link")
    r.add_argument("--links", help="comma-separated members the above apply to: world,coord,r0,... (default all)")
    r.add_argument("--link", action="append", default=[], type=_parse_link, metavar="NAME:key=value,...",
                   help="override one link, e.g. r0:delay=20ms,loss=0.1 (repeatable)")
    r.add_argument("--partition", action="append", default=[], type=_parse_partition, metavar="NAME@START+DUR",
                   help="drop everything on NAME's link from START s after launch for DUR s (repeatable)")
    r.add_argument("--delay-via", choices=("auto", "netem", "nfqueue"), default="auto",
                   help="how to delay: netem where the kernel has it (auto), else the NFQUEUE daemon")
    r.add_argument("--filter", choices=("auto", "iptables", "nft"), default="auto",
                   help="the packet filter for loss and partitions (auto: whichever the kernel has)")
    r.add_argument("--retransmit", type=positive_ms, metavar="DURATION", help="the world's first re-send timeout, "
                   "e.g. 100ms (its --rto-ms; default: the world's)")
    r.add_argument("--rto-min", type=non_negative_ms, metavar="DURATION",
                   help="TCP rto_min on the namespace routes, e.g. 50ms (default: Linux's, 200ms)")
    r.add_argument("--timeout", type=positive_s, default=120.0, help="seconds for the whole run")
    r.add_argument("--logs", type=Path, help="keep the process logs here")
    r.add_argument("--json", action="store_true", help="print the summary as JSON")
    r.add_argument("--out", type=Path, help="also write the summary JSON here")
    r.add_argument("--two-hosts", action="store_true",
                   help="two namespaces as two hosts: world and a router (shipped router.json5) in one, rovers and "
                        "coordinator in the other, every process a client (client.json5) of the router "
                        "(docs/cluster.md)")
    sub.add_parser("probe", help="say what this machine permits (JSON)")
    sub.add_parser("cleanup", help="delete namespaces left behind by killed runs")
    d = sub.add_parser("nfqueue", help="the delaying NFQUEUE daemon (started by `run`)")
    d.add_argument("--queue", action="append", required=True, metavar="NETNS=DELAY_MS[:JITTER_MS]",
                   help="delay this namespace's queued packets (repeatable; `run` passes one per member)")
    d.add_argument("--queue-num", type=non_negative_int, default=0, help="the NFQUEUE number to bind")
    d.add_argument("--seed", type=non_negative_int, default=0, help="seed of the jitter")
    p.set_defaults(func=run)


def register(sub: argparse._SubParsersAction) -> None:
    add_subcommand(sub, "netns", "run the fleet over kernel-impaired links in network namespaces (root)", __doc__,
                   configure_parser)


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


def run(args: argparse.Namespace) -> int:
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
                     rovers=args.rovers, transport=args.transport, delay_ms=args.delay, jitter_ms=args.jitter,
                     loss=args.loss, links=args.links.split(",") if args.links else None,
                     link_overrides=dict(args.link), partitions=list(args.partition), delay_via=args.delay_via,
                     filter=args.filter, retransmit_ms=args.retransmit, rto_min_ms=args.rto_min,
                     timeout_s=args.timeout, logs=args.logs, two_hosts=args.two_hosts)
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



def main(argv: list[str] | None = None) -> int:
    return main_of("python -m lunarfleet.netns", __doc__, configure_parser, argv)


if __name__ == "__main__":
    sys.exit(main())
