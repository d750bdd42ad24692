"""Faults with real processes and real Zenoh sessions: lossy, slow, duplicating, reordering
links; kill -9 of a rover, the coordinator and the recorder mid-episode. The fleet must
finish with the same actions as in process, apply no action twice, and keep the
recording readable up to the fault."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import tempfile
from pathlib import Path

import pytest

from experiments.evaluate import run_episode
from policies.registry import load_policy
from lunarfleet.replay import episodes_of, verify
from tests.fleet_helpers import fresh_run, load_json, lunarfleet, processes_with, run_cli, wait_for
from radio.mcap_reader import read_recording
from worldsim.run import run_config



def bfs_actions(seeds: list[int]) -> list[list[int]]:
    policy, cfg = load_policy("bfs"), run_config("paper")
    return [run_episode(policy, cfg, s, blender_sync=True)["actions"] for s in seeds]


def test_lossy_duplicating_reordering_links_change_nothing_but_time(tmp_path):
    run = fresh_run()
    r = run_cli("launch", "--run", run, "--policy", "bfs", "--episodes", "2", "--delay", "5ms", "--jitter", "2ms",
                "--loss", "0.15", "--duplicate", "0.05", "--reorder", "0.05", "--impair-seed", "4",
                "--record", str(tmp_path / "r.mcap"), "--json", str(tmp_path / "s.json"), timeout=240)
    assert r.returncode == 0, r.stdout + r.stderr
    s = load_json(tmp_path / "s.json")
    assert [ep["actions"] for ep in s["episodes"]] == bfs_actions([1000, 1001])
    pr = s["protocol"]
    assert pr["applied"] == s["decisions"] and pr["double_applied"] == 0
    lost = {k: v for k, v in pr["impaired"].items() if k.endswith(":lost")}
    assert len(lost) == 4 and min(lost.values()) > 0, pr["impaired"]  # every link lost messages
    assert pr["impaired"]["rover->world:duplicated"] > 0 and pr["impaired"]["world->rover:reordered"] > 0
    assert sum(pr["retransmits"].values()) > 0 and pr["duplicates"].get("act", 0) > 0
    assert s["impairment"]["default"]["loss"] == 0.15
    rec = read_recording(tmp_path / "r.mcap")
    ok, lines = verify(rec)
    assert ok, lines
    assert not processes_with(f"lunar/{run}")


def test_pure_delay_appears_in_the_response_time(tmp_path):
    """Four one-way hops per decision (world->rover->coordinator->rover->world): the floor is 4 d."""
    d_ms = 10
    r = run_cli("launch", "--run", fresh_run(), "--policy", "bfs", "--episodes", "1", "--delay", f"{d_ms}ms",
                "--json", str(tmp_path / "s.json"), timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    s = load_json(tmp_path / "s.json")
    p50_ms = s["response_us"]["p50"] / 1e3
    assert 4 * d_ms <= p50_ms < 4 * d_ms + 20, s["response_us"]
    # none on a quiet machine (the timeout adapts to the round trip: docs/faults.md); a process starved
    # of CPU on a shared 2-core machine can be late past a timeout now and then (measured under load:
    # 6-8 per link in 49 decisions), never on every other decision of a link
    assert max(s["protocol"]["retransmits"].values(), default=0) <= s["decisions"] // 2, s["protocol"]["retransmits"]
    assert s["protocol"]["double_applied"] == 0


def _kill_mid_run(tmp_path, role_marker: str, extra: tuple[str, ...] = (), episodes: int = 6):
    """Launch `episodes` episodes with --restart-on-crash, kill -9 the process whose command line
    has role_marker after 3 s; return (summary, launcher output)."""
    run = fresh_run()
    proc = lunarfleet("launch", "--run", run, "--policy", "bfs", "--episodes", str(episodes), "--delay", "4ms",
                      "--restart-on-crash", "--record", str(tmp_path / "r.mcap"), "--json", str(tmp_path / "s.json"),
                      *extra)
    marker = role_marker

    def mid_run() -> bool:  # a condition, not a time: the fleet is deciding, whatever the machine's load
        path = tmp_path / "r.mcap"
        if not path.exists():
            return False
        rec = read_recording(path)
        return sum(1 for m in rec.messages if rec.topic(m).endswith("/world/event")) >= 40

    wait_for(mid_run, 120, "40 decisions recorded")
    victims = [pid for pid, cmd in processes_with(f"lunar/{run}") if marker in cmd]
    assert len(victims) == 1, victims
    os.kill(victims[0], signal.SIGKILL)
    out, _ = proc.communicate(timeout=180)
    assert proc.returncode == 0, out
    assert not processes_with(f"lunar/{run}")
    return load_json(tmp_path / "s.json"), out


def episodes_events(rec) -> list:
    return [e for ep in episodes_of(rec).values() for e in ep["events"]]


def _recording_is_whole(s, path) -> None:
    rec = read_recording(path)
    assert rec.complete and s["recording"]["ok"] and not s["recording"]["world_messages_missing"], s["recording"]
    ok, lines = verify(rec)
    assert ok, lines


def test_kill9_rover_pauses_and_resumes_on_rejoin(tmp_path):
    s, out = _kill_mid_run(tmp_path, "--rover 1 ")
    assert "rover/1 exited with -9: restarting it" in out
    assert s["processes"]["restarts"] == {"rover/1": 1}
    assert [ep["actions"] for ep in s["episodes"]] == bfs_actions(list(range(1000, 1006)))
    pr = s["protocol"]
    assert pr["lost"] == {"rover/1": 1} and pr["rejoined"] == {"rover/1": 1}, pr
    assert pr["resyncs"].get("rover", 0) >= 1 and pr["double_applied"] == 0
    _recording_is_whole(s, tmp_path / "r.mcap")


def test_kill9_coordinator_restarted_rebuilds_from_rovers_and_world(tmp_path):
    s, out = _kill_mid_run(tmp_path, "coordinator.coordinator")
    assert "coordinator exited with -9: restarting it" in out
    assert s["processes"]["restarts"] == {"coordinator": 1}
    assert len(s["episodes"]) == 6 and (s["took_over"]["running"] or s["took_over"]["completed"])
    assert [ep["actions"] for ep in s["episodes"]] == bfs_actions(list(range(1000, 1006)))  # BFS is memoryless
    pr = s["protocol"]
    assert pr["resyncs"]["coordinator"] == 2 and pr["double_applied"] == 0
    assert pr["safe_stops"] >= 1  # the rovers held while no coordinator was alive
    _recording_is_whole(s, tmp_path / "r.mcap")


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_a_coordinator_restarted_after_more_than_a_page_of_episodes_pages_through_their_results(tmp_path):
    """A long run's finished results come back to a restarted coordinator a page (wire.SYNC_PAGE) per
    request, two pages here: all at once, past its result ring's 8,192 slots, they overflowed it and it
    waited for ever for the oldest (that takes a run of 8,192 episodes, ~10 min: this checks the paging)."""
    from radio.wire import SYNC_PAGE
    n = SYNC_PAGE + 300
    run = fresh_run()
    proc = lunarfleet("launch", "--run", run, "--policy", "bfs", "--episodes", str(n), "--max-decisions", "1",
                      "--restart-on-crash", "--json", str(tmp_path / "s.json"), "--no-progress")

    def past_a_page() -> bool:  # the coordinator's episodes file, in the run's folder, one line an episode
        runs = Path(os.environ.get("TMPDIR", tempfile.gettempdir()))  # where launch puts the run folder
        lines = [p.read_bytes().count(b"\n") for p in runs.glob(f"lunarfleet-{run}-*/*.jsonl")]
        return bool(lines) and max(lines) > SYNC_PAGE + 50

    wait_for(past_a_page, 600, f"{SYNC_PAGE + 50} episodes finished")
    victims = [pid for pid, cmd in processes_with(f"lunar/{run}") if "coordinator.coordinator" in cmd]
    assert len(victims) == 1, victims
    os.kill(victims[0], signal.SIGKILL)
    out, _ = proc.communicate(timeout=600)
    assert proc.returncode == 0, out
    s = load_json(tmp_path / "s.json")
    assert s["processes"]["restarts"] == {"coordinator": 1} and s["took_over"]["completed"] > SYNC_PAGE
    assert s["protocol"]["resyncs"]["coordinator"] == 3  # the first coordinator's sync, then two pages
    episodes = [json.loads(line)["episode"] for line in (tmp_path / "s.jsonl").read_text().splitlines()]
    assert sorted(episodes) == list(range(n)) and s["episodes_done"] == n


def test_kill9_recorder_loses_no_world_message(tmp_path):
    """kill -9 of the recorder in a 5-episode run, restarted: the crashed file is a true prefix, the
    restarted one (`--resume-from` it) gets from the world everything not acknowledged, and the two
    files together hold every message the world sent (its sequence numbers 1..N), each once;
    `replay --verify` passes on the two together, not on the crashed file alone."""
    s, out = _kill_mid_run(tmp_path, "radio.recorder", episodes=5)
    assert s["processes"]["restarts"] == {"recorder": 1}
    assert [ep["actions"] for ep in s["episodes"]] == bfs_actions(list(range(1000, 1005)))
    files = [tmp_path / "r.mcap", tmp_path / "r.restart1.mcap"]
    first, second = (read_recording(p) for p in files)
    assert not first.complete and second.complete and s["recording"]["ok"], s["recording"]
    world = s["stats"]["world"]["sent"]
    held = [(t, seq) for rec in (first, second) for t, seq in rec.world_seqs()]
    seqs = sorted(seq for _, seq in held)
    assert len(seqs) == len(set(seqs)), "a world message recorded twice"
    assert set(range(1, world["seq"] + 1)) <= set(seqs), sorted(set(range(1, world["seq"] + 1)) - set(seqs))[:10]
    per_key = {}
    for t, _ in held:
        per_key[t] = per_key.get(t, 0) + 1
    assert all(per_key.get(key, 0) >= n for key, n in world.items() if "/" in key), (per_key, world)
    assert s["stats"]["world"]["sent"].get("backfill", 0) > 0  # the restarted recorder was sent what it missed
    ok, lines = verify(first)
    assert ok, lines  # what the crashed file holds is true
    r = run_cli("replay", *map(str, files), "--verify")
    assert r.returncode == 0 and "nothing is missing" in r.stdout, r.stdout
    r = run_cli("replay", str(files[0]), "--verify")
    assert r.returncode == 1 and "MISSING" in r.stdout, r.stdout
    eps = [ep for _, ep in sorted(episodes_of(first).items())]
    assert [ep["start"]["episode"] for ep in eps] == list(range(len(eps))) and sum(len(ep["events"]) for ep in eps) > 20


def recorded_events(path) -> int:
    if not path.exists():
        return 0
    rec = read_recording(path)
    return sum(1 for m in rec.messages if rec.topic(m).endswith("/world/event"))


def test_kill9_world_twice_restarted_plays_the_undisturbed_episodes(tmp_path):
    """kill -9 of the world twice mid-run, restarted each time: it rebuilds the run from its journal,
    the fleet resynchronises, and every episode is the undisturbed one (BFS in process), no decision
    applied twice; the recording numbers on without a gap and `replay --verify` passes."""
    run, path = fresh_run(), tmp_path / "r.mcap"
    proc = lunarfleet("launch", "--run", run, "--policy", "bfs", "--episodes", "6", "--delay", "4ms",
                      "--restart-on-crash", "--record", str(path), "--json", str(tmp_path / "s.json"))
    killed = []
    for after in (40, 140):
        wait_for(lambda: recorded_events(path) >= after, 120, f"{after} decisions recorded")
        (pid,) = [pid for pid, cmd in processes_with(f"lunar/{run}") if "worldsim.server" in cmd and pid not in killed]
        os.kill(pid, signal.SIGKILL)
        killed.append(pid)
    out, _ = proc.communicate(timeout=180)
    assert proc.returncode == 0, out
    assert out.count("world exited with -9: restarting it") == 2, out
    s = load_json(tmp_path / "s.json")
    assert s["processes"]["restarts"] == {"world": 2}
    assert [ep["actions"] for ep in s["episodes"]] == bfs_actions(list(range(1000, 1006)))
    pr = s["protocol"]
    assert pr["applied"] == s["decisions"] and pr["double_applied"] == 0 and pr["lost"].get("world") == 2, pr
    _recording_is_whole(s, path)
    r = run_cli("replay", str(path), "--verify")
    assert r.returncode == 0 and "nothing is missing" in r.stdout, r.stdout
    assert not processes_with(f"lunar/{run}")


def test_kill9_world_without_restart_ends_the_run_in_one_line(tmp_path):
    """Without --restart-on-crash a world crash stops the fleet: launch exits 2 with one line naming the
    world and the decision (docs/faults.md)."""
    run, path = fresh_run(), tmp_path / "r.mcap"
    proc = lunarfleet("launch", "--run", run, "--policy", "bfs", "--episodes", "500", "--record", str(path),
                      stderr=subprocess.PIPE)
    wait_for(lambda: recorded_events(path) >= 20, 120, "20 decisions recorded")
    (pid,) = [pid for pid, cmd in processes_with(f"lunar/{run}") if "worldsim.server" in cmd]
    os.kill(pid, signal.SIGKILL)
    _, err = proc.communicate(timeout=60)
    (line,) = err.strip().splitlines()
    assert proc.returncode == 2 and line.startswith("error: world was killed (SIGKILL) at decision "), err
    assert "no --restart-on-crash" in line, line
    assert not processes_with(f"lunar/{run}")


def test_experiment_writes_csv_json_and_plots(tmp_path):
    out = tmp_path / "sweep"
    r = run_cli("experiment", "--policy", "bfs", "--episodes", "2", "--parallel", "2", "--delay", "0,3ms",
                "--loss", "0.1", "--out", str(out), "--no-progress", "--json", timeout=240)
    assert r.returncode == 0, r.stdout + r.stderr
    import csv
    import json
    rows = list(csv.DictReader(open(out / "points.csv")))
    assert [(row["delay"], row["loss"]) for row in rows] == [("0", "0.1"), ("3ms", "0.1")]
    points = json.loads((out / "points.json").read_text())["points"]
    assert all(p["success_rate"] == 1.0 and p["double_applied"] == 0 and p["retransmits"] > 0 for p in points)
    assert points[1]["response_ms"]["p50"] >= 12 and points[1]["response_hist_us"]["n"] == points[1]["decisions"]
    for png in ("response_per_point.png", "metrics_vs_delay.png"):
        (out / png).unlink()
    assert run_cli("experiment", "--replot", "--out", str(out)).returncode == 0
    assert (out / "response_per_point.png").stat().st_size > 10_000
