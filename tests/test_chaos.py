"""Crashes as an experiment: `launch --kill-every` SIGKILLs random fleet processes while the run
goes on; with --restart-on-crash every episode is the undisturbed run's, nothing is applied twice
and the recorder's files verify together, and a period shorter than a restart defers kills instead
of stopping the fleet; without it, the first kill ends the run in one line."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from experiments.evaluate import run_episode
from policies.registry import load_policy
from tests.fleet_helpers import free_port, fresh_run, processes_with, run_cli
from worldsim.run import run_config


def chaos_run(tmp_path: Path, episodes: int, every: str, *roles: str, live: bool = False) -> dict:
    """A --kill-every run with --restart-on-crash (`live`: with a live view's viewer): every episode the
    undisturbed run's, nothing applied twice, every kill came back, the recorder's files verify together;
    returns the chaos summary."""
    run, record = fresh_run(), tmp_path / "r.mcap"
    r = run_cli("launch", "--run", run, "--policy", "bfs", "--episodes", str(episodes), "--kill-every", every,
                *(["--kill-roles", ",".join(roles)] if roles else []), "--restart-on-crash", "--record", str(record),
                *(["--live", f"127.0.0.1:{free_port()}"] if live else []), "--json", str(tmp_path / "s.json"),
                timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    s = json.loads((tmp_path / "s.json").read_text())
    assert ("kills deferred until the fleet had recovered" in r.stderr) == bool(s["chaos"]["deferred_for_recovery"])
    policy, cfg = load_policy("bfs"), run_config("paper")
    ref = [run_episode(policy, cfg, 1000 + k, blender_sync=True) for k in range(episodes)]
    assert [e["actions"] for e in s["episodes"]] == [e["actions"] for e in ref]
    assert s["protocol"]["double_applied"] == 0 and s["protocol"]["applied"] == s["decisions"]
    chaos = s["chaos"]
    assert sum(s["processes"]["restarts"].values()) >= chaos["kills_total"]  # every kill came back
    assert all(chaos["restarts_by_kind"].get(kind, 0) >= n for kind, n in chaos["kills_by_kind"].items()), chaos
    assert s["recording"]["ok"], s["recording"]
    files = [p["path"] for p in s["recording"]["parts"]]
    v = run_cli("replay", *files, "--verify", timeout=300)
    assert v.returncode == 0 and "nothing is missing" in v.stdout, v.stdout + v.stderr
    assert not processes_with(f"lunar/{run}")
    return chaos


def test_kill_every_with_restart_changes_no_episode_and_loses_nothing(tmp_path: Path) -> None:
    chaos = chaos_run(tmp_path, 30, "400ms", "coordinator", "rover", "recorder")
    assert chaos["kills_total"] >= 5 and len(chaos["kills_by_kind"]) >= 2, chaos


def test_a_killed_viewer_comes_back_on_its_port_and_the_run_goes_on(tmp_path: Path) -> None:
    chaos = chaos_run(tmp_path, 15, "400ms", "viewer", "rover", live=True)
    assert chaos["kills_by_kind"].get("viewer", 0) >= 1, chaos


def test_a_period_shorter_than_a_restart_defers_kills_until_the_fleet_has_recovered(tmp_path: Path) -> None:
    """A kill about every 100 ms, less than a process takes to come back: without waiting for the last
    victim to be back and for a new decision, each comeback would be killed before it did anything and
    the run would never end; the kills that waited are counted."""
    chaos = chaos_run(tmp_path, 12, "100ms", "coordinator", "rover")  # enough episodes for a second kill on a fast machine
    assert chaos["kills_total"] >= 2 and chaos["deferred_for_recovery"] >= 1, chaos
    assert chaos["recovery_s"]["max"] > 0.15, chaos  # longer than any interval drawn: a kill waited for it


@pytest.mark.slow
def test_kill_every_over_every_role_the_world_included(tmp_path: Path) -> None:
    """The default roles, the world among them (it comes back from its journal): ~30 kills in ~40 s."""
    chaos = chaos_run(tmp_path, 30, "1200ms")
    assert chaos["roles"][0] == "world" and chaos["kills_by_kind"].get("world", 0) >= 1, chaos
    assert len(chaos["kills_by_kind"]) >= 3 and chaos["kills_total"] >= 10, chaos


def test_kill_every_without_restart_ends_the_run_in_one_line(tmp_path: Path) -> None:
    run = fresh_run()
    r = run_cli("launch", "--run", run, "--policy", "bfs", "--episodes", "500", "--kill-every", "1s",
                "--kill-roles", "rover", "--record", str(tmp_path / "r.mcap"), timeout=300)
    assert r.returncode == 2
    (line,) = r.stderr.strip().splitlines()
    assert line.startswith("error: rover/") and "was killed (SIGKILL)" in line and "no --restart-on-crash" in line, line
    assert not processes_with(f"lunar/{run}")


def test_kill_roles_are_checked_before_any_process_starts() -> None:
    for roles, says in (("rover,moon", "choose among"), (",", "choose among")):
        r = run_cli("launch", "--kill-every", "1s", "--kill-roles", roles, timeout=60)
        assert r.returncode == 2 and says in r.stderr and r.stderr.count("\n") == 1, r.stderr
        assert "launching" not in r.stdout


def test_experiment_sweeps_kill_every_like_a_link_fault(tmp_path: Path) -> None:
    """A point with kills beside one without, on the same maps: the kills are counted, and they change
    no episode (every process comes back, every kill waits for the fleet to recover from the last)."""
    out = tmp_path / "sweep"
    r = run_cli("experiment", "--policy", "bfs", "--episodes", "4", "--delay", "0", "--loss", "0", "--kill-every",
                "none,300ms", "--parallel", "1", "--shard-episodes", "4", "--no-progress", "--out", str(out), timeout=280)
    assert r.returncode == 0, r.stdout + r.stderr
    rows = list(csv.DictReader((out / "points.csv").open()))
    assert [row["kill_every"] for row in rows] == ["", "300ms"]
    assert rows[0]["kills"] == "0" and int(rows[1]["kills"]) > 0
    assert all(row["episodes"] == "4" and row["success_rate"] == "1.0" and row["double_applied"] == "0" for row in rows)
    assert rows[0]["path_mean"] == rows[1]["path_mean"] and rows[0]["decisions"] == rows[1]["decisions"], rows
