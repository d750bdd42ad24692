"""A run that cannot go on says so in one line and keeps its recording: a process killed without
--restart-on-crash (named, with the decision it happened at), a disk that fills mid-run (what was
not recorded), an output path that cannot be written (refused before any process starts)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from radio.mcap_reader import read_recording
from tests.fleet_helpers import ROOT, fresh_run, processes_with, run_cli, wait_for


def launch(tmp_path: Path, run: str, record: Path, episodes: int = 500) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "lunarfleet.cli", "launch", "--run", run, "--policy", "bfs",
                             "--episodes", str(episodes), "--record", str(record)], cwd=ROOT, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def decisions_recorded(path: Path) -> int:
    if not path.exists():
        return 0
    rec = read_recording(path)
    return sum(1 for m in rec.messages if rec.topic(m).endswith("/world/event"))


@pytest.mark.parametrize("role,marker", [("rover/1", "rover_agent.agent --rover 1"), ("coordinator", "coordinator.coordinator")])
def test_a_crash_without_restart_is_one_line_naming_the_process_and_the_decision(tmp_path, role, marker):
    run, path = fresh_run(), tmp_path / "r.mcap"
    proc = launch(tmp_path, run, path)
    wait_for(lambda: decisions_recorded(path) >= 40, 120, "40 decisions recorded")
    (pid,) = [pid for pid, cmd in processes_with(f"lunar/{run}") if marker in cmd]
    os.kill(pid, signal.SIGKILL)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {role} was killed (SIGKILL) at decision "), err
    assert "no --restart-on-crash" in lines[0]
    rec = read_recording(path)
    assert rec.complete and not rec.bad_chunks and decisions_recorded(path) >= 40  # finalised, nothing damaged
    assert not processes_with(f"lunar/{run}")


@pytest.fixture
def small_disk(tmp_path: Path):
    """A 256 KiB tmpfs: a recording of a few episodes fills it."""
    mount = tmp_path / "disk"
    mount.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mount)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here (needs root): {r.stderr.strip()}")
    yield mount
    subprocess.run(["umount", "-l", str(mount)], capture_output=True)


def test_a_disk_that_fills_stops_the_fleet_and_says_what_was_not_recorded(tmp_path, small_disk):
    run, path = fresh_run(), small_disk / "r.mcap"
    proc = launch(tmp_path, run, path, episodes=200)
    out, err = proc.communicate(timeout=180)
    assert proc.returncode == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "the recording stopped (cannot write" in lines[0] and "No space left" in lines[0], err
    assert "nothing after it was recorded" in lines[0] and "the fleet was stopped" in lines[0]
    rec = read_recording(path)  # readable up to its last whole chunk
    assert not rec.complete and not rec.bad_chunks and decisions_recorded(path) > 0
    assert "holds up to decision" in lines[0]
    assert not processes_with(f"lunar/{run}")


@pytest.mark.parametrize("record,says", [("/sys/lunarfleet.mcap", "cannot be written"),
                                         ("/proc/nowhere/x.mcap", "cannot make its folder"), ("/tmp", "is a folder")])
def test_an_unwritable_record_path_is_refused_before_any_process_starts(record, says):
    run = fresh_run()
    r = run_cli("launch", "--run", run, "--policy", "bfs", "--record", record, timeout=60)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and says in r.stderr, r.stderr
    assert "launching" not in r.stdout and not processes_with(f"lunar/{run}")
