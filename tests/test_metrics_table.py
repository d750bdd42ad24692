"""worldsim.metrics.METRICS is the one place a metric is declared: EpisodeMetrics, both engines'
counting, the eval summary, Table 6, the report's tables and the sweep's columns are its projections,
so a row added to it reaches every one of them with no other edit."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from dataclasses import fields
from pathlib import Path

from experiments import report, sweep
from experiments.evaluate import format_table, table6_summary
from experiments.paper import TABLE6
from worldsim.batch import episode_metrics
from worldsim.engine import COUNTED_ON, Event
from worldsim.metrics import FIELDS, METRICS, TABLES, EpisodeMetrics, shown_in

ROOT = Path(__file__).resolve().parents[1]


def test_every_list_is_the_table_projected() -> None:
    assert [f.name for f in fields(EpisodeMetrics)] == [m.name for m in FIELDS]
    assert list(EpisodeMetrics().to_dict()) == [m.name for m in FIELDS] + [m.name for m in METRICS if m.derive]
    assert {e.name: list(names) for e, names in COUNTED_ON.items() if names} == \
        {e.name: [m.name for m in FIELDS if e.name in m.events] for e in Event if any(e.name in m.events for m in FIELDS)}
    assert {col: set(figures) for col, figures in TABLE6.items()} == \
        {col: {m.name for m in METRICS if col in m.paper} for col in TABLE6}
    assert report.PAPER_ROWS == ("path_length", "small_crossings", "near_large")
    swept = [m.sweep for m in METRICS if m.sweep]
    csv_at = sweep.CSV_FIELDS.index("episodes_planned") + 1
    assert sweep.CSV_FIELDS[csv_at: csv_at + len(swept)] == swept
    assert [title for title, _ in sweep.PANELS[: len(swept)]] == ["success (%)", "path length (mean)"]
    styles = [s for s in vars(report).values() if isinstance(s, report.Style)]
    assert sorted(s.table for s in styles) == sorted(t for t in TABLES if t != "table6")  # table6: format_table's
    for s in styles:
        head = s.header(["before"], ["after"])[0].split(" | ")
        assert head[1:-1] == [s.labels.get(m.name, m.label) for m in shown_in(s.table)], s.table


def test_the_summary_pools_every_row_and_the_table_shows_the_paper_beside_it() -> None:
    e = json.loads((ROOT / "docs/results/fleet/eval_astar_paper_validation.json").read_text())
    summary = table6_summary(e["episodes"], 2)
    assert {m.key for m in METRICS if m.pooled or m.per_rover} | {"episodes"} == set(summary)
    assert summary == {k: tuple(v) if isinstance(v, list) else v for k, v in e["summary"].items() if k in summary}
    assert set(summary) <= set(e["summary"])  # the committed eval JSON's keys, every one
    rows = [line.split(" | ")[0].strip("| ") for line in format_table([e]).splitlines()[2:]]
    assert rows == [m.key for m in shown_in("table6")]


NEW_ROW = '''    Metric("free_moves", "moves onto free cells", default=0, events=("MOVED",), pooled="mean_std", label="free",
           title="free moves", shown=TABLES, sweep="free_mean"),
'''
PROBE = r'''
import json
import numpy as np
from experiments import report, sweep
from experiments.evaluate import format_table, run_episode, table6_summary
from policies.registry import load_policy
from worldsim.batch import BatchWorld, MapPool, episode_metrics
from worldsim.config import preset

cfg = preset("paper")
row = run_episode(load_policy("bfs"), cfg, 1000)
batch = BatchWorld(MapPool.generate(cfg, [1000]), 1, schedule=[0])
for a in row["actions"]:
    _, _, _, info = batch.step(np.array([a]))
[m] = episode_metrics(info["metrics"])
summary = table6_summary([row], cfg.n_rovers)
e = {"policy": "bfs", "preset": "paper", "summary": summary, "episodes": [row]}
ep = {"metrics": {"success": True, "path_length": row["path_length"], "free_moves": row["free_moves"]}}
point = sweep.combine(sweep.Point(()), [{"episodes": [ep], "response_hist_us": {"accuracy": 0.005, "n": 0, "sum": 0},
                                         "decisions": 1,
                                         "decisions_per_s": 1.0, "protocol": {k: 0 for k in (
    "retransmits", "duplicates", "stale_dropped", "safe_stops", "applied", "double_applied", "stale_decisions",
    "late_shares")} | {"impaired": {}, "stale_age": {}}}])
print(json.dumps({"scalar": row["free_moves"], "small": row["small_crossings"], "path": row["path_length"],
                  "batch": m.free_moves, "summary": summary["free_moves"], "table6": format_table([e]),
                  "large": report.LARGE_STYLE.header([], []) + [report.LARGE_STYLE.cells(summary)],
                  "fleet_paper_rl": report.FLEET_STYLE.cells(report.PAPER_RL_SUMMARY),
                  "csv": sweep.CSV_FIELDS, "panels": [t for t, _ in sweep.PANELS], "point": point["free_mean"],
                  "text": sweep.text_table([point | {"delay": "0ms", "jitter": "0ms", "loss": 0.0, "burst": None}]
                                           ).splitlines()[0].split()}))
'''


def test_a_new_row_reaches_both_engines_the_summary_the_report_and_the_sweep(tmp_path: Path) -> None:
    """One row appended to a copy of the table, nothing else edited: both engines count it alike, the eval
    pools it, Table 6 shows it (the paper has no figure: a dash, not a KeyError), and so do the report and the sweep."""
    for pkg in ("worldsim", "experiments"):
        shutil.copytree(ROOT / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    table = tmp_path / "worldsim/metrics.py"
    text = table.read_text()
    anchor = "\n)\nFIELDS = "
    assert text.count(anchor) == 1
    table.write_text(text.replace(anchor, "\n" + NEW_ROW.rstrip("\n") + anchor))
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=300, cwd=tmp_path,
                         env=os.environ | {"PYTHONPATH": f"{tmp_path}{os.pathsep}{ROOT}"})
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout)
    assert got["scalar"] == got["batch"] == got["path"] - got["small"] > 0
    assert got["summary"] == [float(got["scalar"]), 0.0]
    free_row = next(line for line in got["table6"].splitlines() if line.startswith("| free_moves |"))
    assert free_row == f"| free_moves | {got['scalar']:.2f} (0.00) | — | — |"
    assert "free" in got["large"][0] and got["large"][2].endswith(f"| {got['scalar']:.1f} (0.0)")
    assert got["fleet_paper_rl"].endswith("| — | —")  # the paper's RL: no figure for it
    assert "free_mean" in got["csv"] and "free moves (mean)" in got["panels"]
    assert got["point"] == got["scalar"] and "free" in got["text"]


def test_the_batch_export_is_the_scalar_fields() -> None:
    from worldsim.batch import BatchWorld, MapPool
    from worldsim.config import preset

    batch = BatchWorld(MapPool.generate(preset("paper"), [1000]), 2)
    assert list(batch.metrics) == [m.name for m in FIELDS]
    assert episode_metrics(batch.metrics) == [EpisodeMetrics(), EpisodeMetrics()]
