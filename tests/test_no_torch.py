"""`pip install lunarfleet` without extras has no torch, and a fleet episode on the shipped policy
runs there: a fresh virtual environment, the package installed from this tree, one launch."""
from __future__ import annotations

import json
import shutil
import subprocess
import venv
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SKIP = shutil.ignore_patterns(".git", ".venv", "runs", "out", "build", "*.egg-info", "__pycache__", ".pytest_cache",
                              ".hypothesis", "results", "tests")

IN_PROCESS = """
import json, sys
from experiments.evaluate import run_episode
from policies.registry import load_policy
from worldsim.config import preset
m = run_episode(load_policy("rainbow"), preset("paper"), 1000)
print(json.dumps({"success": bool(m["success"]), "torch": "torch" in sys.modules, "numba": "numba" in sys.modules}))
"""


@pytest.fixture
def bare_env(tmp_path) -> Iterator[Path]:
    """A fresh venv with the package installed from a copy of this tree, no extras. Both are removed when
    the test ends, passed or failed: the venv is some 600 MB, and a failure's message already carries the
    stderr that explains it."""
    src, env_dir = tmp_path / "src", tmp_path / "venv"
    try:
        shutil.copytree(ROOT, src, ignore=SKIP)  # a copy: the build never writes into this checkout
        venv.create(env_dir, with_pip=True)
        inst = subprocess.run([str(env_dir / "bin" / "python"), "-m", "pip", "install", "-q", str(src)],
                              capture_output=True, text=True, timeout=600)
        shutil.rmtree(src)  # installed, not linked: the venv no longer needs it
        if inst.returncode != 0:
            pytest.skip(f"cannot install the package's dependencies here: {inst.stderr.strip().splitlines()[-1:]}")
        yield env_dir
    finally:
        for built in (src, env_dir):
            shutil.rmtree(built, ignore_errors=True)


def test_fleet_runs_the_shipped_policy_without_torch(bare_env, tmp_path):
    py = bare_env / "bin" / "python"
    probe = subprocess.run([str(py), "-c", "import importlib.util as u; print(u.find_spec('torch') is None)"],
                           capture_output=True, text=True, timeout=60)
    assert probe.stdout.strip() == "True", "installing without extras brought torch"

    out = tmp_path / "demo.json"
    run = subprocess.run([str(bare_env / "bin" / "lunarfleet"), "launch", "--preset", "paper", "--policy", "rainbow",
                          "--episodes", "1", "--json", str(out)], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert run.returncode == 0, run.stderr[-2000:]
    summary = json.loads(out.read_text())
    assert summary["success_rate"] == 1.0 and summary["episodes"][0]["metrics"]["success"], summary["episodes"][0]

    inproc = subprocess.run([str(py), "-c", IN_PROCESS], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert inproc.returncode == 0, inproc.stderr[-2000:]
    got = json.loads(inproc.stdout.strip().splitlines()[-1])
    assert got["success"] and not got["torch"], got

    noray = subprocess.run([str(bare_env / "bin" / "lunarfleet"), "eval", "--policy", "bfs", "--seeds", "1000:1001",
                            "--no-progress", "--ray"], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert noray.returncode == 2 and "lunarfleet[ray]" in noray.stderr and "Traceback" not in noray.stderr, noray.stderr

    train = subprocess.run([str(bare_env / "bin" / "lunarfleet"), "train", "--seed", "1"], capture_output=True, text=True,
                           timeout=120, cwd=tmp_path)
    assert train.returncode == 2 and "lunarfleet[train]" in train.stderr and "Traceback" not in train.stderr
