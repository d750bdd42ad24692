"""`lunarfleet launch` as a new user meets it: help in groups, the common first; every bad input refused
in one line with one prefix; a failed run's error before its summary, which says only what was measured,
and its log folder kept and named; a successful run's folder removed."""
from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from tests.fleet_helpers import fresh_run

GROUPS = ["what to run", "the policy", "faults", "recording and viewing", "many hosts and security", "protocol tuning"]

# a policy of one's own that raises at decision 5 of the first episode (its sixth act)
RAISES = """
from policies.planners.bfs import GreedyBFSPolicy


class RaisesAtFive(GreedyBFSPolicy):
    def reset(self, cfg, world_map, seed):
        super().reset(cfg, world_map, seed)
        self.n = 0

    def act(self, obs):
        self.n += 1
        if self.n == 6:
            raise KeyError("boom")
        return super().act(obs)
"""


def launch(*args: str, cwd: Path, tmpdir: Path | None = None, timeout: float = 180) -> subprocess.CompletedProcess:
    """`lunarfleet launch ARGS`, stderr into stdout (their order is what a terminal shows), with a
    temporary folder of the test's own."""
    env = dict(os.environ, TMPDIR=str(tmpdir)) if tmpdir else None
    return subprocess.run([sys.executable, "-m", "lunarfleet.cli", "launch", *args], cwd=cwd, env=env, text=True,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, timeout=timeout)


def own_folders(tmpdir: Path) -> list[Path]:
    return sorted(tmpdir.glob("lunarfleet-*"))


def test_help_shows_the_groups_the_common_first():
    text = launch("--help", cwd=Path.cwd(), timeout=60).stdout
    heads = [text.index(f"\n{title}:\n") for title in GROUPS]
    assert heads == sorted(heads), heads
    section = {flag: max(k for k, at in enumerate(heads) if at < text.index(f"\n  {flag} "))
               for flag in ("--preset", "--episodes", "--seed", "--mode", "--policy", "--policy-timeout", "--delay",
                            "--loss", "--copies", "--kill-every", "--record", "--live", "--secure", "--topology",
                            "--start-timeout", "--rto-ms")}
    assert [GROUPS[section[f]] for f in ("--preset", "--episodes", "--seed", "--mode")] == ["what to run"] * 4
    assert GROUPS[section["--policy"]] == GROUPS[section["--policy-timeout"]] == "the policy"
    assert {GROUPS[section[f]] for f in ("--delay", "--loss", "--copies", "--kill-every")} == {"faults"}
    assert {GROUPS[section[f]] for f in ("--record", "--live")} == {"recording and viewing"}
    assert {GROUPS[section[f]] for f in ("--secure", "--topology")} == {"many hosts and security"}
    assert {GROUPS[section[f]] for f in ("--start-timeout", "--rto-ms")} == {"protocol tuning"}
    assert text.index("\n  --policy ") < text.index("\n  --rto-ms ")


@pytest.mark.parametrize("bad", [
    ["--bogus"],  # argparse would leave it to the top command, whose error names `lunarfleet` only
    ["--episodes", "0"],
    ["--delay", "5parsecs"],
    ["--rovers", "20", "--policy", "bfs"],
    ["--live-wait"],
    ["--run", "a*b", "--policy", "bfs"],
    ["--policy", "nonesuch"],
])
def test_a_bad_input_is_one_line_with_launchs_prefix(tmp_path, bad):
    r = launch(*bad, cwd=tmp_path, tmpdir=tmp_path, timeout=60)
    assert r.returncode == 2, r.stdout
    assert len(r.stdout.splitlines()) == 1 and r.stdout.startswith("lunarfleet launch: error: "), r.stdout
    assert not own_folders(tmp_path)  # refused before any run (and its folder) began


def test_a_failed_launch_says_its_error_first_keeps_its_logs_and_claims_nothing_unmeasured(tmp_path):
    (tmp_path / "mine.py").write_text(RAISES)
    (tmp_path / "tmp").mkdir()
    r = launch("--policy", "mine:RaisesAtFive", "--record", str(tmp_path / "r.mcap"), cwd=tmp_path,
               tmpdir=tmp_path / "tmp")
    assert r.returncode == 3, r.stdout
    lines = r.stdout.splitlines()
    errors = [k for k, ln in enumerate(lines) if ln.startswith("error:")]
    head = next(k for k, ln in enumerate(lines) if ln.startswith("2 rovers on paper, policy mine:RaisesAtFive"))
    assert len(errors) == 1 and errors[0] < head, r.stdout  # the error, then the summary
    error = lines[errors[0]]
    assert "decision 5" in error and "KeyError: 'boom'" in error, error
    kept = Path(re.search(r"; logs kept in (\S+)$", error)[1])
    assert own_folders(tmp_path / "tmp") == [kept] and (kept / "coordinator.log").is_file()
    summary = "\n".join(lines[head:])
    # no episode finished and the processes' counts never came: no decisions, rates, drops, re-sends, applied actions
    assert lines[head].endswith(": no episode finished") and "success" not in summary, summary
    assert [ln.split("  ")[1] for ln in lines[head + 1:]] == ["memory", "recording"], summary
    assert "not checked for missing ones" in summary and "every world message recorded once" not in summary
    assert "Traceback" not in r.stdout


def test_a_successful_launch_removes_its_log_folder(tmp_path):
    run = f"{fresh_run()}/team"  # a run name's '/' (key chunks) is no folder of its own
    r = launch("--policy", "bfs", "--run", run, "--record", str(tmp_path / "r.mcap"), cwd=tmp_path, tmpdir=tmp_path)
    assert r.returncode == 0, r.stdout
    made = Path(re.search(r"logs in ([^\s;]+)", r.stdout)[1])
    assert made.parent == tmp_path and not made.exists() and not own_folders(tmp_path), r.stdout
    assert "error" not in r.stdout and "every world message recorded once" in r.stdout
