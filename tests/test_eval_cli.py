"""`lunarfleet eval` as a newcomer meets it: the maps chosen as `launch` chooses them (`--episodes N
--seed S`), a slow policy stopped by a default limit that no shipped policy comes near, a failure
that names the policy by its `--policy` string and a map the user asked for, and no progress bar
drawn into a pipe."""
from __future__ import annotations

import json
import os
import pty
import subprocess
import sys
import termios
from pathlib import Path

import pytest

from experiments.evaluate import register
from policies.base import default_policy_timeout
from radio.run_flags import RUN_FLAGS
from worldsim.config import preset
from tests.fleet_helpers import ROOT

USER_POLICIES = """
import time
from policies.decoded import DecodedPolicy


class Sleepy(DecodedPolicy):
    def decide(self, view):
        time.sleep(2.0)
        return 4


class FailsAtThree(DecodedPolicy):
    def start(self, cfg, world_map, seed):
        self.n = 0

    def decide(self, view):
        self.n += 1
        if self.n == 4:
            raise RuntimeError("boom")
        return 4
"""


def cli(*args: str, cwd: Path, timeout: float = 120, **run) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "lunarfleet.cli", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout, **run)


def one_error_line(r: subprocess.CompletedProcess) -> str:
    assert r.returncode != 0 and "Traceback" not in r.stdout + r.stderr, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    return lines[0]


@pytest.fixture
def user_dir(tmp_path: Path) -> Path:
    (tmp_path / "mine.py").write_text(USER_POLICIES)
    return tmp_path


def test_episodes_and_seed_choose_the_maps_launch_plays(tmp_path: Path) -> None:
    for flags, seeds in ((["--episodes", "3", "--seed", "1500"], [1500, 1501, 1502]),
                         (["--episodes", "2"], [1000, 1001])):  # launch's first seed
        r = cli("eval", "--policy", "bfs", *flags, "--json", str(tmp_path / "e.json"), "--no-progress", cwd=tmp_path)
        assert r.returncode == 0, r.stderr
        assert [row["seed"] for row in json.loads((tmp_path / "e.json").read_text())["episodes"]] == seeds


@pytest.mark.parametrize("flags,names", [
    (["--seeds", "1000:1003", "--episodes", "5"], ["--seeds 1000:1003", "--episodes 5"]),
    (["--suite", "selection", "--seed", "7"], ["--suite selection", "--seed 7"]),
    (["--suite", "validation", "--seeds", "1000:1002"], ["--suite validation", "--seeds 1000:1002"]),
    (["--episodes", "0"], ["--episodes 0"]),
])
def test_conflicting_or_bad_map_choices_are_one_line(tmp_path: Path, flags: list[str], names: list[str]) -> None:
    line = one_error_line(cli("eval", "--policy", "bfs", *flags, cwd=tmp_path, timeout=60))
    assert all(n in line for n in names), line


def test_a_slow_decision_ends_eval_with_one_line_naming_the_policy_the_map_and_the_decision(user_dir: Path) -> None:
    """No limit given: the world's default stops this policy (2 s a decision), which would otherwise play
    its 3 maps for minutes, past the subprocess's timeout, which fails the test."""
    line = one_error_line(cli("eval", "--policy", "mine:Sleepy", "--seeds", "1000:1003", "--no-progress",
                              cwd=user_dir, timeout=60))
    assert "map seed 1000, decision 0: mine:Sleepy took" in line and "over the policy timeout of 1500 ms" in line, line


def test_a_slow_decision_ends_launch_with_one_line(user_dir: Path) -> None:
    r = cli("launch", "--policy", "mine:Sleepy", "--episodes", "3", cwd=user_dir)
    assert r.returncode != 0 and "Traceback" not in r.stdout + r.stderr, r.stderr
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("error")]
    assert len(errors) == 1 and "policy mine:Sleepy failed at episode 0, decision 0: mine:Sleepy took" in errors[0] \
        and "over the policy timeout of 1500 ms" in errors[0], r.stderr


def slowest_recorded_decision_s() -> float:
    """The slowest single decision in the committed results: a planner's worst round (planned in one
    decision) in every eval JSON, and the benchmarks' worst decision."""
    worst = 0.0
    for path in (ROOT / "docs" / "results").rglob("*.json"):
        doc = json.loads(path.read_text())
        if isinstance(doc, dict) and "summary" in doc:
            worst = max([worst] + [row.get("round_ms_max", 0.0) / 1e3 for row in doc["episodes"]])
    for path in (ROOT / "benchmarks" / "results").glob("policies*.json"):
        worst = max([worst] + [d["max_us"] / 1e6 for d in json.loads(path.read_text())["decision"].values()])
    return worst


def test_the_default_timeout_is_set_everywhere_and_far_above_the_slowest_shipped_decision() -> None:
    import argparse

    sub = argparse.ArgumentParser().add_subparsers()
    register(sub)
    eval_default = sub.choices["eval"].get_default("policy_timeout")
    launch_default = next(f for f in RUN_FLAGS if f.flag == "--policy-timeout").options["default"]
    assert eval_default is None and launch_default is None  # both: the world's, by its size
    worst = slowest_recorded_decision_s()
    assert worst > 1.0  # belief-pibt's worst round on large64 is in there
    assert default_policy_timeout(preset("large64")) >= 5 * worst
    small = [default_policy_timeout(preset(p)) for p in ("paper", "paper3", "large16")]
    assert max(small) < 2.0 <= 2 * min(small)  # a 2 s decision stops there; twice the worst on large16 (0.78 s)


def test_a_failure_names_an_unnamed_decoded_policy_by_its_spec_and_a_map_the_user_chose(user_dir: Path) -> None:
    line = one_error_line(cli("eval", "--policy", "mine:FailsAtThree", "--seeds", "1000:1003", "--no-progress",
                              cwd=user_dir))
    assert "map seed 1000, decision 3: mine:FailsAtThree raised RuntimeError: boom" in line, line


def test_the_progress_bar_is_drawn_on_a_terminal_only(tmp_path: Path) -> None:
    piped = cli("eval", "--policy", "bfs", "--seeds", "1000:1003", cwd=tmp_path)
    assert piped.returncode == 0 and "\r" not in piped.stderr and "eval bfs" not in piped.stderr, piped.stderr
    main, tty = pty.openpty()
    termios.tcsetwinsize(tty, (24, 100))  # a fresh pty is 0 columns wide: tqdm would draw an empty bar
    try:
        on_tty = subprocess.run([sys.executable, "-m", "lunarfleet.cli", "eval", "--policy", "bfs", "--seeds",
                                 "1000:1003"], cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=tty, timeout=120)
        os.close(tty)
        drawn = b""
        while chunk := _read(main):
            drawn += chunk
    finally:
        os.close(main)
    assert on_tty.returncode == 0 and b"eval bfs" in drawn and b"\r" in drawn, drawn


def _read(fd: int) -> bytes:
    """What is left on a pty whose other end is closed (Linux answers EIO at its end)."""
    try:
        return os.read(fd, 4096)
    except OSError:
        return b""
