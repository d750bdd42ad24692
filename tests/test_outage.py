"""A timed link outage (`launch --outage LINK@START+DURATION`) with real processes and real Zenoh
sessions: the link carries nothing for its window, counted from the run's first decision, then
recovers; the fleet's safe stop and re-sends carry the run through it, so every episode is the
undisturbed one (the fleet is deterministic on clean links: the in-process episodes), no action is
applied twice, the summary counts what the outage dropped, and the recording verifies."""
from __future__ import annotations

from experiments.evaluate import run_episode
from policies.registry import load_policy
from tests.fleet_helpers import fresh_run, load_json, processes_with, run_cli
from worldsim.run import run_config

SEEDS = [1000, 1001, 1002]


def reference(policy: str) -> list[list[int]]:
    played, cfg = load_policy(policy), run_config("paper")
    return [run_episode(played, cfg, s, blender_sync=True)["actions"] for s in SEEDS]


def launch_with_outage(tmp_path, outage: str, *extra: str) -> dict:
    """Three episodes with `outage`, recorded; the summary, after `replay --verify` of the recording passed."""
    run, rec = fresh_run(), tmp_path / "r.mcap"
    r = run_cli("launch", "--run", run, "--episodes", str(len(SEEDS)), "--seed", str(SEEDS[0]), "--outage", outage,
                "--record", str(rec), "--json", str(tmp_path / "s.json"), *extra, timeout=240)
    assert r.returncode == 0, r.stdout + r.stderr
    assert not processes_with(f"lunar/{run}")
    v = run_cli("replay", str(rec), "--verify")
    assert v.returncode == 0 and "nothing is missing" in v.stdout, v.stdout
    s = load_json(tmp_path / "s.json")
    assert s["recording"]["ok"], s["recording"]
    pr = s["protocol"]
    assert pr["applied"] == s["decisions"] and pr["double_applied"] == 0 and not pr["forged"], pr
    return s


def outage_dropped(s: dict) -> dict[str, int]:
    return {k: v for k, v in s["protocol"]["impaired"].items() if k.endswith(":outage")}


def test_a_commands_outage_centralized_plays_the_undisturbed_episodes(tmp_path):
    """Rover 0 is sent no command for the run's first second: it stops safely (0.5 s without one), the
    coordinator re-sends, and the run goes on where it was once the link is back. The window opens at
    the first decision, so it falls inside the run however fast the machine plays its three episodes."""
    s = launch_with_outage(tmp_path, "coordinator->rover/0@0s+1s", "--policy", "bfs")
    assert [ep["actions"] for ep in s["episodes"]] == reference("bfs")
    dropped = outage_dropped(s)
    assert list(dropped) == ["coordinator->rover:outage"] and dropped["coordinator->rover:outage"] > 0, dropped
    assert s["impairment"]["outages"] == [{"link": "coordinator->rover/0", "start_s": 0.0, "duration_s": 1.0}]
    pr = s["protocol"]
    assert pr["retransmits"].get("cmd", 0) > 0 and pr["safe_stops"] >= 1, pr


def test_a_blackout_of_the_world_decentralized_plays_the_undisturbed_episodes(tmp_path):
    """Every link out of the world cut for 1 s (world->*): no rover is sent a vision, the world re-sends
    them, and the rovers decide on board as if nothing had happened, none on stale shares."""
    s = launch_with_outage(tmp_path, "world->*@0s+1s", "--mode", "decentralized", "--policy", "window-planner")
    assert [ep["actions"] for ep in s["episodes"]] == reference("window-planner")
    dropped = outage_dropped(s)
    assert list(dropped) == ["world->rover:outage"] and dropped["world->rover:outage"] > 0, dropped
    pr = s["protocol"]
    assert pr["retransmits"].get("vision", 0) > 0 and pr["decided_on_board"] == s["decisions"], pr


def test_a_bad_outage_is_refused_in_one_line():
    for bad, words in (("rover->moon@1s+1s", "names no link"), ("world->*@1s", "expected LINK@START+DURATION"),
                       ("world->*@1s+0s", "DURATION must be > 0"), ("world->*@soon+1s", "START 'soon' is not a duration")):
        r = run_cli("launch", "--outage", bad, timeout=60)
        (line,) = r.stderr.strip().splitlines()
        assert r.returncode == 2 and line.startswith("lunarfleet launch: error: --outage ") and words in line, r.stderr
