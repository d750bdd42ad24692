"""`lunarfleet report`: regenerate docs/results.md and its plots from committed results.

Inputs (all committed, each made by the command the report names):
  docs/results/eval_*.json   `lunarfleet eval --suite validation --json ...`
  docs/results/train_*.csv   the train_log.csv of `lunarfleet train` / `train-mappo` runs
  docs/results/notes.md      hand-written findings placed under the table
"""
from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np

from .evaluate import PAPER_TABLE6, format_table

RESULTS = Path("docs/results")


def _load_evals(d: Path) -> list[dict]:
    order = ["rainbow", "rainbow-seed2", "rainbow-seed3", "rainbow-pure", "rainbow-paper-shaping", "rainbow-no-shaping", "rainbow-paper-obs", "mappo", "astar",
             "belief-greedy", "bfs"]
    evals = {p.stem.removeprefix("eval_"): json.loads(p.read_text()) for p in sorted(d.glob("eval_*.json"))}
    keys = [k for k in order if k in evals] + sorted(k for k in evals if k not in order)
    out = []
    for k in keys:
        e = evals[k]
        e["policy_arg"], e["policy"] = e["policy"], k  # the --policy it ran with; the name it is shown by
        out.append(e)
    return out


def _read_csv(p: Path) -> dict[str, np.ndarray]:
    with open(p) as f:
        rows = list(csv.DictReader(f))
    return {k: np.array([float(r[k]) if r[k] not in ("", "nan") else np.nan for r in rows]) for k in rows[0]} if rows else {}


def training_curves(d: Path, out: Path) -> str | None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    logs = {p.stem.removeprefix("train_"): _read_csv(p) for p in sorted(d.glob("train_*.csv"))}
    logs = {k: v for k, v in logs.items() if v and k != "rainbow3"}  # one preset (paper) per figure
    if not logs:
        return None
    panels = [("mean_reward", "training episode reward (Fig. 4)"), ("loss", "loss (Fig. 5)"),
              ("mean_length", "training episode length, decisions (Fig. 6)"),
              ("eval_success", "greedy success, selection maps (Fig. 7)")]
    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5))
    colors = {name: f"C{k}" for k, name in enumerate(logs)}  # one colour per run in every panel
    for ax, (key, title) in zip(axes.flat, panels):
        for name, log in logs.items():
            if key in log:
                ax.plot(log["decisions"], log[key], label=name, marker=".", color=colors[name])
        ax.set_title(title)
        ax.set_xlabel("decisions")
        ax.grid(alpha=0.3)
    fig.legend(*axes.flat[0].get_legend_handles_labels(), loc="upper center", ncol=len(logs), fontsize=8)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    path = out / "training_curves.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path.name


def histograms(evals: list[dict], out: Path) -> str | None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pick = [e for e in evals if e["policy"] in ("rainbow", "astar", "mappo")]
    if len(pick) < 2:
        pick = evals[:2]
    if not pick:
        return None
    panels = [("path_length", "path length (Fig. 16)"), ("small_crossings", "small-obstacle crossings (Fig. 18)"),
              ("near_large", "near large obstacles (Fig. 19)"), ("calculating_ms", "calculating duration, ms (Fig. 20)")]
    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5))
    for ax, (key, title) in zip(axes.flat, panels):
        data = [[r[key] for r in e["episodes"] if r["success"]] for e in pick]
        lo, hi = min(min(x) for x in data if x), max(max(x) for x in data if x)
        bins = np.linspace(lo, hi, 25) if hi > lo else 10
        for e, x in zip(pick, data):
            ax.hist(x, bins=bins, alpha=0.55, label=f"{e['policy']} (mean {np.mean(x):.2f})")
        ax.set_title(title)
        ax.legend(fontsize=8)
        if key == "calculating_ms":
            ax.set_xscale("symlog")
    fig.tight_layout()
    path = out / "histograms.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path.name


def path_comparison(evals: list[dict], out: Path) -> str | None:
    """Fig. 17: the shipped RL's paths (solid) and A*'s (dashed) on one validation map, replayed."""
    from worldsim import render
    from worldsim.config import preset
    from worldsim.engine import World
    from worldsim.maps import generate

    by = {e["policy"]: e for e in evals}
    if "rainbow" not in by or "astar" not in by:
        return None
    seed = by["rainbow"]["episodes"][0]["seed"]
    cfg = preset(by["rainbow"].get("preset", "paper"))
    trajs = []
    for name in ("rainbow", "astar"):
        row = next(r for r in by[name]["episodes"] if r["seed"] == seed)
        w = World(cfg, generate(cfg, seed))
        for a in row["actions"]:
            w.step(a)
        trajs.append(w.trajectory)
    path = out / "paths_rl_vs_astar.png"
    render.save_png(generate(cfg, seed), trajs[0], path, title=f"validation map {seed}: RL (solid) vs MA-A* (dashed)",
                    compare=trajs[1], label="RL", compare_label="MA-A*")
    return path.name


def build(d: Path = RESULTS, md: Path = Path("docs/results.md")) -> str:
    evals = _load_evals(d)
    parts = ["# Results", "",
             "Generated by `lunarfleet report` from the committed files in `docs/results/`; every figure below "
             "comes from a command named here. All policies play the same 200 validation maps (preset `paper`, "
             "seeds 1000–1199); path rows are mean (std) over successful episodes, as the paper's Table 6.", ""]
    for preset_name in sorted({e["preset"] for e in evals}, key=lambda p: p != "paper"):
        group = [e for e in evals if e["preset"] == preset_name]
        title = "Table 6, reproduced" if preset_name == "paper" else f"Preset `{preset_name}` (paper §4.5)"
        parts += [f"## {title}", "", format_table(group, with_paper=preset_name == "paper"), "", "Commands:", ""]
        for e in group:
            parts.append(f"- `{e['policy']}`: `lunarfleet eval --policy {e['policy_arg']} --preset {preset_name} "
                         f"--suite validation --json {d}/eval_{e['policy']}.json`")
        parts.append("")
    notes = d / "notes.md"
    if notes.exists():
        parts += [notes.read_text(), ""]
    for title, fn in (("Training curves", lambda: training_curves(d, d)), ("Distributions", lambda: histograms(evals, d)),
                      ("Paths", lambda: path_comparison(evals, d))):
        name = fn()
        if name:
            parts += [f"## {title}", "", f"![{title}](results/{name})", ""]
    text = "\n".join(parts)
    md.write_text(text)
    return text


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("report", help="regenerate docs/results.md and its plots from the committed results",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--results", type=Path, default=RESULTS)
    p.add_argument("--out", type=Path, default=Path("docs/results.md"))
    p.set_defaults(func=lambda a: (build(a.results, a.out), print(f"wrote {a.out}"), 0)[-1])
