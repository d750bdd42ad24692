"""The fleet as real processes over real Zenoh sessions: same answer as in process, clean
stops on signals, and garbage on every key expression counted and survived."""
from __future__ import annotations

import argparse
import collections
import os
import signal
import threading
import time

import msgpack
import pytest
import zenoh

import numpy as np

from experiments.evaluate import run_episode
from worldsim.knowledge import ObsAssembler, blender_guard
from policies.registry import load_policy
from tests.fleet_helpers import free_port, fresh_run, load_json, lunarfleet, processes_with, run_cli, wait_for
from radio import wire
from worldsim.engine import World, replay
from radio.mcap_reader import read_recording
from worldsim.run import run_config
from worldsim.server import changed_rovers


@pytest.mark.parametrize("preset_name", ["paper", "paper3"])
def test_assembled_observation_is_the_worlds_bit_for_bit(preset_name):
    """The coordinator patches the observation with the reports that changed; it must equal
    World.observe() after every decision (a random walk, so rovers meet and carry)."""
    cfg = run_config(preset_name)
    world, rng = World.from_seed(cfg, 7), np.random.default_rng(0)
    obs_of = ObsAssembler(cfg)
    changed = range(cfg.n_rovers)
    while not world.done and world.t < 300:
        for j in changed:
            obs_of.report(j, world.vision(j).tobytes(), world.positions[j].tolist(), world.map.mines[j].tolist(),
                          world.map.blender.tolist(), bool(world.carrying[j]))
        assert np.array_equal(obs_of.build(world.turn), world.observe())
        i, old = world.turn, tuple(world.positions[world.turn].tolist())
        world.step(int(rng.integers(0, 6)))
        changed = changed_rovers(world, i, old)
    positions = [[10, 10], [11, 9]]
    assert blender_guard(4, 0, positions, [True, True], [10, 10], 1) == (6, True)
    assert blender_guard(6, 0, positions, [True, False], [10, 10], 1) == (4, True)
    assert blender_guard(0, 0, positions, [True, False], [10, 10], 1) == (0, False)



# a replanning full-map controller, a planner with a plan as state, map-blind policies (the
# shipped Rainbow once its checkpoint exists)
POLICIES = {"bfs": ("bfs", None), "astar": ("astar", None), "obs-only": ("tests.fleet_helpers:ObsOnlyPolicy", 150),
            "rainbow": ("rainbow", None)}


@pytest.mark.parametrize("kind", sorted(POLICIES))
def test_fleet_equals_in_process(tmp_path, kind):
    spec, cap = POLICIES[kind]
    try:
        policy = load_policy(spec)
    except Exception as e:  # noqa: BLE001 - e.g. no shipped checkpoint yet
        pytest.skip(f"policy {spec} not loadable here: {e}")
    run, seed, episodes = fresh_run(), 1000, 2
    args = ["launch", "--run", run, "--policy", spec, "--episodes", str(episodes), "--seed", str(seed),
            "--record", str(tmp_path / "r.mcap"), "--json", str(tmp_path / "s.json")]
    if cap:
        args += ["--max-decisions", str(cap)]
    r = run_cli(*args)
    assert r.returncode == 0, r.stdout + r.stderr
    fleet = load_json(tmp_path / "s.json")
    cfg = run_config("paper", None, cap)
    ref = [run_episode(policy, cfg, seed + k, blender_sync=True) for k in range(episodes)]
    events = [m.body for _, m in read_recording(tmp_path / "r.mcap").by_kind("event")]
    for ep, want in zip(fleet["episodes"], ref):
        assert ep["actions"] == want["actions"]
        assert ep["metrics"] == {k: want[k] for k in ep["metrics"]}
        states = [e["positions"] for e in events if e["episode"] == ep["episode"]]
        assert states == [p.tolist() for p in replay(cfg, want["seed"], want["actions"]).trajectory][1:]
    assert fleet["recording"]["ok"] and not fleet["dropped"]
    assert not processes_with(f"lunar/{run}")


@pytest.mark.parametrize("how", ["SIGINT", "SIGTERM", "Ctrl-C", "SIGKILL", "SIGKILL+burst"])
def test_stopping_the_launcher_leaves_no_process_and_a_valid_mcap(tmp_path, how):
    """SIGINT / SIGTERM to the launcher; Ctrl-C in a terminal (SIGINT to the whole process
    group); SIGKILL of the launcher itself (the children get SIGTERM from PR_SET_PDEATHSIG).
    The kernel sends that signal again each time a child is re-parented to another of the dying
    launcher's threads, so "+burst" keeps signalling every child until it is gone: a second
    SIGTERM must not cut the cleanup the first one started (it once left the MCAP unfinished)."""
    run, mcap, logs = fresh_run(), tmp_path / "r.mcap", tmp_path / "logs"
    proc = lunarfleet("launch", "--run", run, "--policy", "bfs", "--episodes", "500", "--record", str(mcap),
                      "--logs", str(logs), start_new_session=True)
    wait_for(lambda: mcap.exists() and len(read_recording(mcap).messages) > 50, 60, "the fleet to run")
    children = [pid for pid, _ in processes_with(f"lunar/{run}")]
    if how == "Ctrl-C":
        os.killpg(proc.pid, signal.SIGINT)
    else:
        proc.send_signal(getattr(signal, how.split("+")[0]))
    if how.endswith("+burst"):
        deadline = time.monotonic() + 15
        while children and time.monotonic() < deadline:
            for pid in list(children):
                try:
                    with open(f"/proc/{pid}/cmdline", "rb") as f:
                        if f"lunar/{run}".encode() not in f.read():
                            raise ProcessLookupError  # gone, its pid taken by another process
                    os.kill(pid, signal.SIGTERM)
                except (ProcessLookupError, FileNotFoundError):
                    children.remove(pid)
            time.sleep(0.002)
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == (-9 if how.startswith("SIGKILL") else 130), out
    try:
        wait_for(lambda: not processes_with(f"lunar/{run}"), 15, "every child to exit")
    except AssertionError:
        left = processes_with(f"lunar/{run}")
        tails = {log.name: log.read_text(errors="replace")[-600:] for log in sorted(logs.glob("*.log"))}
        raise AssertionError(f"still running: {[c[:120] for _, c in left]}\nlogs: {tails}") from None
    rec = read_recording(mcap)
    assert rec.complete and len(rec.messages) > 50, rec.describe()
    for log in sorted(logs.glob("*.log")):
        assert "Traceback" not in log.read_text(errors="replace"), f"{log.name}:\n{log.read_text()[-2000:]}"


def _garbage(keys: wire.Keys, n_rovers: int, valid_too: bool):
    """Bad messages of every sort on every key expression of the run; with valid_too, also
    well-formed ones with stale, future or foreign ids (sent only once decision 5 is past, so
    that "stale" ids are stale)."""
    act = {"rover": 0, "action": 4, "policy_us": 0, "coord_us": 0, "rover_us": 0, "guard": False, "report_ns": 0,
           "report_us": 0, "cmd_us": 0}
    leaves = ["vision", "obs", "cmd", "act"]
    targets = [keys.rover(i, leaf) for i in range(n_rovers) for leaf in leaves] + [keys.rover(99, "act"), keys.rover(99, "obs")]
    targets += [keys.start, keys.map, keys.event, keys.result, keys.control, keys.stats("world")]
    for key in targets:
        yield key, os.urandom(40)
        yield key, msgpack.packb({"v": 2, "k": "act", "d": 1, "t": 0, "s": "x", "b": act})
        yield key, wire.encode("act", 1, act | {"action": 17}, "x")
        yield key, wire.encode(keys.kind_of(key) or "act", 3, {"nonsense": True}, "x")
    yield keys.rover(99, "act"), wire.encode("act", 2, act, "x")  # unknown rover
    for i in range(n_rovers):
        yield keys.act(i), wire.encode("act", 10**9, act | {"rover": i}, f"rover/{i}")  # future decision (spoofed sender)
        yield keys.act(i), wire.encode("act", 5, act | {"rover": 1 - i}, "x")  # rover id mismatch
        if valid_too:
            yield keys.act(i), wire.encode("act", 0, act | {"rover": i}, f"rover/{i}")  # stale
            yield keys.cmd(i), wire.encode("cmd", 0, {"rover": i, "action": 1, "policy_us": 0, "coord_us": 0,
                                                      "guard": False, "report_ns": 0, "report_us": 0},
                                           "coordinator")  # stale


def test_garbage_on_every_key_does_not_stop_an_episode(tmp_path):
    """A flood of garbage and well-formed lies on every key, from before the first decision to the
    end: the episodes are the in-process ones, every process counted drops, and launch fails in one
    line for the forged messages it saw. Deterministic under load: every process waits for a
    recorder (--expect-recorder, none started), whose liveliness token the flooder declares only
    once it is connected and flooding; it answers `finish` for the recorder too."""
    from tests.test_trust import Gate, plain_config

    run, port = fresh_run(), free_port()
    keys = wire.Keys(f"lunar/{run}")
    proc = lunarfleet("launch", "--run", run, "--policy", "bfs", "--port", str(port), "--episodes", "3",
                      "--child-arg=--expect-recorder", "--json", str(tmp_path / "s.json"))
    wait_for(lambda: any("worldsim.server" in c for _, c in processes_with(f"lunar/{run}")), 60, "the world")
    stop, past5, flooding, sent = threading.Event(), threading.Event(), threading.Event(), [0]

    def on_event(sample):
        if wire.decode(sample.payload.to_bytes(), "event").did >= 5:
            past5.set()

    def flood():
        with zenoh.open(plain_config(port)) as s:
            sub = s.declare_subscriber(keys.event, on_event, allowed_origin=zenoh.Locality.REMOTE)
            while not stop.is_set():
                for key, data in _garbage(keys, 2, past5.is_set()):
                    s.put(key, data)
                    sent[0] += 1
                flooding.set()
                time.sleep(0.002)
            sub.undeclare()

    t = threading.Thread(target=flood, daemon=True)
    t.start()
    with zenoh.open(plain_config(port)) as gate_session:
        gate = Gate(gate_session, keys)
        assert flooding.wait(60)
        gate.open()
        out, _ = proc.communicate(timeout=180)
    stop.set()
    t.join(5)
    assert proc.returncode == 1 and "error: forged messages were received and dropped" in out, out
    s = load_json(tmp_path / "s.json")
    assert s["success_rate"] == 1.0 and sent[0] > 100
    policy, cfg = load_policy("bfs"), run_config("paper")
    ref = [run_episode(policy, cfg, s, blender_sync=True) for s in [1000, 1001, 1002]]
    assert [ep["actions"] for ep in s["episodes"]] == [r["actions"] for r in ref]
    said = next(ln for ln in out.splitlines() if ln.startswith("error: "))  # the problem; where the logs are kept
    assert s["protocol"]["double_applied"] == 0 and s["problems"] == [said.removeprefix("error: ").split("; logs kept in ")[0]]
    dropped = s["dropped"]
    for role in ("world", "coordinator", "rover/0", "rover/1"):
        assert sum(dropped.get(role, {}).values()) > 0, (role, dropped)
    reasons = {reason for d in dropped.values() for reason in d}
    assert {"not_msgpack", "bad_version", "out_of_range", "unknown_rover", "out_of_window", "stale",
            "rover_mismatch"} <= reasons, reasons
    assert not processes_with(f"lunar/{run}")


def test_router_topology_gives_the_same_answer(tmp_path):
    """Every process a Zenoh client of a router (the multi-host setup), on loopback."""
    run = fresh_run()
    r = run_cli("launch", "--run", run, "--policy", "bfs", "--topology", "router", "--episodes", "1", "--json", str(tmp_path / "s.json"))
    assert r.returncode == 0, r.stdout + r.stderr
    s = load_json(tmp_path / "s.json")
    assert s["episodes"][0]["actions"] == run_episode(load_policy("bfs"), run_config("paper"), 1000, blender_sync=True)["actions"]
    assert "router" in s["processes"]["rss_mib"]
    assert not processes_with(f"lunar/{run}")


def test_a_rover_that_dies_stops_the_run_by_name():
    run = fresh_run()
    proc = lunarfleet("launch", "--run", run, "--policy", "bfs", "--episodes", "500")
    wait_for(lambda: any("--rover 1" in cmd for _, cmd in processes_with(f"lunar/{run}")), 60, "rover 1")
    time.sleep(1.0)
    (pid, _), = [p for p in processes_with(f"lunar/{run}") if "--rover 1" in p[1]]
    os.kill(pid, signal.SIGKILL)
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 2 and ("rover/1 disappeared" in out or "rover/1 was killed (SIGKILL)" in out), out
    assert not processes_with(f"lunar/{run}")


@pytest.mark.parametrize("argv, says", [
    (("launch", "--rovers", "0"), "argument --rovers: 0 is invalid: must be >= 1"),
    (("launch", "--rovers", "2000"), "--rovers 2000 does not fit preset paper"),
    (("launch", "--max-decisions", "0"), "argument --max-decisions: 0 is invalid"),
    (("launch", "--episodes", "-1"), "argument --episodes: -1 is invalid"),
    (("launch", "--copies", "0"), "argument --copies: 0 is invalid"),
    (("launch", "--spin-us", "-5"), "argument --spin-us: -5 is invalid"),
    (("launch", "--spin-us", "2e6"), "--spin-us 2000000.0 is invalid"),
    (("launch", "--port", "99999"), "argument --port: 99999 is invalid: must be <= 65535"),
    (("launch", "--rto-ms", "-3"), "argument --rto-ms: -3 is invalid"),
    (("launch", "--rto-min-ms", "300", "--rto-ms", "200"), "--rto-min-ms 300.0 <= --rto-ms 200.0"),
    (("launch", "--timeout", "-1"), "argument --timeout: -1 is invalid"),
    (("launch", "--seed", "-5"), "argument --seed: -5 is invalid"),
    (("launch", "--loss", "2"), "argument --loss: 2 is invalid: must be <= 1"),
    (("launch", "--hold-s", "nan"), "argument --hold-s: 'nan' is not a duration"),
    (("launch", "--loss", "nan"), "argument --loss: 'nan' is not finite"),
    (("launch", "--secure", "/nonexistent-certs"), "--secure /nonexistent-certs: no ca.pem"),
    (("launch", "--preset", "large16", "--policy", "rainbow"),
     "trained for height=20 but the world has height=64; use --policy pibt for this world"),
    (("experiment", "--out", "x", "--copies", "0"), "--copies"),
    (("experiment", "--out", "x", "--episodes", "-1"), "argument --episodes: -1 is invalid"),
    (("coordinator", "--episodes", "-1"), "argument --episodes: -1 is invalid"),
    (("rover", "--rover", "5"), "--rover 5 is invalid: the run has rovers 0..1"),
    (("record", "x.mcap", "--flush-ms", "0"), "argument --flush-ms: 0 is invalid"),
    (("replay", "x.mcap", "--speed", "-1"), "argument --speed: -1 is invalid"),
    (("certs", "x", "--rovers", "0"), "argument --rovers: 0 is invalid"),
    (("world-demo", "--seed", "-1"), "argument --seed: -1 is invalid"),
])
def test_bad_input_gets_one_line_before_any_process_starts(argv, says):
    from tests.fleet_helpers import run_cli
    r = run_cli(*argv, timeout=60)
    assert r.returncode == 2 and says in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "launching" not in r.stdout


def test_spinning_fleet_decides_the_same_and_times_every_hop(tmp_path):
    """--spin-us polls instead of sleeping: the same actions as in process, and the summary splits
    each response into its four one-way hops (each > 0, together below the response's p99)."""
    out = tmp_path / "s.json"
    r = run_cli("launch", "--run", fresh_run(), "--policy", "bfs", "--episodes", "1", "--seed", "1000",
                "--spin-us", "500", "--json", str(out))
    assert r.returncode == 0, r.stdout + r.stderr
    s = load_json(out)
    ref = run_episode(load_policy("bfs"), run_config("paper", None), 1000, blender_sync=True)
    assert s["episodes"][0]["actions"] == ref["actions"] and s["spin_us"] == 500
    parts = s["response_parts_us"]
    hops = [parts[f"hop_{h}"]["p50"] for h in ("vision", "report", "cmd", "act")]
    assert all(h > 0 for h in hops) and parts["hop_vision"]["n"] == s["decisions"], parts
    assert sum(hops) < s["response_us"]["p99"] + s["response_us"]["max"], (hops, s["response_us"])


def test_a_checkpoint_that_would_run_code_is_refused_in_one_line_without_unsafe_advice(tmp_path):
    """A .pt whose unpickling needs a global (code) is refused before any process starts; torch's
    own message (re-run with weights_only=False, i.e. run the file's code) is not passed on."""
    torch = pytest.importorskip("torch")
    bad = tmp_path / "bad.pt"
    torch.save({"model": collections.OrderedDict(w=1), "run": argparse.Namespace(x=1)}, bad)
    r = run_cli("launch", "--policy", str(bad), timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "weights_only" not in r.stderr and "Re-running" not in r.stderr, r.stderr  # torch's words, none of them
    assert str(bad) in r.stderr and "launching" not in r.stdout
