"""`lunarfleet launch`: the whole fleet as real processes on this machine, one command.

Starts the world server, the recorder (with --record), one rover agent per rover and
the coordinator, each its own OS process with its own Zenoh session, on a fresh key
prefix and a free loopback port; waits for the episodes; prints a summary (`--json`:
per-episode metrics, response-time percentiles and parts, decisions/s, drops by
reason, memory per process, the recording check); shuts everything down.

Link impairment (--delay, --jitter, --loss, --burst, --duplicate, --reorder, per-link
--link overrides, or --impair FILE) is applied by each sender's publishers, seeded by
--impair-seed; the summary counts what the links and the protocol did (re-sends,
duplicates, stale drops, safe stops, the world's applied actions against the decisions).
With --restart-on-crash a child that dies (kill -9 included) is started again and
resynchronises from the world; a restarted recorder writes FILE.restartK.mcap.

Ctrl-C / SIGTERM stop every child (SIGTERM, then SIGKILL after --grace-s) and the
recorder finalises its file; children also get SIGTERM if the launcher itself dies
(Linux PR_SET_PDEATHSIG), so no process outlives a run.

    lunarfleet launch --preset paper --policy bfs --episodes 3 --record out/demo.mcap --png out/demo.png
    lunarfleet launch --episodes 5 --delay 20ms --jitter 5ms --loss 0.1 --link 'coordinator->rover/1:loss=0.3'
"""
from __future__ import annotations

import argparse
import ctypes
import json
import os
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from policies.registry import PLANNER, PRESET_DEFAULTS, check_fits, default_policy, known_policies
from radio.impairment import JITTER_DISTS, LINKS, ImpairmentConfig, parse_link_override
from radio.lifecycle import add_subcommand
from radio.session import CONFIG_DIR, spin_seconds
from radio.viewer import parse_address
from worldsim.config import PRESETS
from worldsim.server import run_config

PR_SET_PDEATHSIG = 1


MAX_RESTARTS = 20  # per child: a child that keeps dying is a bug, not a fault to ride out


class LaunchError(RuntimeError):
    pass


class Interrupted(Exception):
    pass


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _die_with_parent() -> None:
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:
        pass  # not Linux: the signal handlers still stop the children


def rss_mib(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


@dataclass
class Child:
    role: str
    argv: list[str]
    log: Path
    proc: subprocess.Popen | None = None
    rss_peak: float = 0.0
    rc: int | None = None
    restarts: int = 0

    def start(self, env: dict[str, str]) -> None:
        self.rc = None
        with open(self.log, "ab") as out:
            self.proc = subprocess.Popen(self.argv, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                         env=env, preexec_fn=_die_with_parent)

    def poll(self) -> int | None:
        if self.proc is not None and self.rc is None:
            self.rss_peak = max(self.rss_peak, rss_mib(self.proc.pid))
            self.rc = self.proc.poll()
        return self.rc

    def tail(self, n: int = 15) -> str:
        try:
            return "\n".join(self.log.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""


@dataclass
class Fleet:
    """The children of one run and how to stop them."""

    children: list[Child] = field(default_factory=list)

    def alive(self) -> list[Child]:
        return [c for c in self.children if c.poll() is None]

    def wait(self, children: list[Child], timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while any(c.poll() is None for c in children):
            if time.monotonic() > deadline:
                return False
            time.sleep(0.02)
        return True

    def stop(self, grace_s: float) -> None:
        """SIGTERM the fleet (the recorder last, so it records the others' goodbyes), then SIGKILL."""
        first = [c for c in self.children if c.role != "recorder" and c.proc is not None]
        last = [c for c in self.children if c.role == "recorder" and c.proc is not None]
        for group in (first, last):
            for c in group:
                if c.poll() is None:
                    c.proc.send_signal(signal.SIGTERM)
            if not self.wait(group, grace_s):
                for c in group:
                    if c.poll() is None:
                        c.proc.kill()
                self.wait(group, 2.0)
        for c in self.children:
            if c.proc is not None:
                c.proc.wait()
                c.rc = c.proc.returncode


def wait_ready(child: Child, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if f"READY {child.role}" in child.log.read_text(errors="replace"):
            return
        if child.poll() is not None:
            raise LaunchError(f"{child.role} exited with {child.rc} at start:\n{child.tail()}")
        time.sleep(0.01)
    raise LaunchError(f"{child.role} not ready after {timeout:.0f} s:\n{child.tail()}")


def check_recording(path: Path, world_sent: dict[str, int], prefix: str, impaired: bool = False) -> dict[str, Any]:
    """Did the recorder keep every message the world sent? (per key expression). On impaired
    links the recorder, like any receiver, gets what the link delivered, so only the world's
    unimpaired keys (events, starts, maps, results) are checked then."""
    from radio.recorder import read_recording
    from radio.wire import Keys

    rec, keys = read_recording(path), Keys(prefix)
    counts: dict[str, int] = {}
    for m in rec.messages:
        t = rec.topic(m)
        counts[t] = counts.get(t, 0) + 1
    missing = {k: n - counts.get(k, 0) for k, n in world_sent.items()
               if "/" in k and counts.get(k, 0) < n and not (impaired and keys.link_of(k))}
    return {"path": str(path), "complete": rec.complete, "messages": len(rec.messages), "channels": len(rec.channels),
            "bytes": rec.bytes_total, "world_messages_missing": missing, "ok": rec.complete and not missing,
            "description": rec.describe()}


def draw_pngs(summary: dict[str, Any], cfg, png: Path) -> list[str]:
    """Re-simulate each episode's actions in process and draw its paths (episode 0 at png)."""
    try:
        from worldsim import render
    except ImportError:
        return []
    from worldsim.engine import World

    out = []
    for ep in summary["episodes"]:
        world = World.from_seed(cfg, ep["seed"])
        for a in ep["actions"]:
            world.step(a)
        path = png if ep["episode"] == 0 else png.with_name(f"{png.stem}-ep{ep['episode']}{png.suffix}")
        path.parent.mkdir(parents=True, exist_ok=True)
        outcome = "success" if world.metrics.success else "failure"
        render.save_png(world.map, world.trajectory, path,
                        title=f"{summary['preset']} seed {ep['seed']}: {summary['policy']}, {outcome} "
                              f"in {world.metrics.decisions} decisions")
        out.append(str(path))
    return out


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rovers", type=int, help="number of rovers (default: the preset's)")
    p.add_argument("--preset", default="paper", choices=sorted(PRESETS))
    p.add_argument("--policy", help="policy name or checkpoint path (default: the preset's best shipped policy, "
                                    f"{PRESET_DEFAULTS}, or {PLANNER} where that does not fit the world; "
                                    f"known: {', '.join(known_policies())})")
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--seed", type=int, default=1000, help="episode k runs map seed SEED + k")
    p.add_argument("--max-decisions", type=int, help="episode decision cap (default: the preset's)")
    p.add_argument("--record", type=Path, metavar="FILE.mcap", help="record every message to this MCAP file")
    p.add_argument("--json", type=Path, metavar="FILE", help="write the run summary as JSON")
    p.add_argument("--png", type=Path, metavar="FILE", help="draw each episode's paths (episode 0 here)")
    p.add_argument("--live", metavar="[HOST:]PORT", help="serve the run to the Foxglove app over WebSocket while it runs "
                                                        "(a viewer process of its own; docs/live.md)")
    p.add_argument("--topology", choices=("peer", "router"), default="peer",
                   help="peer: direct peer links on loopback (default); router: every process a client of a router")
    p.add_argument("--secure", type=Path, metavar="CERTS_DIR",
                   help="mutual TLS on every link and the shipped ACL (acl_peer.json5, or acl_router.json5 + "
                        "tls_client.json5); CERTS_DIR from scripts/make_test_certs.sh CERTS_DIR N_ROVERS (docs/security.md)")
    p.add_argument("--port", type=int, help="loopback port of the world server (or router); default: a free one")
    p.add_argument("--run", help="run name, i.e. key prefix lunar/<run> (default: a fresh one)")
    p.add_argument("--no-blender-sync", action="store_true", help="send the policy's actions unchanged")
    p.add_argument("--logs", type=Path, help="directory for the children's logs (default: a temporary one, "
                                             "removed after a clean run)")
    p.add_argument("--timeout", type=float, default=3600.0, help="abort the run after this many seconds")
    p.add_argument("--start-timeout", type=float, help="seconds the processes wait for each other (default 30 + N/2)")
    p.add_argument("--grace-s", type=float, default=5.0, help="seconds between SIGTERM and SIGKILL when stopping")
    p.add_argument("--child-arg", action="append", default=[], metavar="ARG",
                   help="extra argument for every child (e.g. --child-arg=-v)")
    p.add_argument("--restart-on-crash", action="store_true",
                   help="start a child that dies (any signal or error) again; it resynchronises from the world")
    p.add_argument("--rejoin-timeout", type=float, default=60.0,
                   help="seconds the coordinator waits for a vanished rover before stopping the run")
    p.add_argument("--hold-s", type=float, help="rovers' safe-stop timeout (default: the rover's, 0.5 s)")
    p.add_argument("--rto-ms", type=float, help="first retransmission timeout of the world and the coordinator "
                                              "(default 200; then adaptive, RFC 6298)")
    g = p.add_argument_group("link impairment", "applied to every decision link (" + ", ".join(LINKS) + ") unless "
                             "--link narrows it; durations take us/ms/s (bare numbers are ms)")
    g.add_argument("--delay", help="fixed one-way delay per message, e.g. 20ms")
    g.add_argument("--jitter", help="jitter around the delay, e.g. 5ms")
    g.add_argument("--jitter-dist", choices=JITTER_DISTS,
                   help="uniform: delay +- jitter; normal: N(delay, jitter), cut at 0")
    g.add_argument("--loss", type=float, help="independent loss probability per message")
    g.add_argument("--burst", metavar="P,R[,H]", help="Gilbert-Elliott bursty loss: good->bad P, bad->good R, "
                                                      "loss in the bad state H (default 1)")
    g.add_argument("--duplicate", type=float, help="probability a message is delivered twice")
    g.add_argument("--reorder", type=float, help="probability a message is held back and overtaken")
    g.add_argument("--link", action="append", default=[], metavar="LINK:K=V,...",
                   help="per-link override, e.g. 'rover->world:loss=0.2' or 'coordinator->rover/1:delay=50ms' "
                        "(repeatable)")
    g.add_argument("--impair", type=Path, metavar="FILE", help="impairment config (JSON5: seed, default, links); "
                                                                "the flags above override its default")
    g.add_argument("--copies", type=int, default=1, metavar="N",
                   help="protocol redundancy: every decision-loop message sent N times (default 1)")
    g.add_argument("--impair-seed", type=int, help="seed of the links' random fates (default: the file's, or 0)")
    p.add_argument("--spin-us", type=float, default=0.0, metavar="US",
                   help="every process polls its next decision-loop message for up to US microseconds before sleeping: "
                        "lower response time for CPU (2-core VM: response p50 -25%% at 1000, benchmarks/bench_fleet.py; "
                        "default 0)")
    p.set_defaults(func=run)


def impairment_from_args(args: argparse.Namespace) -> ImpairmentConfig:
    """The run's impairment: --impair FILE, its default replaced by the flags given, then the
    --link overrides; ImpairmentError names a bad setting."""
    cfg = ImpairmentConfig.load(args.impair) if args.impair else ImpairmentConfig()
    flags = {"delay": args.delay, "jitter": args.jitter, "dist": args.jitter_dist, "loss": args.loss,
             "burst": args.burst, "duplicate": args.duplicate, "reorder": args.reorder}
    cfg = cfg.with_default({k: v for k, v in flags.items() if v is not None})
    for text in args.link:
        cfg = cfg.with_link(*parse_link_override(text))
    if args.impair_seed is not None:
        cfg = ImpairmentConfig(cfg.default, cfg.links, args.impair_seed)
    return cfg


def register(sub: argparse._SubParsersAction) -> None:
    add_subcommand(sub, "launch", "run the whole fleet (world, rovers, coordinator, recorder) as processes",
                   __doc__, configure_parser)


def build_fleet(args: argparse.Namespace, n_rovers: int, prefix: str, port: int, logs: Path,
                summary_path: Path, impairment: ImpairmentConfig) -> tuple[Fleet, Child | None]:
    py = [sys.executable, "-m"]
    endpoint = f"{'tls' if args.secure else 'tcp'}/127.0.0.1:{port}"
    start_timeout = args.start_timeout or 30.0 + n_rovers / 2
    common = ["--prefix", prefix, "--preset", args.preset, "--rovers", str(n_rovers),
              "--start-timeout", str(start_timeout)] + args.child_arg
    if impairment.active:
        common += ["--impair", impairment.to_json()]
    if args.copies > 1:
        common += ["--copies", str(args.copies)]
    if args.spin_us:
        common += ["--spin-us", str(args.spin_us)]
    rto = ["--rto-ms", str(args.rto_ms), "--rto-min-ms", str(min(50.0, args.rto_ms))] if args.rto_ms else []
    if args.record:
        common.append("--expect-recorder")
    secure = (lambda name: ["-c", str(CONFIG_DIR / name), "--tls-certs", str(args.secure.resolve())]) \
        if args.secure else (lambda name: [])
    if args.topology == "router":
        client = secure("tls_client.json5") or ["-m", "client"]
        world_net, net = client + ["-e", endpoint], client + ["-e", endpoint]
    else:
        world_net, net = secure("acl_peer.json5") + ["-l", endpoint], secure("acl_peer.json5") + ["-e", endpoint]
    fleet = Fleet()
    router = None
    if args.topology == "router":
        router = Child("router", py + ["radio.router"] + secure("acl_router.json5") +
                       ["-l", endpoint, "--prefix", prefix], logs / "router.log")
    world_argv = py + ["worldsim.server"] + common + rto + world_net
    if args.max_decisions:
        world_argv += ["--max-decisions", str(args.max_decisions)]
    fleet.children.append(Child("world", world_argv, logs / "world.log"))
    if args.live:
        fleet.children.append(Child("viewer", py + ["radio.viewer", args.live, "--prefix", prefix] + args.child_arg
                                    + net, logs / "viewer.log"))
    if args.record:
        meta = {"preset": args.preset, "n_rovers": n_rovers, "policy": args.policy, "episodes": args.episodes,
                "seed": args.seed, "max_decisions": args.max_decisions, "topology": args.topology,
                "blender_sync": not args.no_blender_sync, "launch_argv": shlex.join(sys.argv),
                "impairment": impairment.describe(), "copies": args.copies, "spin_us": args.spin_us,
                "config": run_config(args.preset, n_rovers, args.max_decisions).to_dict()}
        fleet.children.append(Child("recorder", py + ["radio.recorder", str(args.record), "--meta", json.dumps(meta),
                                                      "--prefix", prefix] + args.child_arg + net, logs / "recorder.log"))
    for i in range(n_rovers):
        hold = ["--hold-s", str(args.hold_s)] if args.hold_s else []
        fleet.children.append(Child(f"rover/{i}", py + ["rover_agent.agent", "--rover", str(i)] + common + hold + net,
                                    logs / f"rover{i}.log"))
    coord = py + ["coordinator.coordinator", "--policy", args.policy, "--episodes", str(args.episodes),
                  "--seed", str(args.seed), "--summary", str(summary_path),
                  "--rejoin-timeout", str(args.rejoin_timeout)] + common + rto + net
    if args.no_blender_sync:
        coord.append("--no-blender-sync")
    fleet.children.append(Child("coordinator", coord, logs / "coordinator.log"))
    return fleet, router


def check_policy_fits(spec: str, cfg) -> None:
    """Load the policy the coordinator will run and let it refuse this world (a checkpoint trained for
    another grid or rover count) here, in one line that names the fix, not after every process has started."""
    from coordinator.coordinator import resolve_policy
    check_fits(resolve_policy(spec), spec, cfg)


def run(args: argparse.Namespace) -> int:
    try:  # every bad input is refused here, before any process starts
        cfg = run_config(args.preset, args.rovers, args.max_decisions)
        impairment = impairment_from_args(args)
        for flag, value in (("--episodes", args.episodes), ("--copies", args.copies)):
            if value < 1:
                raise ValueError(f"{flag} {value} is invalid: must be >= 1")
        spin_seconds(args.spin_us)
        if args.live:
            try:
                parse_address(args.live)
            except ValueError as e:
                raise ValueError(f"--live {e}") from None
        if args.policy is None:
            args.policy = default_policy(args.preset, cfg)
        check_policy_fits(args.policy, cfg)
    except ValueError as e:  # ConfigError, ImpairmentError and the checks above
        print(f"error: {e}", file=sys.stderr)
        return 2
    n = cfg.n_rovers
    run_name = args.run or f"run{os.getpid()}x{int(time.time() * 1000) % 10**8}"
    prefix = f"lunar/{run_name}"
    port = args.port or free_port()
    logs = args.logs or Path(tempfile.mkdtemp(prefix=f"lunarfleet-{run_name}-"))
    logs.mkdir(parents=True, exist_ok=True)
    summary_path = logs / "summary.json"
    fleet, router = build_fleet(args, n, prefix, port, logs, summary_path, impairment)
    everyone = ([router] if router else []) + fleet.children
    fleet.children = everyone
    recordings = [args.record] if args.record else []

    def interrupt(signum, _frame):
        raise Interrupted(signal.Signals(signum).name)

    def restart(c: Child) -> None:
        """Start a dead child again (the world holds the state; the others resynchronise)."""
        if c.role in ("world", "router") or c.restarts >= MAX_RESTARTS:
            why = "the world holds the only true state" if c.role == "world" else f"restarted {c.restarts} times"
            raise LaunchError(f"{c.role} exited with {c.rc} and is not restarted ({why}):\n{c.tail()}")
        c.restarts += 1
        if c.role == "recorder":  # never over the crashed file: it is the evidence up to the crash
            new = args.record.with_name(f"{args.record.stem}.restart{c.restarts}{args.record.suffix}")
            c.argv[c.argv.index(str(recordings[-1]))] = str(new)
            recordings.append(new)
        print(f"{c.role} exited with {c.rc}: restarting it (restart {c.restarts})", file=sys.stderr, flush=True)
        c.start(env)

    old = {s: signal.signal(s, interrupt) for s in (signal.SIGINT, signal.SIGTERM)}
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    t0 = time.perf_counter()
    rc = 0
    scheme = "tls (ACL, certificates from " + str(args.secure) + ")" if args.secure else "tcp"
    print(f"launching {n} rovers on {args.preset} ({args.topology}, {scheme}/127.0.0.1:{port}, prefix {prefix}); "
          f"logs in {logs}" + (f"; impairment {impairment.describe()['default']}" if impairment.active else ""),
          flush=True)
    try:
        first = [c for c in everyone if c.role in ("router", "world", "viewer")]
        for c in first:  # the others connect to it (and the viewer sees the run from its start)
            c.start(env)
            wait_ready(c, 30.0)
        if args.live:
            print(next(ln for ln in first[-1].log.read_text().splitlines() if ln.startswith("READY viewer"))
                  .replace("READY viewer", "live view on"), flush=True)
        for c in everyone:
            if c.proc is None:
                c.start(env)
        coordinator = everyone[-1]
        deadline = time.monotonic() + args.timeout
        while coordinator.poll() != 0:
            # rc 0 is a child leaving on the coordinator's `exit`, just before the coordinator itself
            for c in [c for c in everyone if c.poll() not in (None, 0)]:
                if not args.restart_on_crash:
                    raise LaunchError(f"{c.role} exited with {c.rc} during the run:\n{c.tail()}")
                restart(c)
            if time.monotonic() > deadline:
                raise LaunchError(f"run not done after --timeout {args.timeout:.0f} s")
            time.sleep(0.05)
        rest = [c for c in everyone if c.role != "router"]
        if not fleet.wait(rest, args.grace_s + 2.0):
            print("warning: some processes did not exit after the run; stopping them", file=sys.stderr)
    except Interrupted as s:
        print(f"\n{s}: stopping the fleet", file=sys.stderr, flush=True)
        rc = 130
    except LaunchError as e:
        print(f"error: {e}", file=sys.stderr, flush=True)
        rc = 2
    finally:
        fleet.stop(args.grace_s)
        for s, h in old.items():
            signal.signal(s, h)
    wall = time.perf_counter() - t0
    if rc:
        if args.record and args.record.exists():
            from radio.recorder import read_recording
            print(read_recording(args.record).describe(), file=sys.stderr)
        return rc

    summary = json.loads(summary_path.read_text())
    summary["command"] = shlex.join(["lunarfleet"] + sys.argv[1:]) if Path(sys.argv[0]).name == "lunarfleet" \
        else shlex.join([Path(sys.executable).name] + sys.argv)
    rovers = [c for c in everyone if c.role.startswith("rover/")]
    summary["processes"] = {
        "launch_wall_s": round(wall, 2),
        "rss_mib": {c.role: round(c.rss_peak, 1) for c in everyone if not c.role.startswith("rover/")}
        | {"rover_mean": round(sum(c.rss_peak for c in rovers) / len(rovers), 1),
           "rover_max": round(max(c.rss_peak for c in rovers), 1)},
        "exit_codes": {c.role: c.rc for c in everyone if c.rc},
        "restarts": {c.role: c.restarts for c in everyone if c.restarts}}
    summary["impairment"] = impairment.describe() | {"copies": args.copies}
    summary["spin_us"] = args.spin_us
    if args.record:
        summary["recording"] = check_recording(recordings[-1], summary["stats"].get("world", {}).get("sent", {}),
                                               prefix, impaired=impairment.active)
        if len(recordings) > 1:  # the last file misses what came before its restart; each part must read
            from radio.recorder import read_recording
            parts = [read_recording(p) for p in recordings]
            summary["recording"]["parts"] = [{"path": str(p), "complete": r.complete, "messages": len(r.messages),
                                              "description": r.describe()} for p, r in zip(recordings, parts)]
            summary["recording"]["ok"] = parts[-1].complete and all(r.messages for r in parts)
        if not summary["recording"]["ok"]:
            rc = 1
    if args.png:
        summary["png"] = draw_pngs(summary, cfg, args.png)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(summary, indent=1))
    print_summary(summary)
    if args.logs is None and rc == 0:
        shutil.rmtree(logs, ignore_errors=True)  # kept (and named) when something went wrong
    return rc


def print_summary(s: dict[str, Any]) -> None:
    r, parts = s["response_us"], s["response_parts_us"]
    lines = [f"{s['n_rovers']} rovers, preset {s['preset']}, policy {s['policy']}: "
             f"{len(s['episodes'])} episodes, success {s['success_rate']:.0%}"]
    for ep in s["episodes"]:
        m = ep["metrics"]
        lines.append(f"  episode {ep['episode']} seed {ep['seed']}: {'success' if m['success'] else 'failure'}, "
                     f"{m['decisions']} decisions, path {m['path_length']}, small {m['small_crossings']}, "
                     f"near-large {m['near_large']}, crashes {m['crashes']}")
    lines.append(f"  {s['decisions']} decisions, {s['decisions_per_s']:.0f} decisions/s")
    if r.get("n"):
        lines.append(f"  response p50 {r['p50']:.0f} us, p90 {r['p90']:.0f}, p99 {r['p99']:.0f}, max {r['max']:.0f} "
                     f"(policy p50 {parts['policy']['p50']:.0f}, transport p50 {parts['transport']['p50']:.0f})")
        if parts.get("hop_vision", {}).get("n"):
            lines.append("  one-way hops p50: " + ", ".join(f"{h} {parts['hop_' + h]['p50']:.0f} us"
                                                         for h in ("vision", "report", "cmd", "act")))
    drops = {f"{role}:{reason}": n for role, d in s["dropped"].items() for reason, n in d.items()}
    lines.append(f"  dropped: {drops or 'none'}; blender guard overrides: {s['guard_overrides']}")
    pr = s["protocol"]
    lines.append(f"  protocol: re-sent {pr['retransmits'] or 'nothing'}, duplicates {pr['duplicates'] or 'none'}, "
                 f"stale dropped {pr['stale_dropped']}, safe stops {pr['safe_stops']}, "
                 f"applied {pr['applied']} actions for {s['decisions']} decisions "
                 f"({'none twice' if pr['double_applied'] == 0 else 'MISMATCH'})")
    if s["impairment"]["default"]["delay_ms"] or pr["impaired"]:
        fates = {k: v for k, v in pr["impaired"].items() if not k.endswith(":ok")}
        lines.append(f"  impairment {s['impairment']['default']}: {fates or 'no message lost'}")
    if pr["lost"] or s["processes"]["restarts"]:
        lines.append(f"  processes lost {pr['lost']}, rejoined {pr['rejoined']}, restarted {s['processes']['restarts']}")
    rss = s["processes"]["rss_mib"]
    lines.append("  memory (peak RSS, MiB): " + ", ".join(f"{k} {v}" for k, v in rss.items()))
    if "recording" in s:
        rec = s["recording"]
        lines.append(f"  recording {rec['path']}: {'complete' if rec['complete'] else 'INCOMPLETE'}, "
                     f"{rec['messages']} messages on {rec['channels']} channels; "
                     + ("every world message recorded" if not rec["world_messages_missing"]
                        else f"MISSING world messages: {rec['world_messages_missing']}"))
    if s.get("png"):
        lines.append(f"  paths drawn: {', '.join(s['png'])}")
    print("\n".join(lines), flush=True)
