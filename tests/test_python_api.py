"""The Python API a notebook uses: `lunarfleet.evaluate` and `lunarfleet.launch` return typed
results with the console's `--json` fields, and refuse bad input as the console does."""
from __future__ import annotations

import json

import pytest

import lunarfleet
from experiments.evaluate import run_episode
from policies.planners.bfs import GreedyBFSPolicy
from policies.registry import load_policy
from tests.fleet_helpers import run_cli
from worldsim.run import run_config


def test_evaluate_returns_the_consoles_document_typed(tmp_path):
    r = lunarfleet.evaluate("bfs", seeds=range(1000, 1004))
    assert isinstance(r, lunarfleet.EvalResult) and r.policy == "bfs" and len(r.episodes) == 4
    assert run_cli("eval", "--policy", "bfs", "--seeds", "1000:1004", "--no-progress", "--json",
                   str(tmp_path / "e.json")).returncode == 0
    console = json.loads((tmp_path / "e.json").read_text())
    assert [e.actions for e in r.episodes] == [row["actions"] for row in console["episodes"]]
    assert r.success == console["summary"]["success"] and r.summary["path_length"] == console["summary"]["path_length"]
    assert all(isinstance(e, lunarfleet.Episode) and e.seed == 1000 + k for k, e in enumerate(r.episodes))


def test_evaluate_takes_a_policy_object():
    r = lunarfleet.evaluate(GreedyBFSPolicy(), seeds=[1000, 1001])
    ref = [run_episode(load_policy("bfs"), run_config("paper"), s) for s in [1000, 1001]]
    assert [e.actions for e in r.episodes] == [e["actions"] for e in ref]


def test_launch_runs_a_real_fleet_and_returns_its_summary():
    r = lunarfleet.launch(policy="bfs", episodes=1, seed=1000, delay="5ms")
    assert isinstance(r, lunarfleet.LaunchResult) and r.failure == "" and r.success == 1.0
    assert r.episodes[0].actions == run_episode(load_policy("bfs"), run_config("paper"), 1000, blender_sync=True)["actions"]
    assert r.decisions == len(r.episodes[0].actions) and r.response_us["p50"] > 0


@pytest.mark.parametrize("call,says", [
    (lambda: lunarfleet.launch(rovers=0), "--rovers: 0 is invalid"),
    (lambda: lunarfleet.launch(delay="5xs"), "--delay '5xs' is not a duration"),
    (lambda: lunarfleet.evaluate("nonesuch", seeds=[1000]), "unknown policy 'nonesuch'"),
    (lambda: lunarfleet.evaluate("bfs", preset="moon"), "invalid choice: 'moon'"),
])
def test_bad_input_raises_the_consoles_line(call, says):
    with pytest.raises(lunarfleet.LunarFleetError, match=None) as e:
        call()
    assert says in str(e.value) and "\n" not in str(e.value)
