"""An experiment killed mid-run takes its fleets with it: every launch it started, and every fleet
process those started, dies with it (PR_SET_PDEATHSIG down the tree), SIGKILL included."""
from __future__ import annotations

import json
import os
import signal
from pathlib import Path

from tests.fleet_helpers import fresh_run, lunarfleet, processes_with, wait_for


def process_tree(root: int) -> dict[int, str]:
    """pid -> command line of every live descendant of `root` (not `root` itself)."""
    parents: dict[int, int] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:  # comm may hold spaces and parentheses: the fields after the last ')' are fixed
            parents[int(stat.parent.name)] = int(stat.read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
    tree, todo = {}, [root]
    while todo:
        pid = todo.pop()
        for child in (c for c, p in parents.items() if p == pid):
            try:
                tree[child] = (Path(f"/proc/{child}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace"))
            except OSError:
                continue
            todo.append(child)
    return tree


def survivors(tree: dict[int, str]) -> dict[int, str]:
    """Those of `tree` still running (a pid taken since by another process does not count)."""
    left = {}
    for pid, cmd in tree.items():
        try:
            now = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = next(ln for ln in Path(f"/proc/{pid}/status").read_text().splitlines() if ln.startswith("State:"))
        except (OSError, StopIteration):
            continue
        if now == cmd and "zombie" not in state:
            left[pid] = cmd
    return left


def decisions_taken(logs: Path) -> int:
    try:
        return json.loads((logs / "summary.json.progress").read_text()).get("decision") or 0
    except (OSError, ValueError):
        return 0


def test_sigkill_of_an_experiment_mid_run_leaves_none_of_its_processes(tmp_path: Path) -> None:
    run, logs, tree = fresh_run(), tmp_path / "logs", {}
    proc = lunarfleet("experiment", "--policy", "bfs", "--episodes", "200", "--delay", "0", "--loss", "0",
                      "--parallel", "1", "--shard-episodes", "200", "--no-progress", "--out", str(tmp_path / "sweep"),
                      f"--launch-arg=--run={run}", f"--launch-arg=--logs={logs}", start_new_session=True)
    try:
        wait_for(lambda: decisions_taken(logs) > 20, 120, "the experiment's fleet to take decisions")
        tree = process_tree(proc.pid)
        assert sum(f"lunar/{run}" in cmd for cmd in tree.values()) >= 4, tree  # world, coordinator, two rovers
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        try:
            wait_for(lambda: not survivors(tree), 30, "every descendant of the experiment to exit")
        except AssertionError:
            raise AssertionError(f"still running: {[c[:160] for c in survivors(tree).values()]}") from None
        assert not processes_with(f"lunar/{run}")
    finally:  # whatever failed, nothing this test started outlives it
        proc.kill()
        proc.wait()
        for pid in survivors(tree):
            os.kill(pid, signal.SIGKILL)
