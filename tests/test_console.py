"""The console as a user first meets it: --version, help that explains every option with its default,
summaries as aligned text, progress for many episodes, one duration syntax, replay --publish alone."""
import argparse
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from lunarfleet.cli import build_parser
from experiments.sweep import text_table
from tests.fleet_helpers import fresh_run, run_cli

ROOT = Path(__file__).resolve().parents[1]



def all_options():
    def walk(name, parser):
        for a in parser._actions:
            if isinstance(a, argparse._SubParsersAction):
                for n, sp in a.choices.items():
                    yield from walk(f"{name} {n}".strip(), sp)
            elif a.option_strings and a.dest not in ("help", "version"):
                yield name, parser, a
    yield from walk("", build_parser())


def test_version():
    r = subprocess.run([sys.executable, "-m", "lunarfleet.cli", "--version"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.startswith("lunarfleet 0.") and "eclipse-zenoh 1.10" in r.stdout, r.stdout


def test_every_option_says_what_it_means_and_its_default():
    seen = 0
    for name, parser, action in all_options():
        seen += 1
        assert (action.help or "").strip() and not action.help.startswith("("), f"{name} {action.option_strings}"
        shown = parser.formatter_class("x")._get_help_string(action)
        if action.default not in (None, False, [], argparse.SUPPRESS):
            assert "default" in shown, f"{name} {action.option_strings}: {shown}"
    assert seen > 150
    for command in ("launch", "train", "eval", "experiment", "netns"):
        text = subprocess.run([sys.executable, "-m", "lunarfleet.cli", *command.split(), "--help"], capture_output=True,
                              text=True, timeout=120).stdout
        assert "default: None" not in text and "(default: False)" not in text and "{'" not in text, command


def test_summary_is_aligned_text_and_many_episodes_report_progress(tmp_path):
    logs = tmp_path / "logs"
    r = run_cli("launch", "--run", fresh_run(), "--policy", "bfs", "--episodes", "2", "--seed", "1000",
                "--logs", str(logs), "--json", str(tmp_path / "s.json"))
    assert r.returncode == 0, r.stdout + r.stderr
    summary = r.stdout[r.stdout.index("\n2 rovers on paper") + 1:]
    assert "2 episodes, success 100%" in summary
    for bad in ("{", "}", "None", "'"):
        assert bad not in summary, summary
    rows = [re.match(r"^  (\S.*?)\s{2,}(\S.*)$", line) for line in summary.splitlines()[1:] if line.strip()]
    assert len(rows) >= 8 and all(rows) and len({m.start(2) for m in rows}) == 1  # label, then values in one column
    assert json.loads((logs / "summary.json.progress").read_text())["episodes_done"] == 2  # what the launcher's bar follows
    one = run_cli("launch", "--run", fresh_run(), "--policy", "bfs", "--episodes", "1", "--seed", "1000")
    assert one.returncode == 0 and "1 episode, success" in one.stdout


def test_experiment_table_has_its_headers():
    points = json.loads((ROOT / "docs/results/faults/sweep/points.json").read_text())["points"][:3]
    lines = text_table(points).splitlines()
    assert lines[0].split()[:5] == ["delay", "jitter", "loss", "burst", "copies"] and len(lines) == 4
    assert len({len(line) for line in lines}) == 1  # aligned columns


def test_netns_takes_durations_as_launch_does():
    from lunarfleet import netns
    parser = build_parser()
    args = parser.parse_args(["netns", "run", "--delay", "20ms", "--jitter", "1.5s", "--rto-min", "300us"])
    assert (args.delay, args.jitter, args.rto_min) == (20.0, 1500.0, 0.3)
    assert netns._parse_link("r0:delay=30ms,loss=0.2") == ("r0", {"delay_ms": 30.0, "loss": 0.2})
    r = run_cli("netns", "run", "--delay-ms", "20")
    assert r.returncode == 2 and "unrecognized arguments: --delay-ms" in r.stderr


def test_every_time_flag_takes_the_duration_syntax():
    """--rto-ms 0.2s, --grace-s 500ms, --timeout 2min: every flag that takes a time reads 20ms / 1.5s /
    300us as the impairment flags do, and a bare number in the unit its name ends with."""
    scale = {"us": 1e-6, "ms": 1e-3, "s": 1.0}
    checked = set()
    for name, _, action in all_options():
        flag = next((o for o in action.option_strings if o.startswith("--")), "")
        m = re.fullmatch(r"--(?:.+-)?(us|ms|s)|--(?:.+-)?timeout", flag)
        if m is None or action.type is None or flag.endswith("-steps"):
            continue
        unit = m[1] or "s"
        assert action.type("2") == 2.0, (name, flag)
        assert action.type("1.5s") == pytest.approx(1.5 / scale[unit]), (name, flag)
        assert action.type("300us") == pytest.approx(300e-6 / scale[unit]), (name, flag)
        with pytest.raises(argparse.ArgumentTypeError, match="not a duration"):
            action.type("20parsecs")
        checked.add(flag)
    assert {"--rto-ms", "--rto-min-ms", "--grace-s", "--hold-s", "--timeout", "--start-timeout", "--flush-ms",
            "--linger-s", "--wait-s", "--spin-us", "--rejoin-timeout", "--drain-ms"} <= checked, checked
    r = run_cli("launch", "--rto-ms", "1 fortnight")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--rto-ms" in r.stderr and "20ms" in r.stderr, r.stderr


def test_replay_publish_needs_no_router(tmp_path):
    rec = tmp_path / "r.mcap"
    assert run_cli("launch", "--run", fresh_run(), "--policy", "bfs", "--record", str(rec)).returncode == 0
    r = run_cli("replay", str(rec), "--publish", "--speed", "0", "--wait-s", "0.2", timeout=120)
    assert r.returncode == 0 and "serving as the router" in r.stderr and "re-published" in r.stdout, r.stderr


def test_the_command_list_imports_no_torch_and_training_commands_still_run():
    """`lunarfleet --help` lists every command, the training ones too, without importing torch (seconds);
    `lunarfleet train --help` then imports its module."""
    probe = ("import sys; from lunarfleet.cli import build_parser; h = build_parser().format_help(); "
             "print('torch' in sys.modules, 'train-mappo' in h and 'export-policy' in h)")
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    assert r.stdout.split() == ["False", "True"], r.stdout + r.stderr
    r = run_cli("train", "--help")
    assert r.returncode == 0 and "--total-decisions" in r.stdout, r.stderr


def test_a_negative_duration_gets_its_flags_message_not_argparses():
    r = run_cli("launch", "--delay", "-5ms")
    assert r.returncode == 2 and "negative" in r.stderr and "expected one argument" not in r.stderr, r.stderr


@pytest.mark.parametrize("rovers,fix", [("20", "--preset large16 (up to 25) / large64 (up to 81)"), ("1000", "--rovers 9 or fewer")])
def test_too_many_rovers_names_the_real_limit_and_a_fix(rovers, fix):
    r = run_cli("launch", "--rovers", rovers, "--policy", "bfs")
    assert r.returncode == 2 and "admits at most 9 rovers" in r.stderr and fix in r.stderr, r.stderr
    assert "n_small" not in r.stderr and "zone_radius" not in r.stderr and r.stderr.count("\n") == 1
