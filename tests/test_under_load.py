"""The fleet's load-sensitive tests again, with two busy processes beside them:
on a 2-core machine the fleet then gets about half the CPU it is used to, as on a loaded CI
runner. Each must still pass, because each waits for a condition, never for the clock.

Slow set: `pytest -m slow tests/test_under_load.py` (under a minute here)."""
from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from tests import test_faults, test_fleet, test_recording

BUSY = "while True: pass"


@pytest.fixture
def cpu_load():
    """Two busy Python processes at normal priority for the length of the test; how busy the
    machine was (the 1-minute load average at the end) is printed with the result."""
    hogs = [subprocess.Popen([sys.executable, "-c", BUSY]) for _ in range(2)]
    time.sleep(1.0)  # let the load show
    try:
        yield hogs
    finally:
        print(f"load average at the end: {os.getloadavg()[0]:.1f}")
        for h in hogs:
            h.kill()
            h.wait()


def _still_busy(hogs) -> None:
    assert all(h.poll() is None for h in hogs), "a busy process died: the test ran without the load"


@pytest.mark.slow
def test_garbage_flood_under_cpu_load(cpu_load, tmp_path):
    test_fleet.test_garbage_on_every_key_does_not_stop_an_episode(tmp_path)
    _still_busy(cpu_load)


@pytest.mark.slow
@pytest.mark.parametrize("how", ["SIGKILL", "SIGKILL+burst", "SIGTERM"])
def test_stopping_the_launcher_under_cpu_load(cpu_load, tmp_path, how):
    test_fleet.test_stopping_the_launcher_leaves_no_process_and_a_valid_mcap(tmp_path, how)
    _still_busy(cpu_load)


@pytest.mark.slow
def test_kill9_recorder_under_cpu_load(cpu_load, tmp_path):
    test_faults.test_kill9_recorder_loses_no_world_message(tmp_path)
    _still_busy(cpu_load)


@pytest.mark.slow
def test_sigkill_of_the_recorder_under_cpu_load(cpu_load, tmp_path):
    test_recording.test_sigkill_of_the_recorder_leaves_a_readable_prefix(tmp_path)
    _still_busy(cpu_load)
