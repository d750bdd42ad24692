"""`lunarfleet launch`: the whole fleet as real processes on this machine, one command.

Starts the world server, the recorder (with --record), one rover agent per rover and
the coordinator, each its own OS process with its own Zenoh session, on a fresh key
prefix and a free loopback port; waits for the episodes; prints a summary (`--json`:
per-episode metrics, response-time percentiles and parts, decisions/s, drops by
reason, memory per process, the recording check); shuts everything down.

Link impairment (--delay, --jitter, --loss, --burst, --duplicate, --reorder, per-link
--link overrides, a link's timed --outage, or --impair FILE: radio.impairment.FAULTS) is applied
by each sender's publishers, seeded by --impair-seed; the summary counts what the links and the
protocol did (re-sends, duplicates, stale drops, safe stops, the world's applied actions against
the decisions). With --restart-on-crash a child that dies (kill -9 included) is started again and
resynchronises from the world; a restarted recorder writes FILE.restartK.mcap.

Ctrl-C / SIGTERM stop every child (SIGTERM, then SIGKILL after --grace-s) and the
recorder finalises its file; children also get SIGTERM if the launcher itself dies
(Linux PR_SET_PDEATHSIG), so no process outlives a run.

    lunarfleet launch --preset paper --policy bfs --episodes 3 --record out/demo.mcap --png out/demo.png
    lunarfleet launch --episodes 5 --delay 20ms --jitter 5ms --loss 0.1 --link 'coordinator->rover/1:loss=0.3'
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import signal
import sys
import tempfile
import textwrap
import time
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from itertools import islice
from pathlib import Path
from typing import Any

from tqdm import tqdm

from lunarfleet.chaos import KINDS as CHAOS_KINDS, Chaos, parse_kinds, progress_mark
from lunarfleet.fleet import Child, Fleet, FleetError, Interrupted, free_port, interrupted_by_signals
from policies.base import on_board_refusal
from policies.registry import PLANNER, check_fits, default_policy, defaults_text, known_policies, load_policy
from radio.impairment import ImpairmentConfig, add_fault_args, faults_text, impairment_from
from radio.acl import write_fleet_configs
from radio.cli_types import (non_negative_int, non_negative_s, non_negative_us, parse_address, port, positive_int,
                              positive_s)
from radio.lifecycle import POLICY_FAILED, RECORDING_FAILED, add_subcommand
from radio.run_flags import (DECENTRALIZED, FAULTS, HOSTS, LAUNCH_GROUPS, OUTPUT, POLICY, TUNING, WHAT_TO_RUN,
                             add_launcher_args, launcher_rto_min_ms, run_argv, run_values)
from radio.session import CONFIG_DIR, spin_seconds
from radio.wire import Keys
from worldsim.config import PRESETS, WorldConfig
from worldsim.run import episodes_path, progress_path, read_episodes, run_config

MAX_RESTARTS = 20  # per child: a child that keeps dying is a bug, not a fault to ride out


def check_recording(paths: list[Path], world_sent: dict[str, int] | None, prefix: str,
                    impaired: bool = False) -> dict[str, Any]:
    """Did the recorder (and its restarts: the files together) keep every message the world sent,
    once? Counted per key expression by the world's sequence numbers. On impaired links the
    recorder, like any receiver, gets what the link delivered, so only the world's unimpaired
    keys (events, starts, maps, results) are checked then. The last file must be finalised,
    every file's CRCs must hold. Without the world's counts (None: a run its policy stopped) what
    is missing is not known: `world_messages_missing` is None, the rest is checked."""
    from radio.mcap_reader import read_recording

    keys = Keys(prefix)
    # streamed: the check holds a byte per world message (its copies recorded, by the world's one
    # sequence over all keys) and a count per key, not the run's messages
    copies, counts = bytearray(), dict[str, int]()

    def count(rec: Any, m: Any) -> None:
        if (numbered := rec.world_seq(m, keys)) is None:
            return
        t, seq = numbered
        if seq >= len(copies):
            copies.extend(bytes(max(seq + 1 - len(copies), len(copies))))
        if not copies[seq]:
            counts[t] = counts.get(t, 0) + 1
        copies[seq] = min(copies[seq] + 1, 255)

    recs = [read_recording(p, on_message=count) for p in paths]
    missing = None if world_sent is None else {
        k: n - counts.get(k, 0) for k, n in world_sent.items()
        if "/" in k and counts.get(k, 0) < n and not (impaired and keys.link_of(k))}
    twice = sum(n - 1 for n in copies if n > 1)
    damaged = [r.describe() for r in recs if r.bad_chunks or r.crc_errors or r.orphans]
    last = recs[-1]
    return {"path": str(paths[-1]), "complete": last.complete, "messages": sum(r.message_count for r in recs),
            "channels": len(last.channels), "bytes": sum(r.bytes_total for r in recs),
            "world_messages_missing": missing, "world_messages_twice": twice, "damaged": damaged,
            "ok": last.complete and not missing and not twice and not damaged,
            "description": last.describe(),
            "parts": [{"path": str(p), "complete": r.complete, "messages": r.message_count, "description": r.describe()}
                      for p, r in zip(paths, recs)]}


def run_problems(summary: dict[str, Any]) -> list[str]:
    """Why a finished run cannot be trusted: actions applied that were not decided (or the other
    way), forged messages, a recording that lost something. Each one line; empty: none."""
    pr, out = summary["protocol"], []
    if pr["applied"] is None:
        out.append("the world's counters never came: its applied actions cannot be checked")
    elif pr["double_applied"] != 0:
        out.append(f"the world applied {pr['applied']} actions for {summary['decisions']} decisions")
    if pr.get("forged"):
        out.append(f"forged messages were received and dropped: {counts(pr['forged'])}")
    rec = summary.get("recording")
    if rec is not None and not rec["ok"]:
        why = [f"world messages missing {rec['world_messages_missing']}" if rec["world_messages_missing"] else "",
               f"{rec['world_messages_twice']} recorded twice" if rec["world_messages_twice"] else "",
               "the last file is not finalised" if not rec["complete"] else "",
               f"damaged: {'; '.join(rec['damaged'])}" if rec["damaged"] else ""]
        out.append("the recording is not whole: " + ", ".join(w for w in why if w))
    return out


def draw_pngs(summary: dict[str, Any], episodes: Iterable[dict[str, Any]], cfg, png: Path) -> list[str]:
    """Re-simulate each episode's actions in process and draw its paths (episode 0 at png)."""
    try:
        from worldsim import render
    except ImportError:
        return []
    from worldsim.engine import replay

    out = []
    for ep in episodes:
        world = replay(cfg, ep["seed"], ep["actions"])
        path = png if ep["episode"] == 0 else png.with_name(f"{png.stem}-ep{ep['episode']}{png.suffix}")
        path.parent.mkdir(parents=True, exist_ok=True)
        outcome = "success" if world.metrics.success else "failure"
        render.save_png(world.map, world.trajectory, path,
                        title=f"{summary['preset']} seed {ep['seed']}: {summary['policy']}, {outcome} "
                              f"in {world.metrics.decisions} decisions")
        out.append(str(path))
    return out


def configure_parser(p: argparse.ArgumentParser) -> None:
    """launch's flags in the groups of LAUNCH_GROUPS, the common first; the fleet-wide ones are declared in
    radio/run_flags.py (each entry names its group) and passed on to the children."""
    groups = {title: p.add_argument_group(title, GROUP_HELP.get(title)) for title in LAUNCH_GROUPS}
    groups[POLICY].add_argument(  # leads its group, the flag a new user changes first; the table's policy flags follow
        "--policy", help="a policy name, checkpoint path, module:Class, file.py:Class or zenoh:KEY "
                         "(docs/policies.md; default: the preset's best shipped policy, "
                         f"{defaults_text()}, or {PLANNER} where that does not fit the world; "
                         f"known: {', '.join(known_policies())})")
    add_launcher_args(groups, PRESETS)
    add_run_options(groups[WHAT_TO_RUN])
    add_fault_options(groups[FAULTS])
    add_output_options(groups[OUTPUT])
    add_host_options(groups[HOSTS])
    add_tuning_options(groups[TUNING])
    p.set_defaults(func=run)


# wrapped here: launch's help shows descriptions as written (the module's docstring)
GROUP_HELP = {FAULTS: textwrap.fill(faults_text() + " (durations take us/ms/s/min, bare numbers are ms), and "
                                    "processes killed on purpose", 76)}


def add_run_options(g: argparse._ArgumentGroup) -> None:
    g.add_argument("--episodes", type=positive_int, default=1, help="episodes to run, one map each")
    g.add_argument("--seed", type=non_negative_int, default=1000, help="episode k runs map seed SEED + k")
    g.add_argument("--max-decisions", type=positive_int, help="episode decision cap (default: the preset's)")
    g.add_argument("--timeout", type=positive_s, default=3600.0, help="abort the run after this many seconds")


def add_fault_options(g: argparse._ArgumentGroup) -> None:
    add_fault_args(g)  # the link faults, declared once (radio.impairment.FAULTS)
    g.add_argument("--copies", type=positive_int, default=1, metavar="N",
                   help="protocol redundancy: every decision-loop message sent N times (default 1)")
    g.add_argument("--kill-every", type=positive_s, metavar="DURATION",
                   help="chaos: SIGKILL one random fleet process of --kill-roles about this often (uniformly 0.5x to "
                        "1.5x apart, seeded by --seed), never before the last victim is back and the fleet has played "
                        "on as long as it took to recover (so every run ends: the summary counts the kills so deferred); "
                        "with --restart-on-crash each comes back, and the summary counts kills and restarts per role")
    g.add_argument("--kill-roles", default=",".join(CHAOS_KINDS), metavar="ROLES",
                   help=f"the roles --kill-every may kill, comma-separated, of {', '.join(CHAOS_KINDS)} (rover: any "
                        "rover; the world comes back from its journal)")
    g.add_argument("--restart-on-crash", action="store_true",
                   help="start a child that dies (any signal or error) again; it resynchronises from the world")
    g.add_argument("--no-journal", action="store_true",
                   help="the world keeps no journal of the decisions it applied (what it costs: benchmarks/bench_fleet.py); "
                        "it then cannot be restarted, and its crash ends the run")


def add_output_options(g: argparse._ArgumentGroup) -> None:
    g.add_argument("--record", type=Path, metavar="FILE.mcap", help="record every message to this MCAP file")
    g.add_argument("--json", type=Path, metavar="FILE", help="write the run summary as JSON")
    g.add_argument("--png", type=Path, metavar="FILE", help="draw each episode's paths (episode 0 here)")
    g.add_argument("--live", metavar="[HOST:]PORT", help="serve the run to the Foxglove app over WebSocket while it runs "
                                                        "(a viewer process of its own; docs/live.md)")
    g.add_argument("--live-wait", action="store_true",
                   help="with --live: start the run only once a Foxglove client has opened the live view")
    g.add_argument("--no-progress", action="store_true",
                   help="no progress bar (there is one for several episodes, on a terminal)")
    g.add_argument("--logs", type=Path, help="directory for the children's logs (default: a temporary one, removed "
                                             "after a successful run, kept after a failed one and named in its error)")


def add_host_options(g: argparse._ArgumentGroup) -> None:
    g.add_argument("--topology", choices=("peer", "router"), default="peer",
                   help="peer: direct peer links on loopback (default); router: every process a client of a router")
    g.add_argument("--secure", type=Path, metavar="CERTS_DIR",
                   help="mutual TLS on every link and the ACL generated for this fleet (radio/acl.py: each "
                        "certificate speaks only for its role, a rover's only for its rover); CERTS_DIR from "
                        "`lunarfleet certs CERTS_DIR --rovers N` (docs/security.md)")
    g.add_argument("--port", type=port, help="loopback port of the world server (or router); default: a free one")
    g.add_argument("--run", help="run name, i.e. key prefix lunar/<run> (default: a fresh one)")


def add_tuning_options(g: argparse._ArgumentGroup) -> None:
    g.add_argument("--rejoin-timeout", type=positive_s, default=60.0,
                   help="seconds the coordinator waits for a vanished rover before stopping the run")
    g.add_argument("--hold-s", type=positive_s, help="rovers' safe-stop timeout (default: the rover's, 0.5 s)")
    g.add_argument("--spin-us", type=non_negative_us, default=0.0, metavar="US",
                   help="every process polls its next decision-loop message for up to US microseconds before sleeping: "
                        "lower response time for CPU (2-core VM: response p50 -25%% at 1000, benchmarks/bench_fleet.py; "
                        "default 0)")
    g.add_argument("--grace-s", type=non_negative_s, default=5.0, help="seconds between SIGTERM and SIGKILL when stopping")
    g.add_argument("--child-arg", action="append", default=[], metavar="ARG",
                   help="extra argument for every child (e.g. --child-arg=-v)")


def impairment_from_args(args: argparse.Namespace) -> ImpairmentConfig:
    """The run's impairment from its fault flags (radio.impairment.FAULTS: --impair FILE, changed by the
    flags after it); ImpairmentError names a bad setting."""
    return impairment_from(args)


def register(sub: argparse._SubParsersAction) -> None:
    add_subcommand(sub, "launch", "run the whole fleet (world, rovers, coordinator, recorder) as processes",
                   __doc__, configure_parser)


def build_fleet(args: argparse.Namespace, n_rovers: int, prefix: str, port: int, logs: Path,
                summary_path: Path, impairment: ImpairmentConfig) -> Fleet:
    """The run's children, in start order: the router (if any) and the world first, the coordinator last.
    Their run flags are spelled from radio.run_flags' one declaration."""
    py = [sys.executable, "-m"]
    endpoint = f"{'tls' if args.secure else 'tcp'}/127.0.0.1:{port}"
    rto_min_ms = launcher_rto_min_ms(args) if args.rto_ms or args.rto_min_ms else None
    values = run_values(args, rovers=n_rovers, start_timeout=args.start_timeout or 30.0 + n_rovers / 2,
                        expect_recorder=bool(args.record), rto_min_ms=rto_min_ms)
    session = ["--prefix", prefix] + args.child_arg
    common = session + (["--impair", impairment.to_json()] if impairment.active else []) \
        + (["--copies", str(args.copies)] if args.copies > 1 else []) \
        + (["--spin-us", str(args.spin_us)] if args.spin_us else [])
    if args.secure:  # the ACL generated for this fleet's size: rover i's certificate speaks for rover i only
        acl_dir = logs / "acl"
        write_fleet_configs(CONFIG_DIR, acl_dir, n_rovers)
    secure = (lambda name: ["-c", str(acl_dir / name if name.startswith("acl_") else CONFIG_DIR / name),
                            "--tls-certs", str(args.secure.resolve())]) if args.secure else (lambda name: [])
    if args.topology == "router":
        client = secure("tls_client.json5") or ["-m", "client"]
        world_net, net = client + ["-e", endpoint], client + ["-e", endpoint]
    else:
        world_net, net = secure("acl_peer.json5") + ["-l", endpoint], secure("acl_peer.json5") + ["-e", endpoint]
    fleet = Fleet()
    if args.topology == "router":
        fleet.children.append(Child("router", py + ["radio.router"] + secure("acl_router.json5") +
                                    ["-l", endpoint, "--prefix", prefix], logs / "router.log"))
    world_argv = py + ["worldsim.server"] + run_argv("world", values) + common + world_net
    if args.max_decisions:
        world_argv += ["--max-decisions", str(args.max_decisions)]
    if not args.no_journal:  # what a restarted world rebuilds the run from
        world_argv += ["--journal", str(journal_path(logs))]
    fleet.children.append(Child("world", world_argv, logs / "world.log"))
    if args.live:
        fleet.children.append(Child("viewer", py + ["radio.viewer", args.live] + session + net
                                    + (["--wait-for-client"] if args.live_wait else []), logs / "viewer.log"))
    if args.record:
        meta = {"preset": args.preset, "n_rovers": n_rovers, "policy": args.policy, "mode": args.fleet_mode or "centralized",
                "episodes": args.episodes,
                "seed": args.seed, "max_decisions": args.max_decisions, "topology": args.topology,
                "blender_sync": not args.no_blender_sync, "launch_argv": shlex.join(sys.argv),
                "impairment": impairment.describe(), "copies": args.copies, "spin_us": args.spin_us,
                "config": run_config(args.preset, n_rovers, args.max_decisions).to_dict()}
        fleet.children.append(Child("recorder", py + ["radio.recorder", str(args.record), "--meta", json.dumps(meta)]
                                    + session + net, logs / "recorder.log"))
    for i in range(n_rovers):
        hold = ["--hold-s", str(args.hold_s)] if args.hold_s else []
        on_board = ["--policy", args.policy] if args.fleet_mode == DECENTRALIZED else []
        fleet.children.append(Child(f"rover/{i}", py + ["rover_agent.agent", "--rover", str(i)] + on_board
                                    + run_argv("rover", values) + common + hold + net, logs / f"rover{i}.log"))
    coord = py + ["coordinator.coordinator", "--policy", args.policy, "--episodes", str(args.episodes),
                  "--seed", str(args.seed), "--summary", str(summary_path),
                  "--rejoin-timeout", str(args.rejoin_timeout)] + run_argv("coordinator", values) + common + net
    fleet.children.append(Child("coordinator", coord, logs / "coordinator.log"))
    return fleet


def peaks(everyone: list[Child], rovers: list[Child], attr: str) -> dict[str, float]:
    """Each process's peak memory (`Child.rss_peak` or `anon_peak`), the rovers' as their mean and max."""
    return {c.role: round(getattr(c, attr), 1) for c in everyone if not c.role.startswith("rover/")} \
        | {"rover_mean": round(sum(getattr(c, attr) for c in rovers) / len(rovers), 1),
           "rover_max": round(max(getattr(c, attr) for c in rovers), 1)}


def journal_path(logs: Path) -> Path:
    return logs / "world.journal"


def check_writable(flag: str, path: Path | None) -> None:
    """An output file the run will write can be: its folder exists (or can be made) and is writable,
    and it is not a folder; ValueError in one line otherwise, before anything starts."""
    if path is None:
        return
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ValueError(f"{flag} {path}: cannot make its folder: {e.strerror}") from None
    if path.is_dir():
        raise ValueError(f"{flag} {path}: is a folder")
    existed = path.exists()
    try:  # the one true test (root passes os.access; a read-only or special file system does not take files)
        with open(path, "ab"):
            pass
    except OSError as e:
        raise ValueError(f"{flag} {path}: cannot be written: {e.strerror}") from None
    finally:
        if not existed:
            path.unlink(missing_ok=True)


def check_certs(certs: Path, n_rovers: int, topology: str, live: bool = False) -> None:
    """Every certificate the fleet's processes will present is in CERTS_DIR; ValueError naming the first missing."""
    roles = ["world", "coordinator", "recorder"] + (["router"] if topology == "router" else []) + \
        (["viewer"] if live else []) + [f"rover-{i}" for i in range(n_rovers)]
    for name in ["ca.pem"] + [f"{r}.{ext}" for r in roles for ext in ("pem", "key")]:
        if not (certs / name).is_file():
            raise ValueError(f"--secure {certs}: no {name} (make them with lunarfleet certs {certs} --rovers {n_rovers})")


def check_policy_fits(spec: str, cfg, mode: str | None = None) -> None:
    """Load the policy the coordinator (or, decentralized, every rover) will run and let it refuse this
    world (a checkpoint trained for another grid or rover count), or refuse it on board (it needs the
    full map), here, in one line that names the fix, not after every process has started."""
    if mode == DECENTRALIZED and spec.startswith("zenoh:"):
        raise ValueError(f"--policy {spec}: a served policy is asked by the coordinator; under --mode decentralized "
                         "each rover runs its own policy: name one it can load")
    policy = load_policy(spec)
    check_fits(policy, spec, cfg)
    refusal = on_board_refusal(policy, spec) if mode == DECENTRALIZED else ""
    if refusal:
        raise ValueError(refusal)


def validate(args: argparse.Namespace) -> tuple[WorldConfig, ImpairmentConfig]:
    """Every bad input refused before any process starts: ValueError in one line (ConfigError,
    ImpairmentError and the checks here). Fills in the default policy."""
    cfg = run_config(args.preset, args.rovers, args.max_decisions)
    impairment = impairment_from_args(args)
    spin_seconds(args.spin_us)
    launcher_rto_min_ms(args)
    parse_kinds(args.kill_roles)
    if args.live:
        try:
            parse_address(args.live)
        except ValueError as e:
            raise ValueError(f"--live {e}") from None
    elif args.live_wait:
        raise ValueError("--live-wait waits for a client of the live view: give --live [HOST:]PORT too")
    if args.policy is None:
        args.policy = default_policy(args.preset, cfg)
    if args.secure:
        check_certs(args.secure, cfg.n_rovers, args.topology, bool(args.live))
    if args.run is not None:
        Keys(f"lunar/{args.run}")  # ValueError naming what a key chunk may hold
    for flag, path in (("--record", args.record), ("--json", args.json), ("--png", args.png)):
        check_writable(flag, path)
    if args.json is not None and episodes_path(args.json) == args.json:
        raise ValueError(f"--json {args.json}: the episodes are streamed to FILE with .jsonl, so FILE cannot end in .jsonl")
    check_policy_fits(args.policy, cfg, args.fleet_mode)
    return cfg, impairment


@dataclass
class Launch:
    """One run of the fleet: where it talks and writes, its children, the recorder's files so far."""

    args: argparse.Namespace
    cfg: WorldConfig
    impairment: ImpairmentConfig
    prefix: str
    port: int
    logs: Path
    summary_path: Path  # the coordinator writes it at the run's end
    progress: Path  # the episodes the coordinator has finished
    fleet: Fleet
    recordings: list[Path]
    env: dict[str, str]
    chaos: Chaos | None = None  # --kill-every
    crashes: Counter[str] = field(default_factory=Counter)  # deaths per role that chaos did not cause

    @classmethod
    def prepare(cls, args: argparse.Namespace, cfg: WorldConfig, impairment: ImpairmentConfig) -> Launch:
        """Name the run, pick its port and log folder, and build its children (none started)."""
        run_name = args.run or f"run{os.getpid()}x{int(time.time() * 1000) % 10**8}"
        prefix = f"lunar/{run_name}"
        port = args.port or free_port()
        logs = args.logs or Path(tempfile.mkdtemp(prefix=f"lunarfleet-{run_name.replace('/', '-')}-"))
        logs.mkdir(parents=True, exist_ok=True)
        summary_path = logs / "summary.json"
        summary_path.unlink(missing_ok=True)  # its existence is the run's end
        progress = progress_path(summary_path)
        progress.unlink(missing_ok=True)
        journal_path(logs).unlink(missing_ok=True)  # an earlier run's in the same folder is not this run's
        return cls(args, cfg, impairment, prefix, port, logs, summary_path, progress,
                   build_fleet(args, cfg.n_rovers, prefix, port, logs, summary_path, impairment),
                   [args.record] if args.record else [], dict(os.environ, PYTHONUNBUFFERED="1"),
                   Chaos.of(args.kill_every, parse_kinds(args.kill_roles), args.seed) if args.kill_every else None)

    def start(self) -> None:
        """The router, the world and the viewer first, each until READY (the others connect to them,
        and the viewer sees the run from its start), then the recorder and the coordinator, then the rovers."""
        args = self.args
        scheme = "tls (ACL, certificates from " + str(args.secure) + ")" if args.secure else "tcp"
        print(f"launching {self.cfg.n_rovers} rovers on {args.preset} ({args.topology}, {scheme}/127.0.0.1:{self.port}, "
              f"prefix {self.prefix}); logs in {self.logs}"
              + (f"; impairment {self.impairment.describe()['default']}" if self.impairment.active else ""), flush=True)
        first = [c for c in self.fleet.children if c.role in ("router", "world", "viewer")]
        for c in first:
            c.start(self.env)
            if c.role == "viewer" and args.live_wait:
                self.wait_for_a_client(c)
            c.wait_ready()
        if args.live:
            print(next(ln for ln in first[-1].text().splitlines() if ln.startswith("READY viewer"))
                  .replace("READY viewer", "live view on"), flush=True)
        rest = [c for c in self.fleet.children if c.proc is None]
        for c in rest:
            if not c.role.startswith("rover/"):
                c.start(self.env)
        self.start_rovers([c for c in rest if c.role.startswith("rover/")])

    def start_rovers(self, rovers: list[Child]) -> None:
        """The rovers, at most one more than the machine has cores starting at once, the next as one says
        READY: 64 rovers loading their policy all at once on 2 cores took minutes, and none came up within
        the world's start wait (which counts from the last process that came up); paced, they come up one
        after another. No deadline of its own: the world's and the coordinator's start waits judge progress.
        FleetError if a child started so far exits meanwhile."""
        at_once = (os.cpu_count() or 1) + 1
        started = [c for c in self.fleet.children if c.proc is not None]
        starting: list[Child] = []
        for c in rovers:
            while len(starting) >= at_once:
                for s in started:
                    if s.poll() is not None:
                        raise FleetError(f"{s.role} exited with {s.rc} while the rovers started:\n{s.tail()}")
                starting = [s for s in starting if not s.ready()]
                time.sleep(0.02)
            c.start(self.env)
            started.append(c)
            starting.append(c)

    def wait_for_a_client(self, viewer: Child) -> None:
        """--live-wait: the viewer's address, then nothing starts until a Foxglove client subscribes."""
        viewer.wait_ready(marker="SERVING")
        print(next(ln for ln in viewer.text().splitlines() if ln.startswith("SERVING")).replace("SERVING", "live view on")
              + " (--live-wait; Ctrl-C to give up)", flush=True)
        viewer.wait_ready(timeout=self.args.timeout)

    def watch(self, bar: tqdm) -> None:
        """Until the coordinator has written the summary and exited; a child that dies before that
        is restarted (--restart-on-crash) or ends the run (FleetError)."""
        args, everyone = self.args, self.fleet.children
        coordinator = everyone[-1]
        deadline = time.monotonic() + args.timeout
        while True:
            if not bar.disable:
                bar.update(self.where().get("episodes_done", 0) - bar.n)
            # the run is over once the coordinator has written the summary (it says `exit` only then):
            # before that, a child that exits, with any code (a forged `exit` makes 0), has crashed
            over = self.summary_path.exists()
            if over and coordinator.poll() is not None:
                if coordinator.rc != 0 and not self.policy_failed():
                    raise FleetError(f"coordinator exited with {coordinator.rc} after the run:\n{coordinator.tail()}")
                break
            if self.chaos and self.chaos_may_strike():
                self.chaos.tick(everyone, time.monotonic(), progress_mark(journal_path(self.logs), self.where()))
            for c in [c for c in everyone if c.poll() is not None and not over]:
                if c.role == "recorder" and c.rc == RECORDING_FAILED:
                    raise FleetError(self.recording_stopped(c))
                if c.role.startswith("rover/") and c.rc == POLICY_FAILED:  # on board (--mode decentralized)
                    said = next((ln for ln in reversed(c.text().splitlines()) if ln.startswith("error: ")), "error: ?")
                    raise FleetError(f"{said.removeprefix('error: ')}; the fleet was stopped")
                if not args.restart_on_crash:
                    raise FleetError(f"{c.role} {exit_text(c.rc)} {self.at()}; the run stops (no --restart-on-crash; "
                                     f"its log: {c.log})")
                self.restart(c)
            if time.monotonic() > deadline:
                raise FleetError(f"run not done after --timeout {args.timeout:.0f} s")
            time.sleep(0.05)
        if self.chaos and self.chaos.deferred_text():
            print(self.chaos.deferred_text(), file=sys.stderr, flush=True)
        if self.policy_failed():  # the world is mid-episode and waits for no exit: stop the fleet now
            return
        if not self.fleet.wait([c for c in everyone if c.role != "router"], args.grace_s + 2.0):
            print("warning: some processes did not exit after the run; stopping them", file=sys.stderr)

    def chaos_may_strike(self) -> bool:
        """While episodes are played: the counters' handshake and the recorder's last file after the last
        episode are not part of the experiment (a process killed after the summary could not come back)."""
        return self.where().get("episodes_done", 0) < self.args.episodes and not self.summary_path.exists()

    def where(self) -> dict[str, Any]:
        """How far the run is, as the coordinator last wrote it ({} before it has)."""
        try:
            return json.loads(self.progress.read_text())
        except (OSError, ValueError):
            return {}

    def at(self) -> str:
        w = self.where()
        return (f"at decision {w['decision']} of episode {w['episode']}" if w.get("decision") is not None
                else "before the first decision")

    def recording_stopped(self, recorder: Child) -> str:
        """The recorder could not write (a full disk): what it said, and what the file holds."""
        from radio.mcap_reader import read_recording
        said = next((ln for ln in reversed(recorder.text().splitlines()) if ln.startswith("error:")), "error: ?")
        events = read_recording(self.recordings[-1]).by_kind("event")
        kept = (f"it holds up to decision {events[-1][1].body['t']} of episode {events[-1][1].body['episode']}"
                if events else "it holds no decision")
        return (f"the recording stopped ({said.removeprefix('error: ')}) while the fleet was {self.at()}: {kept}, "
                "nothing after it was recorded; the fleet was stopped")

    def policy_failed(self) -> str:
        """The coordinator's one line when the policy failed and it stopped the run ('' otherwise)."""
        return json.loads(self.summary_path.read_text()).get("failure") or ""

    def restart(self, c: Child) -> None:
        """Start a dead child again (the world holds the state; the others resynchronise). A child
        that keeps dying on its own is a bug: MAX_RESTARTS of those, not counting chaos's kills."""
        planned = self.chaos is not None and self.chaos.planned(c)
        self.crashes[c.role] += not planned
        if (c.role == "world" and self.args.no_journal) or c.role == "router" or self.crashes[c.role] > MAX_RESTARTS:
            why = ("it kept no journal (--no-journal)" if c.role == "world" else "a router holds every session's links"
                   if c.role == "router" else f"it crashed {MAX_RESTARTS} times")
            raise FleetError(f"{c.role} {exit_text(c.rc)} {self.at()} and is not restarted ({why}; its log: {c.log})")
        if c.role == "recorder":  # never over the crashed file: it is the evidence up to the crash
            record = self.args.record
            new = record.with_name(f"{record.stem}.restart{c.restarts + 1}{record.suffix}")
            c.argv[c.argv.index(str(self.recordings[-1]))] = str(new)
            if self.recordings[-1].exists():  # what the files hold is not recorded again (it may have died before writing)
                c.argv += ["--resume-from", str(self.recordings[-1])]
            self.recordings.append(new)
        if not planned:  # chaos's own kills are counted in the summary, not told one by one
            print(f"{c.role} exited with {c.rc}: restarting it (restart {c.restarts + 1})", file=sys.stderr, flush=True)
        c.restart(self.env)

    def execute(self) -> int:
        """Start, watch, stop (always, SIGTERM then SIGKILL): 0, 130 on a signal, 2 on a failed run."""
        args = self.args
        bar = tqdm(total=args.episodes, unit="episode", desc="launch",
                   disable=args.no_progress or args.episodes < 2 or not sys.stderr.isatty())
        with interrupted_by_signals():
            try:
                self.start()
                self.watch(bar)
            except Interrupted as s:
                print(f"\n{s}: stopping the fleet; logs kept in {self.logs}", file=sys.stderr, flush=True)
                return 130
            except (FleetError, OSError) as e:  # OSError: a child that cannot be started
                self.tell_errors([str(e)])
                return 2
            finally:
                bar.close()
                self.fleet.stop(args.grace_s)
        return 0

    def summarise(self, wall: float) -> int:
        """The coordinator's summary with what launch saw (memory, exits, restarts, the recording's
        check); printed after the errors, written with --json; 0 (the log folder removed), 1 if the run
        cannot be trusted, 3 if its policy failed."""
        args, everyone = self.args, self.fleet.children
        summary = json.loads(self.summary_path.read_text())
        streamed = episodes_path(self.summary_path)
        summary["command"] = shlex.join(["lunarfleet"] + sys.argv[1:]) if Path(sys.argv[0]).name == "lunarfleet" \
            else shlex.join([Path(sys.executable).name] + sys.argv)
        rovers = [c for c in everyone if c.role.startswith("rover/")]
        summary["processes"] = {
            "launch_wall_s": round(wall, 2),
            "rss_mib": peaks(everyone, rovers, "rss_peak"),
            "rss_anon_mib": peaks(everyone, rovers, "anon_peak"),
            "exit_codes": {c.role: c.rc for c in everyone if c.rc},
            "restarts": {c.role: c.restarts for c in everyone if c.restarts}}
        if self.chaos:
            summary["chaos"] = self.chaos.summary(everyone)
        summary["impairment"] = self.impairment.describe() | {"copies": args.copies}
        summary["spin_us"] = args.spin_us
        if args.record:  # the files together (a restarted recorder's first)
            # a recorder killed before it opened its file left none: what it would have held is in its successor's
            written = [path for path in self.recordings if path.exists()]
            summary["recording"] = check_recording(written, summary["stats"].get("world", {}).get("sent"),
                                                   self.prefix, impaired=self.impairment.active)
        # a policy that failed stopped the run mid-episode: the world's counters were not taken
        summary["problems"] = [summary["failure"]] if summary.get("failure") else run_problems(summary)
        if args.png:
            summary["png"] = draw_pngs(summary, read_episodes(streamed), self.cfg, args.png)
        shown = list(islice(read_episodes(streamed), SHOWN_EPISODES))  # before --json moves it, or the log folder goes
        if args.json:
            write_json(summary, streamed, args.json)
        if not summary["problems"]:  # before any printing, which a closed pipe can break off
            self.remove_logs()
        self.tell_errors(summary["problems"])  # first: what went wrong is what a failed run's reader looks for
        print_summary(summary, shown)
        return (3 if summary.get("failure") else 1) if summary["problems"] else 0

    def tell_errors(self, errors: list[str]) -> None:
        """Each error one `error:` line (a message's further lines, a child's last words, after it), the
        first naming the log folder, which a failed run keeps to be read."""
        for k, text in enumerate(errors):
            first, more, rest = text.partition("\n")
            print(f"error: {first.removesuffix(':')}" + (f"; logs kept in {self.logs}" if k == 0 else "") + more + rest,
                  file=sys.stderr, flush=True)

    def remove_logs(self) -> None:
        """A successful run's log folder, when launch made it (a folder given with --logs is the user's);
        a failed run's is kept, and named in its error."""
        if self.args.logs is None:
            shutil.rmtree(self.logs, ignore_errors=True)


def run(args: argparse.Namespace) -> int:
    try:  # every bad input is refused here, before any process starts
        cfg, impairment = validate(args)
    except ValueError as e:  # in argparse's words for this subcommand: one prefix for every bad input
        print(f"lunarfleet launch: error: {e}", file=sys.stderr)
        return 2
    launch = Launch.prepare(args, cfg, impairment)
    t0 = time.perf_counter()
    rc = launch.execute()
    wall = time.perf_counter() - t0
    if rc:
        if args.record and args.record.exists():  # the one error line is on stderr; what the file holds beside it
            from radio.mcap_reader import read_recording
            print(read_recording(args.record).describe(), flush=True)
        return rc
    return launch.summarise(wall)


def write_json(summary: dict[str, Any], streamed: Path, out: Path) -> None:
    """--json FILE: the episodes the coordinator streamed, moved beside it (FILE with .jsonl, one line
    per episode), and the summary; a run of at most INLINE_EPISODES lists those lines in it too (its
    `episodes`, copied a line at a time), a longer one's summary has none, so that it stays the size
    of its histograms and counters whatever the run's length (its reader iterates FILE.jsonl)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    lines = episodes_path(out)
    shutil.move(streamed, lines)
    if summary["episodes_done"] > INLINE_EPISODES:
        out.write_text(json.dumps(summary | {"episodes_file": str(lines)}, indent=1))
        return
    text = json.dumps(summary | {"episodes_file": str(lines), "episodes": 0}, indent=1)  # `episodes` last
    with open(out, "w") as f, open(lines) as episodes:
        f.write(text[:text.rindex('"episodes": 0')] + '"episodes": [')
        for k, line in enumerate(episodes):
            f.write(("," if k else "") + "\n  " + line.rstrip("\n"))
        f.write("\n ]\n}")


def exit_text(rc: int | None) -> str:
    """'was killed (SIGKILL)' or 'exited with 3'."""
    if rc is not None and rc < 0:
        try:
            return f"was killed ({signal.Signals(-rc).name})"
        except ValueError:
            return f"was killed (signal {-rc})"
    return f"exited with {rc}"


def plural(n: int, word: str) -> str:
    return f"{n} {word}" if n == 1 else f"{n} {word}s"


def counts(d: dict[str, Any]) -> str:
    """{'cmd': 10, 'vision': 3} as 'cmd 10, vision 3'; 'none' when empty or all zero."""
    items = [(k, v) for k, v in d.items() if v]
    return ", ".join(f"{k} {v}" for k, v in items) if items else "none"


def link_text(link: dict[str, Any]) -> str:
    """An impairment setting as launch's own flags spell it: delay 20ms, jitter 5ms (normal), loss 10%, ..."""
    parts = [f"delay {link['delay_ms']:g}ms"]
    if link["jitter_ms"]:
        parts.append(f"jitter {link['jitter_ms']:g}ms ({link['jitter_dist']})")
    if link.get("burst"):
        parts.append(f"bursty loss {link['burst']} (mean {100 * link['mean_loss']:.1f}%)")
    else:
        parts.append(f"loss {100 * link['loss']:g}%")
    parts += [f"{k} {100 * link[k]:g}%" for k in ("duplicate", "reorder") if link.get(k)]
    return ", ".join(parts)


SHOWN_EPISODES = 20  # a longer run's episodes are in its --json files, not on the terminal
INLINE_EPISODES = 100  # a longer run's --json summary lists no episodes: they are in FILE.jsonl alone


def print_summary(s: dict[str, Any], shown: list[dict[str, Any]]) -> None:
    """The run as aligned text for people (`--json` writes the same figures for scripts): only what was
    measured, so a row whose figures never came is left out rather than shown as zeros. `shown`: the
    first episodes (SHOWN_EPISODES of them get a row each)."""
    rows = played_rows(s, shown) + counted_rows(s) + launch_rows(s)
    width = max(len(k) for k, _ in rows)
    print("\n".join([headline(s)] + [f"  {k:<{width}}  {v}" for k, v in rows]), flush=True)


def headline(s: dict[str, Any]) -> str:
    """Who played what, and the episodes finished (a run its policy stopped finished fewer than asked)."""
    n = s["episodes_done"]
    played = (f"{plural(n, 'episode')}{' finished' if s.get('failure') else ''}, success {s['success_rate']:.0%}"
              if n else "no episode finished")
    return (f"{plural(s['n_rovers'], 'rover')} on {s['preset']}, policy {s['policy']}"
            + (" on board (decentralized)" if s.get("mode") == DECENTRALIZED else "") + f": {played}")


def played_rows(s: dict[str, Any], shown: list[dict[str, Any]]) -> list[tuple[str, str]]:
    """The finished episodes (the first SHOWN_EPISODES), their decisions and response times (none to show: no rows)."""
    r, parts = s["response_us"], s["response_parts_us"]
    rows = []
    for ep in shown[:SHOWN_EPISODES]:
        m = ep["metrics"]
        rows.append((f"episode {ep['episode']}", f"seed {ep['seed']}: {'success' if m['success'] else 'failure'} in "
                     f"{m['decisions']} decisions; path {m['path_length']}, small {m['small_crossings']}, "
                     f"near-large {m['near_large']}, crashes {m['crashes']}"))
    if s["episodes_done"] > SHOWN_EPISODES:
        rows.append(("", f"... and {s['episodes_done'] - SHOWN_EPISODES} more episodes (one line each with --json)"))
    if s["episodes_done"]:
        rows.append(("decisions", f"{s['decisions']} at {s['decisions_per_s']:.0f}/s"))
    if r.get("n"):
        rows.append(("response", f"p50 {r['p50']:.0f} us, p90 {r['p90']:.0f}, p99 {r['p99']:.0f}, max {r['max']:.0f} "
                                 f"(policy p50 {parts['policy']['p50']:.0f}, transport p50 {parts['transport']['p50']:.0f})"))
        if parts.get("hop_vision", {}).get("n"):
            rows.append(("one-way hops", "p50 " + ", ".join(f"{h} {parts['hop_' + h]['p50']:.0f} us"
                                                            for h in ("vision", "report", "cmd", "act"))))
    return rows


def counted_rows(s: dict[str, Any]) -> list[tuple[str, str]]:
    """What the processes counted: drops, re-sends, safe stops, the world's applied actions. The coordinator
    asks for the counts after the last episode, so a run its policy stopped has none, and no rows."""
    if not s.get("stats"):
        return []
    pr = s["protocol"]
    drops = {f"{role} {reason}": n for role, d in s["dropped"].items() for reason, n in d.items()}
    rows = [("dropped", f"{counts(drops)}; blender guard overrides {s['guard_overrides']}"),
            ("protocol", f"re-sent {counts(pr['retransmits']).replace('none', 'nothing')}; duplicates "
                         f"{counts(pr['duplicates'])}; stale dropped {pr['stale_dropped']}; safe stops "
                         f"{pr['safe_stops']}; forged {counts(pr.get('forged') or {})}")]
    if s.get("mode") == DECENTRALIZED:
        ages = ", ".join(f"{n} of age {age}" for age, n in sorted(pr["stale_age"].items(), key=lambda kv: int(kv[0])))
        rows.append(("on board", f"{pr['decided_on_board']} decisions by the rovers; stale {pr['stale_decisions']}"
                                 + (f" ({ages})" if ages else "") + f"; late shares {pr['late_shares']}"))
    if pr["applied"] is not None:  # without the world's counts: an error line says so
        rows.append(("applied", f"{pr['applied']} actions for {s['decisions']} decisions "
                                f"({'none twice' if pr['double_applied'] == 0 else 'MISMATCH'})"))
    return rows


def launch_rows(s: dict[str, Any]) -> list[tuple[str, str]]:
    """The links' settings and fates, the processes' losses, restarts and memory, the recording, the drawings."""
    pr, counted, rows = s["protocol"], bool(s.get("stats")), []
    if s["impairment"]["default"]["delay_ms"] or pr["impaired"]:
        fates = {k: v for k, v in pr["impaired"].items() if not k.endswith(":ok")}
        rows.append(("impairment", link_text(s["impairment"]["default"])
                     + (f": {counts(fates) if fates else 'no message lost'}" if counted else "")))
    if pr["lost"] or s["processes"]["restarts"]:
        rows.append(("processes", (f"lost {counts(pr['lost'])}, rejoined {counts(pr['rejoined'])}, " if counted else "")
                     + f"restarted {counts(s['processes']['restarts'])}"))
    if "chaos" in s:
        ch = s["chaos"]
        held = ch.get("deferred_for_recovery", 0)
        pace = (f"asked one every {ch['kill_every_s']:g} s, {held} held back until the fleet had recovered" if held
                else f"about one every {ch['kill_every_s']:g} s")
        rows.append(("chaos", f"{plural(ch['kills_total'], 'kill')} ({pace}): "
                              f"{counts(ch['kills_by_kind']) if ch['kills'] else 'none'}"))
    rss = s["processes"]["rss_mib"]
    rows.append(("memory", "peak RSS " + ", ".join(f"{k.replace('_', ' ')} {v} MiB" for k, v in rss.items())))
    if "recording" in s:
        rows.append(("recording", recording_text(s["recording"])))
    if s.get("png"):
        rows.append(("paths drawn", ", ".join(s["png"])))
    return rows


def recording_text(rec: dict[str, Any]) -> str:
    """The recording's check in a row: against the world's counts, where they came."""
    if not rec["ok"]:
        verdict = (f"MISSING world messages: {rec['world_messages_missing']}" if rec["world_messages_missing"]
                   else "NOT WHOLE")
    elif rec["world_messages_missing"] is None:
        verdict = "none recorded twice; not checked for missing ones (the world's counts never came)"
    else:
        verdict = "every world message recorded once"
    return (f"{rec['path']}: {'complete' if rec['complete'] else 'INCOMPLETE'}, "
            f"{rec['messages']} messages in {plural(len(rec['parts']), 'file')}; {verdict}")
