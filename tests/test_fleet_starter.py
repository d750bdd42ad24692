"""The one fleet starter (lunarfleet/fleet.py) and the one declaration of the run flags
(radio/run_flags.py): a flag added to the declaration is parsed by every process of its roles and
passed on by both launchers, with no other edit; a child's READY wait and its failures; the
console's functions stay short."""
from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path

import pytest

from coordinator import coordinator
from lunarfleet import launcher as launch, netns
from lunarfleet.cli import build_parser
from lunarfleet.fleet import Child, Fleet, FleetError
from radio import run_flags
from radio.impairment import ImpairmentConfig
from radio.kernel_links import Topology
from radio.run_flags import FLEET, RTO_MIN_MS, RunFlag, run_argv
from rover_agent import agent
from worldsim import server

ROOT = Path(__file__).resolve().parents[1]
PROCESSES = {"world": server, "rover": agent, "coordinator": coordinator}


@pytest.fixture
def tick_flag(monkeypatch) -> None:
    """A new fleet-wide flag, declared the one way: an entry in RUN_FLAGS."""
    flag = RunFlag("--tick-ms", FLEET, {"type": float, "help": "a flag no process had"})
    monkeypatch.setattr(run_flags, "RUN_FLAGS", (*run_flags.RUN_FLAGS, flag))


def _parse(role: str, argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    PROCESSES[role.split("/")[0]].configure_parser(p)
    return p.parse_args(argv)


def _after(argv: list[str], flag: str) -> str | None:
    return argv[argv.index(flag) + 1] if flag in argv else None


def test_a_declared_flag_reaches_every_process_and_both_launchers(tick_flag, tmp_path):
    for role in PROCESSES:
        assert _parse(role, ["--rover", "0", "--tick-ms", "7"] if role == "rover" else ["--tick-ms", "7"]).tick_ms == 7.0
    args = build_parser("lunarfleet.launcher").parse_args(["launch", "--policy", "bfs", "--record", str(tmp_path / "r.mcap")])
    args.tick_ms = 7  # as launch's own option of that name would set it
    fleet = launch.build_fleet(args, 2, "lunar/x", 7000, tmp_path, tmp_path / "summary.json", ImpairmentConfig())
    opt = netns.RunOptions(two_hosts=True)
    opt.tick_ms = 7
    two_hosts = netns.build_fleet(opt, Topology(0, run_id="0x000"), 2, "tcp/10.0.0.1:7447", [], tmp_path / "s.json")
    for children in (fleet.children, two_hosts.children):
        took = {c.role: _after(c.argv, "--tick-ms") for c in children}
        assert took == {r: "7" if r in ("world", "coordinator") or r.startswith("rover/") else None for r in took}, took


def test_children_parse_what_the_launchers_decided(tmp_path):
    """The declared flags round-trip: what launch and netns spell, each process reads back."""
    args = build_parser("lunarfleet.launcher").parse_args(["launch", "--policy", "bfs", "--rovers", "3", "--rto-ms", "80",
                                                          "--record", str(tmp_path / "r.mcap")])
    fleet = launch.build_fleet(args, 3, "lunar/x", 7000, tmp_path, tmp_path / "summary.json", ImpairmentConfig())
    for c in fleet.children:
        if c.role == "recorder":
            continue
        got = _parse(c.role, c.argv[3:])
        assert (got.preset, got.rovers, got.start_timeout, got.expect_recorder) == ("paper", 3, 31.5, True), c.role
        if c.role in ("world", "coordinator"):
            assert (got.rto_ms, got.rto_min_ms, got.rto_max_ms) == (80.0, RTO_MIN_MS, 1000.0), c.role
    opt = netns.RunOptions(retransmit_ms=30.0)
    children = netns.build_fleet(opt, Topology(2, run_id="0x000"), 2, "tcp/10.0.0.1:7447", [], tmp_path / "s.json").children
    world, coord = children[0], children[-1]
    assert (_after(world.argv, "--rto-ms"), _after(world.argv, "--rto-min-ms")) == ("30.0", str(RTO_MIN_MS))
    assert "--rto-ms" not in coord.argv  # netns --retransmit is the world's timeout only
    assert run_argv("rover", {"rto_ms": 30.0, "preset": "paper", "expect_recorder": False}) == ["--preset", "paper"]


def _child(tmp_path: Path, role: str, code: str) -> Child:
    return Child(role, [sys.executable, "-c", code], tmp_path / f"{role.replace('/', '')}.log")


def test_a_child_is_waited_for_until_ready_and_stopped(tmp_path):
    c = _child(tmp_path, "world", "import time; print('READY world', flush=True); time.sleep(60)")
    (tmp_path / "world.log").write_text("READY world\n")  # an earlier run's log in the same folder does not count
    fleet = Fleet([c])
    c.start({})
    c.wait_ready(20)
    assert c.poll() is None
    fleet.stop(grace_s=5)
    assert c.rc == -15 and c.text().count("READY world") == 1


def test_a_child_that_dies_at_start_names_itself_with_its_log(tmp_path):
    c = _child(tmp_path, "rover/0", "import sys; print('bad flag', flush=True); sys.exit(2)")
    c.start({})
    with pytest.raises(FleetError, match=r"rover/0 exited with 2 at start:\nbad flag"):
        c.wait_ready(20)
    c.restart({})  # into the same log: the crash stays readable
    Fleet([c]).wait([c], 20)
    assert c.restarts == 1 and c.text().count("bad flag") == 2


def test_no_console_function_is_long():
    """A function over 80 lines is several steps in one: name them."""
    long = [f"{path.name}:{node.name} {node.end_lineno - node.lineno + 1} lines"
            for path in sorted((ROOT / "lunarfleet").glob("*.py"))
            for node in ast.walk(ast.parse(path.read_text()))
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.end_lineno - node.lineno >= 80]
    assert long == []
