"""A decision maker restarted mid-episode with a stateful policy plays the undisturbed episode: the
world sends it the episode's history and it replays every decision before the pending one through
its policy, so a belief map, visit counts or a seeded RNG are what they were. Without it, belief-greedy
on seed 610071 restarted anywhere from decision 15 to 45 waits at decision 49 where the undisturbed run
moves, and takes 91 decisions instead of 89 (the chaos run that found it killed the coordinator)."""
from __future__ import annotations

import json
import os
import signal

import pytest

from coordinator.coordinator import replay_history
from experiments.evaluate import run_episode
from policies.base import checked_act, checked_reset
from policies.registry import load_policy
from radio import wire
from radio.journal import read_journal
from tests.fleet_helpers import fresh_run, load_json, lunarfleet, processes_with, wait_for
from worldsim.engine import World
from worldsim.knowledge import blender_guard
from worldsim.run import limits_of, run_config
from worldsim.server import history_body

CFG = run_config("paper")

SEED = 610071  # belief-greedy's memory decides this episode at decision 49 (see the module's docstring)
KILL_AT = 20  # decisions applied before the kill: inside the window where a fresh memory diverges


def decisions_applied(journal) -> int:
    """The events the world has journaled: decisions applied, whatever the fleet mode."""
    try:
        records, _ = read_journal(journal)
    except OSError:
        return 0
    return sum(1 for r in records if wire.decode_header(r.data)[0] == "event")


def kill_after(tmp_path, marker: str, *mode: str) -> dict:
    """One belief-greedy episode, the process whose command line has `marker` SIGKILLed once the world
    has applied KILL_AT decisions and restarted; the run's summary."""
    run, logs = fresh_run(), tmp_path / "logs"
    proc = lunarfleet("launch", "--run", run, "--policy", "belief-greedy", "--episodes", "1", "--seed", str(SEED),
                      "--delay", "5ms", "--restart-on-crash", "--logs", str(logs), "--json", str(tmp_path / "s.json"),
                      "--no-progress", *mode)
    wait_for(lambda: decisions_applied(logs / "world.journal") >= KILL_AT, 120, f"{KILL_AT} decisions applied")
    (victim,) = [pid for pid, cmd in processes_with(f"lunar/{run}") if marker in cmd]
    os.kill(victim, signal.SIGKILL)
    out, _ = proc.communicate(timeout=180)
    assert proc.returncode == 0, out
    s = load_json(tmp_path / "s.json")
    assert sum(s["processes"]["restarts"].values()) == 1, s["processes"]
    return s


def played(s: dict) -> list[list[int]]:
    """The actions of every episode of a run's summary (or of the episodes file streamed beside it)."""
    if "episodes" in s:
        return [ep["actions"] for ep in s["episodes"]]
    with open(s["episodes_file"]) as f:
        return [json.loads(line)["actions"] for line in f]


def reference() -> list[int]:
    return run_episode(load_policy("belief-greedy"), CFG, SEED, blender_sync=True)["actions"]


def played_on(policy, actions: list[int]) -> list[int]:
    """The episode's actions when `policy` (reset, and perhaps given its memory) takes over after `actions`."""
    world = World.from_seed(CFG, SEED)
    for a in actions:
        world.step(a)
    out = list(actions)
    while not world.done:
        a = checked_act(policy, world.observe())
        a = blender_guard(a, world.turn, world.positions, world.carrying, world.map.blender, CFG.zone_radius)[0]
        out.append(a)
        world.step(a)
    return out


def test_the_worlds_history_replayed_gives_a_reset_policy_its_memory():
    """In process, the mechanism: the world's `history` of the first KILL_AT decisions, through the wire,
    replayed into a reset belief-greedy, which then plays the undisturbed episode; reset alone, it does not."""
    ref = reference()
    data = wire.encode("history", wire.NO_DECISION, history_body(CFG, "coordinator", 0, SEED, 0, ref[:KILL_AT]), "world")
    history = wire.decode(data, "history", limits_of(CFG)).body
    fresh, replayed = load_policy("belief-greedy"), load_policy("belief-greedy")
    for p in (fresh, replayed):
        checked_reset(p, CFG, None, SEED)
    assert replay_history(replayed, CFG, history, blender_sync=True) == 0  # every decision came out as applied
    assert played_on(replayed, ref[:KILL_AT]) == ref
    forgetful = played_on(fresh, ref[:KILL_AT])
    assert len(forgetful) == 91 and forgetful[49] == 0 and ref[49] == 3  # the bug: a fresh memory waits at 49


def test_a_history_whose_columns_disagree_is_refused():
    body = history_body(CFG, "coordinator", 0, SEED, 0, reference()[:5])
    for bad in ({"visions": body["visions"][:-1]}, {"actions": body["actions"][:-1]},
                {"decisions": body["decisions"][::-1]}, {"carrying": body["carrying"][:-1]}):
        try:
            wire.validate("history", {**body, **bad}, limits_of(CFG))
        except wire.WireError as e:
            assert e.reason in ("bad_size", "out_of_range"), e
        else:
            raise AssertionError(f"accepted {list(bad)}")


@pytest.mark.slow
def test_a_restarted_coordinator_rebuilds_its_policy_memory_from_the_history(tmp_path):
    s = kill_after(tmp_path, "coordinator.coordinator")
    assert s["took_over"]["running"] and s["took_over"]["pending"] >= KILL_AT, s["took_over"]
    assert played(s) == [reference()]
    recv = s["stats"]["coordinator"]["recv"]
    assert recv["replayed_decisions"] == s["took_over"]["pending"] - s["took_over"]["did0"]
    assert "replayed_differently" not in recv, recv
    assert s["protocol"]["double_applied"] == 0


@pytest.mark.slow
def test_a_rover_restarted_on_board_rebuilds_its_policy_memory_from_the_history(tmp_path):
    s = kill_after(tmp_path, "--rover 1 ", "--mode", "decentralized")  # rover 1 decides decision 49
    assert played(s) == [reference()]
    recv = s["stats"]["rover/1"]["recv"]
    assert recv["replayed_decisions"] >= KILL_AT and "joined_mid_episode" not in recv, recv
    assert s["protocol"]["double_applied"] == 0
