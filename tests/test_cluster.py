"""`experiment --ray` and `eval --ray` on a real local Ray cluster: a head and one worker node,
both on this machine (ray.cluster_utils starts each as its own raylet), with more logical CPUs
than the machine's 2 cores (4 per node) so that a 4-process fleet fits on either node. The points
and maps must come out as a local run makes them; a node that dies mid-shard must cost a retry,
not a result. Skipped, saying so, only where Ray is not installed."""
from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import pytest

from tests.fleet_helpers import ROOT, load_json, processes_with, run_cli

ray = pytest.importorskip("ray", reason="Ray is not installed here (pip install 'lunarfleet[ray]')")
from ray.cluster_utils import Cluster  # noqa: E402

# both modes (decentralized: every rover runs the policy on board, the same actions with no loss)
SWEEP = ("--policy", "belief-greedy", "--episodes", "2", "--shard-episodes", "1", "--delay", "3ms", "--loss", "0",
         "--mode", "centralized,decentralized", "--no-progress", "--json")
SAME = ("success_rate", "path_mean", "applied", "decisions", "episodes", "double_applied")
EVAL_TIMINGS = {"calculating_ms", "responding_ms", "decision_p50_ms", "round_ms_p50", "round_ms_p99", "round_ms_max",
                "peak_rss_mib"}


@pytest.fixture(scope="module")
def cluster():
    c = Cluster(initialize_head=True, head_node_args={"num_cpus": 4})
    worker = c.add_node(num_cpus=4)
    c.wait_for_nodes()
    yield c, worker
    c.shutdown()


def _points(out) -> list[dict]:
    return load_json(out / "points.json")["points"]


@pytest.mark.slow  # two sweeps one after the other (34-40 s); the other tests here run every Ray path but this comparison
@pytest.mark.timeout(600)
def test_experiment_on_ray_matches_the_local_run(tmp_path, cluster):
    c, _ = cluster
    local = run_cli("experiment", *SWEEP, "--parallel", "2", "--out", str(tmp_path / "local"), timeout=280)
    assert local.returncode == 0, local.stdout + local.stderr
    on_ray = run_cli("experiment", *SWEEP, "--ray", c.address, "--out", str(tmp_path / "ray"), timeout=280)
    assert on_ray.returncode == 0, on_ray.stdout + on_ray.stderr
    a, b = _points(tmp_path / "local"), _points(tmp_path / "ray")
    assert [{k: p[k] for k in SAME} for p in a] == [{k: p[k] for k in SAME} for p in b]
    assert all(p["success_rate"] == 1.0 and p["fleet_errors"] == [] for p in b)
    assert [p["mode"] for p in b] == ["centralized", "decentralized"] and b[0]["decisions"] == b[1]["decisions"]
    meta = load_json(tmp_path / "ray" / "points.json")["ray"]
    assert meta["shards"] == 4 and meta["retried"] == 0 and meta["failed"] == 0
    assert sum(meta["nodes"].values()) == 4 and meta["cpus_per_task"] == 4  # world, coordinator, 2 rovers
    assert "4 shards on" in on_ray.stderr and "0 retried" in on_ray.stderr
    for name in ("points.csv", "points.md", "response_per_point.png", "metrics_vs_delay.png", "metrics_vs_loss.png"):
        assert (tmp_path / "ray" / name).stat().st_size > 0


@pytest.mark.timeout(400)
def test_a_shard_whose_node_dies_is_retried_elsewhere(tmp_path, cluster):
    """The worker node is killed while a fleet runs on it: the shard runs again on the head (and
    a fresh node), and the point's metrics are those of an undisturbed run."""
    c, worker = cluster
    marker = "--impair-seed 9173"  # this run's fleets, and no one else's
    killed = threading.Event()

    def kill_when_a_fleet_runs_on_the_worker() -> None:
        deadline = time.monotonic() + 200
        while time.monotonic() < deadline and not killed.is_set():
            worker_pids = _descendants(worker.all_processes)
            if any(pid in worker_pids for pid, _ in processes_with(marker)):
                time.sleep(0.3)  # its fleet is starting: the shard is under way, far from done
                c.remove_node(worker, allow_graceful=False)
                killed.set()
                return
            time.sleep(0.1)

    t = threading.Thread(target=kill_when_a_fleet_runs_on_the_worker, daemon=True)
    t.start()
    try:
        r = run_cli("experiment", "--policy", "bfs", "--episodes", "2", "--shard-episodes", "1", "--delay", "0",
                    "--loss", "0", "--impair-seed", "9173", "--ray-cpus-per-fleet", "4", "--ray", c.address,
                    "--no-progress", "--out", str(tmp_path / "ray"), timeout=280)
    finally:
        killed.set()
        t.join(5)
        c.add_node(num_cpus=4)  # the next test (and this module's teardown) has two nodes again
    assert r.returncode == 0, r.stdout + r.stderr
    meta = load_json(tmp_path / "ray" / "points.json")["ray"]
    assert meta["retried"] >= 1 and meta["failed"] == 0, meta
    (p,) = _points(tmp_path / "ray")
    assert p["success_rate"] == 1.0 and p["episodes"] == 2 and p["fleet_errors"] == []
    assert not processes_with(marker), "a fleet outlived its dead node"


def test_a_shard_that_fails_its_own_way_is_reported_not_retried(tmp_path, cluster):
    """A fleet that cannot start (99 rovers do not fit the paper world) fails the same way on every
    node: not retried; the point names the node and the fleet's own error; the exit code is 1. Its
    CPU demand (101 processes) is capped to the largest node, with a note, so it can be placed."""
    c, _ = cluster
    r = run_cli("experiment", "--policy", "bfs", "--episodes", "1", "--delay", "0", "--loss", "0",
                "--launch-arg=--rovers=99", "--ray", c.address, "--no-progress", "--json",
                "--out", str(tmp_path / "ray"), timeout=200)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "note: 101 CPUs per shard wanted, the largest node has 4" in r.stderr
    (p,) = _points(tmp_path / "ray")
    (err,) = p["fleet_errors"]
    assert err.startswith("on ") and "launch exited 2" in err and "--rovers 99 does not fit preset paper" in err, err
    meta = load_json(tmp_path / "ray" / "points.json")["ray"]
    assert meta["retried"] == 0 and meta["shards"] == 1 and meta["failed"] == 1


def _descendants(procs: dict) -> set[int]:
    """Every pid below a node's processes (its raylet's workers and what they started)."""
    roots = {info.process.pid for infos in procs.values() for info in infos}
    children: dict[int, list[int]] = {}
    for pid, cmd in processes_with(""):
        try:
            ppid = int(open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        children.setdefault(ppid, []).append(pid)
    out, todo = set(), list(roots)
    while todo:
        pid = todo.pop()
        if pid not in out:
            out.add(pid)
            todo.extend(children.get(pid, []))
    return out


def test_eval_on_ray_writes_the_local_result(tmp_path, cluster):
    c, _ = cluster
    args = ("eval", "--policy", "bfs", "--seeds", "1000:1010", "--no-progress")
    local = run_cli(*args, "--json", str(tmp_path / "local.json"), timeout=240)
    assert local.returncode == 0, local.stdout + local.stderr
    on_ray = run_cli(*args, "--ray", c.address, "--ray-block", "3", "--json", str(tmp_path / "ray.json"), timeout=240)
    assert on_ray.returncode == 0, on_ray.stdout + on_ray.stderr
    a, b = load_json(tmp_path / "local.json"), load_json(tmp_path / "ray.json")
    info = b.pop("ray")
    assert info["shards"] == 4 and sum(info["nodes"].values()) == 4 and info["retried"] == 0
    assert _without_timings(a) == _without_timings(b)
    assert json.dumps(a["episodes"][0]["actions"]) == json.dumps(b["episodes"][0]["actions"])


def _without_timings(res: dict) -> dict:
    return {"summary": {k: v for k, v in res["summary"].items() if k not in EVAL_TIMINGS},
            "episodes": [{k: v for k, v in e.items() if k not in EVAL_TIMINGS} for e in res["episodes"]],
            **{k: v for k, v in res.items() if k not in ("summary", "episodes")}}


def test_nothing_imports_ray_without_the_flag():
    code = ("import sys; from lunarfleet.cli import build_parser; build_parser(); "
            "import lunarfleet.experiment, lunarfleet.launcher, experiments.evaluate as e; "
            "from worldsim.config import preset; e.evaluate('bfs', 'paper', range(1000, 1001), progress=False); "
            "print('ray' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0 and r.stdout.strip() == "False", r.stdout + r.stderr


def test_bad_ray_settings_are_refused_before_anything_starts(tmp_path):
    r = run_cli("experiment", "--policy", "bfs", "--ray", "--ray-cpus-per-fleet", "0", "--out", str(tmp_path))
    assert r.returncode == 2 and "--ray-cpus-per-fleet" in r.stderr and "Traceback" not in r.stderr
    r = run_cli("eval", "--policy", "bfs", "--seeds", "1000:1002", "--ray", "--ray-block", "0")
    assert r.returncode == 2 and "--ray-block" in r.stderr and "Traceback" not in r.stderr
    r = run_cli("experiment", "--policy", "bfs", "--ray", "127.0.0.1:1", "--out", str(tmp_path), timeout=120)
    assert r.returncode == 2 and "cannot connect" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "points.json").exists()
