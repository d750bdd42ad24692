"""Helpers for the fleet tests: a map-blind policy, launching, and looking for leftover processes."""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np

from worldsim.config import WorldConfig
from worldsim.observation import centralized_layout

ROOT = Path(__file__).resolve().parents[1]


class ObsOnlyPolicy:
    """A seeded, map-blind policy (needs_full_map = False, like a learned one): step toward the
    current target read from the observation, with a seeded random move one time in five."""

    name = "obs-only"
    needs_full_map = False

    def reset(self, cfg: WorldConfig, world_map, seed: int) -> None:
        assert world_map is None
        lay = {name: sl for name, sl, _ in centralized_layout(cfg)}
        self.lay, self.n = lay, cfg.n_rovers
        self.scale = np.array([cfg.height - 1, cfg.width - 1], dtype=np.float64)
        self.zone = cfg.zone_radius
        self.rng = np.random.default_rng(seed)

    def act(self, obs: np.ndarray) -> int:
        lay = self.lay
        i = int(np.argmax(obs[lay["turn"]]))
        pos = np.rint(obs[lay["rover_pos"]].reshape(-1, 2) * self.scale).astype(int)
        mine = np.rint(obs[lay["mine_pos"]].reshape(-1, 2) * self.scale).astype(int)[i]
        blender = np.rint(obs[lay["blender_pos"]] * self.scale).astype(int)
        carrying = obs[lay["carrying"]][i] > 0.5
        if self.rng.random() < 0.2:
            return int(self.rng.integers(0, 4))
        if not carrying and (pos[i] == mine).all():
            return 5
        target = blender if carrying else mine
        if carrying and np.abs(pos[i] - blender).max() <= self.zone:
            return 4
        d = target - pos[i]
        if abs(d[0]) >= abs(d[1]):
            return 1 if d[0] > 0 else 0
        return 3 if d[1] > 0 else 2


def fresh_run() -> str:
    """A run name no other test uses: its processes are found by it (`processes_with`)."""
    return f"t{uuid.uuid4().hex[:10]}"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def lunarfleet(*args: str, **kw) -> subprocess.Popen:
    kw.setdefault("stderr", subprocess.STDOUT)
    return subprocess.Popen([sys.executable, "-m", "lunarfleet.cli", *args], cwd=ROOT, stdout=subprocess.PIPE,
                            text=True, **kw)


def run_cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "lunarfleet.cli", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


def processes_with(marker: str) -> list[tuple[int, str]]:
    """(pid, cmdline) of every live process whose command line contains marker."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = next((ln for ln in (d / "status").read_text().splitlines() if ln.startswith("State:")), "")
        except OSError:
            continue
        if marker in cmd and "zombie" not in state:
            out.append((int(d.name), cmd))
    return out


def wait_for(cond, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def load_json(path: Path) -> dict:
    return json.loads(Path(path).read_text())
