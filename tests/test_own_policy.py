"""A user's own policy in the fleet without touching the source: `module:attr` from the user's
folder in `eval` and in a real fleet under delay, an installed package's policy by name, a
policy served over Zenoh by a process written only from the documented schemas, and a policy
that fails costing the run neither its recording nor a traceback."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from experiments.evaluate import run_episode
from policies.registry import load_policy
from radio.mcap_reader import read_recording
from tests.fleet_helpers import ROOT, free_port
from worldsim.run import run_config

WRAPPER = """
from policies.planners.bfs import GreedyBFSPolicy


class Wrapped(GreedyBFSPolicy):
    name = "wrapped-bfs"


def make():
    return Wrapped()
"""


def cli(*args: str, cwd: Path, env: dict[str, str] | None = None, timeout: float = 180) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "lunarfleet.cli", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout, env=env)


def actions_of(summary: Path) -> list[list[int]]:
    return [e["actions"] for e in json.loads(summary.read_text())["episodes"]]


@pytest.fixture
def user_dir(tmp_path: Path) -> Path:
    """A folder outside the tree, holding the user's module (not on any path but the current folder)."""
    (tmp_path / "my_policy.py").write_text(WRAPPER)
    return tmp_path


def test_eval_plays_a_module_from_the_users_folder(user_dir: Path) -> None:
    for spec in ("my_policy:Wrapped", "my_policy:make", "my_policy.py:Wrapped"):
        r = cli("eval", "--policy", spec, "--seeds", "1000:1004", "--no-progress", "--json", str(user_dir / "e.json"),
                cwd=user_dir)
        assert r.returncode == 0, r.stderr
        rows = json.loads((user_dir / "e.json").read_text())["episodes"]
        ref = [run_episode(load_policy("bfs"), run_config("paper"), s) for s in [1000, 1001, 1002, 1003]]
        assert [row["actions"] for row in rows] == [e["actions"] for e in ref], spec


def test_a_real_fleet_under_delay_plays_a_users_module(user_dir: Path) -> None:
    r = cli("launch", "--policy", "my_policy:Wrapped", "--episodes", "2", "--seed", "1000", "--delay", "20ms",
            "--json", str(user_dir / "s.json"), cwd=user_dir)
    assert r.returncode == 0, r.stdout + r.stderr
    assert actions_of(user_dir / "s.json") == [run_episode(load_policy("bfs"), run_config("paper"), s, blender_sync=True)
                                               ["actions"] for s in [1000, 1001]]


def test_an_installed_packages_policy_appears_by_name(tmp_path: Path) -> None:
    """A distribution on the path (its dist-info, as pip leaves it) adds `wrapped` through the
    entry-point group: it is in --help, in the unknown-policy error, and it plays."""
    (tmp_path / "userpkg.py").write_text(WRAPPER)
    info = tmp_path / "userpkg-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: userpkg\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[lunarfleet.policies]\nwrapped = userpkg:Wrapped\n")
    env = {**os.environ, "PYTHONPATH": f"{tmp_path}{os.pathsep}{ROOT}"}
    assert "wrapped" in cli("eval", "--help", cwd=ROOT, env=env).stdout
    bad = cli("eval", "--policy", "nonesuch", "--seeds", "1000:1001", cwd=ROOT, env=env)
    assert bad.returncode != 0 and "'wrapped'" in bad.stderr and "Traceback" not in bad.stderr
    r = cli("eval", "--policy", "wrapped", "--seeds", "1000:1002", "--no-progress", cwd=ROOT, env=env)
    assert r.returncode == 0 and "success" in r.stdout, r.stderr


# A policy server written from docs/policies.md and docs/schemas/ alone: plain zenoh and msgpack.
SCHEMA_ONLY_SERVER = r'''
import sys, time, msgpack, zenoh

key, endpoint = sys.argv[1], sys.argv[2]
conf = zenoh.Config()
conf.insert_json5("listen/endpoints", f'["{endpoint}"]')
conf.insert_json5("scouting/multicast/enabled", "false")
MOVES = [(-1, 0), (1, 0), (0, -1), (0, 1)]

def decide(b):
    me = b["rover"]; here = b["positions"][me]; carrying = b["carrying"]
    mine, blender, zr = b["mines"][me], b["blender"], b["zone_radius"]
    in_zone = lambda c: max(abs(c[0] - blender[0]), abs(c[1] - blender[1])) <= zr
    if not carrying[me] and here == mine:
        return 5
    if all(carrying) and all(in_zone(p) for p in b["positions"]):
        return 6
    if carrying[me] and in_zone(here):
        return 4
    target = blender if carrying[me] else mine
    side = int(round((len(b["vision"]) // 5) ** 0.5)); r0 = side // 2
    v = lambda ch, r, c: b["vision"][(ch * side + r) * side + c]
    best, best_d = 4, None
    for a, (dr, dc) in enumerate(MOVES):
        r, c = r0 + dr, r0 + dc
        if v(4, r, c) or v(0, r, c) == 2 or v(1, r, c):
            continue
        d = abs(here[0] + dr - target[0]) + abs(here[1] + dc - target[1])
        if best_d is None or d < best_d:
            best, best_d = a, d
    return best

def on_query(q):
    m = msgpack.unpackb(q.payload.to_bytes(), raw=False)
    action = decide(m["b"]) if m["k"] == "policy_act" else -1
    body = {"action": action, "name": "schema-only", "needs_full_map": False, "values": [], "error": ""}
    q.reply(q.key_expr, msgpack.packb({"v": 1, "k": "policy_reply", "d": m["d"], "t": time.time_ns(),
                                       "s": "schema-only", "b": body}, use_bin_type=True))

with zenoh.open(conf) as s:
    s.declare_queryable(key, on_query)
    print("READY", flush=True)
    time.sleep(3600)
'''

SAME_RULE_IN_PROCESS = """
import numpy as np
from policies.decoded import DecodedPolicy
from worldsim.engine import MOVES


class SameRule(DecodedPolicy):
    def decide(self, view):
        me, here = view.rover, view.position
        if not view.carrying[me] and (here == view.mines[me]).all():
            return 5
        if view.carrying.all() and all(view.in_zone(p) for p in view.positions):
            return 6
        if view.carrying[me] and view.in_zone(here):
            return 4
        moves = view.open_moves()
        if not moves:
            return 4
        return int(moves[int(np.argmin([np.abs(here + MOVES[a] - view.target).sum() for a in moves]))])
"""


def start_server(argv: list[str], cwd: Path) -> subprocess.Popen:
    proc = subprocess.Popen(argv, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if "READY" in line:
            return proc
        if proc.poll() is not None:
            break
    proc.kill()
    raise AssertionError(f"policy server did not start: {proc.stdout.read()}")


def test_a_server_written_from_the_schemas_plays_the_same_episodes(tmp_path: Path) -> None:
    (tmp_path / "server.py").write_text(SCHEMA_ONLY_SERVER)
    (tmp_path / "same_rule.py").write_text(SAME_RULE_IN_PROCESS)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    server = start_server([sys.executable, str(tmp_path / "server.py"), "tests/schema-only", endpoint], tmp_path)
    try:
        served = cli("launch", "--policy", f"zenoh:tests/schema-only@{endpoint}", "--episodes", "2", "--seed", "1000",
                     "--max-decisions", "200", "--json", str(tmp_path / "served.json"), cwd=tmp_path)
        assert served.returncode == 0, served.stdout + served.stderr
    finally:
        server.kill()
    here = cli("launch", "--policy", "same_rule:SameRule", "--episodes", "2", "--seed", "1000", "--max-decisions", "200",
               "--json", str(tmp_path / "here.json"), cwd=tmp_path)
    assert here.returncode == 0, here.stdout + here.stderr
    assert actions_of(tmp_path / "served.json") == actions_of(tmp_path / "here.json")


FAILING = """
import time
from policies.planners.bfs import GreedyBFSPolicy


class Counting(GreedyBFSPolicy):
    def reset(self, cfg, world_map, seed):
        super().reset(cfg, world_map, seed)
        self.n = 0

    def act(self, obs):
        self.n += 1
        return self.fail() if self.n == 8 else super().act(obs)


class Raises(Counting):
    def fail(self):
        raise KeyError("boom")


class OutOfRange(Counting):
    def fail(self):
        return 9


class Slow(Counting):
    def fail(self):
        time.sleep(0.5)
        return 4


class NoAct:
    def reset(self, cfg, world_map, seed):
        pass
"""


@pytest.mark.parametrize("attr,flags,says", [
    ("Raises", [], "raised KeyError: 'boom'"),
    ("OutOfRange", [], "returned 9, not an action 0..6"),
    ("Slow", ["--policy-timeout", "200ms"], "over the policy timeout of 200 ms"),
])
def test_a_failing_policy_stops_the_run_with_one_line_and_a_readable_recording(tmp_path, attr, flags, says):
    (tmp_path / "failing.py").write_text(FAILING)
    r = cli("launch", "--policy", f"failing:{attr}", "--episodes", "2", "--record", str(tmp_path / "r.mcap"), *flags,
            cwd=tmp_path, timeout=120)
    assert r.returncode != 0
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("error")]
    assert len(errors) == 1 and f"failing:{attr}" in errors[0] and "decision 7" in errors[0] and says in errors[0], r.stderr
    assert "Traceback" not in r.stdout + r.stderr
    assert read_recording(tmp_path / "r.mcap").complete


def test_a_policy_server_that_disappears_stops_the_run(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    server = start_server([sys.executable, "-m", "lunarfleet.cli", "serve-policy", "bfs", "--key", "tests/gone",
                           "-l", endpoint], ROOT)
    run = subprocess.Popen([sys.executable, "-m", "lunarfleet.cli", "launch", "--policy", f"zenoh:tests/gone@{endpoint}",
                            "--episodes", "50", "--record", str(tmp_path / "r.mcap"), "--policy-timeout", "1s"],
                           cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(6)
    server.kill()
    out, err = run.communicate(timeout=120)
    assert run.returncode != 0
    errors = [ln for ln in err.splitlines() if ln.startswith("error")]
    assert len(errors) == 1 and "zenoh:tests/gone" in errors[0] and "no reply" in errors[0], err
    assert read_recording(tmp_path / "r.mcap").complete


def test_a_policy_that_cannot_be_a_policy_is_refused_before_any_process_starts(tmp_path: Path) -> None:
    (tmp_path / "failing.py").write_text(FAILING)
    for spec, says in (("failing:NoAct", "has no act method"), ("missing_module:X", "cannot import module"),
                       ("failing:Nope", "has no 'Nope'"), ("zenoh:nobody/home@tcp/127.0.0.1:9", "cannot reach")):
        r = cli("launch", "--policy", spec, "--record", str(tmp_path / "x.mcap"), cwd=tmp_path, timeout=60)
        assert r.returncode != 0 and says in r.stderr and "Traceback" not in r.stderr, (spec, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert not (tmp_path / "x.mcap").exists()


@pytest.mark.parametrize("example", ["random_policy.py:RandomLegal", "greedy_policy.py:Greedy"])
def test_the_examples_play_a_real_fleet_under_delay_and_loss(tmp_path: Path, example: str) -> None:
    src = ROOT / "examples" / example.split(":")[0]
    assert len(src.read_text().splitlines()) <= 40
    r = cli("launch", "--policy", f"{ROOT / 'examples' / example}", "--episodes", "1", "--max-decisions", "60",
            "--delay", "20ms", "--loss", "0.1", "--json", str(tmp_path / "s.json"), cwd=tmp_path, timeout=240)
    assert r.returncode == 0, r.stdout + r.stderr
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["decisions"] > 0 and s["protocol"]["applied"] == s["decisions"] and s["protocol"]["double_applied"] == 0


def test_eval_on_ray_plays_a_users_module(user_dir: Path) -> None:
    pytest.importorskip("ray")
    r = cli("eval", "--policy", "my_policy:Wrapped", "--seeds", "1000:1004", "--ray", "--ray-block", "2", "--no-progress",
            "--json", str(user_dir / "e.json"), cwd=user_dir, timeout=300)
    assert r.returncode == 0, r.stderr
    rows = json.loads((user_dir / "e.json").read_text())["episodes"]
    ref = [run_episode(load_policy("bfs"), run_config("paper"), s) for s in [1000, 1001, 1002, 1003]]
    assert [row["actions"] for row in rows] == [e["actions"] for e in ref]


ON_BOARD_FAILING = """
from policies.planners.belief_greedy import BeliefGreedyPolicy


class Raises(BeliefGreedyPolicy):
    def reset(self, cfg, world_map, seed):
        super().reset(cfg, world_map, seed)
        self.n = 0

    def act(self, obs):
        self.n += 1
        if self.n == 12:
            raise KeyError("boom")
        return super().act(obs)
"""


def test_a_policy_failing_on_board_stops_the_decentralized_run_with_one_line(tmp_path: Path) -> None:
    (tmp_path / "on_board.py").write_text(ON_BOARD_FAILING)
    r = cli("launch", "--mode", "decentralized", "--policy", "on_board:Raises", "--episodes", "2",
            "--record", str(tmp_path / "r.mcap"), cwd=tmp_path, timeout=120)
    assert r.returncode != 0
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("error")]
    assert len(errors) == 1 and "failed on board rover" in errors[0] and "KeyError: 'boom'" in errors[0], r.stderr
    assert "Traceback" not in r.stdout + r.stderr
    assert read_recording(tmp_path / "r.mcap").complete
