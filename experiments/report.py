"""`lunarfleet report`: regenerate docs/results.md and its plots from committed results.

Inputs (all committed, each made by the command the report names):
  docs/results/eval_*.json   `lunarfleet eval --suite validation --json ...`
  docs/results/train_*.csv   the train_log.csv of `lunarfleet train` / `train-mappo` runs
  docs/results/notes.md      hand-written findings placed under the table
  docs/results/paper_experiment/   the paper's own experiment (Eq. 12, APF shaping, epsilon-greedy):
      train_<shaping>_s<seed>.csv (train_log.csv of `lunarfleet train --base paper-experiment`),
      eval_<shaping>_s<seed>.json (`lunarfleet eval` of its best selection checkpoint, with --agree-with),
      notes.md (hand-written findings)
  docs/results/end_to_end/   the end-to-end policy (`lunarfleet train --base end-to-end`, scripts/end_to_end.sh):
      train_s<seed>.csv, eval_<policy>_<suite>.json for the policy and the hand-written baselines on the
      validation maps, fresh maps (seeds 5000-5199) and paper3's validation maps, notes.md
  docs/results/fleet/        rainbow-fleet (scripts/fleet.sh): train_s<seed>.csv, eval_<policy>_<preset>_<suite>.json for
      it and the baselines on validation and fresh seeds (7000+) of every preset, eval_seed<seed>.json, notes.md
  docs/results/large/        the large presets (scripts/large_presets.sh): eval_<policy>_<preset>.json, notes.md
  benchmarks/results/large_fleet.json   the real 16- and 64-rover fleets (benchmarks/bench_large_fleet.py)
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from worldsim.config import preset
from worldsim.engine import World, replay, replay_steps
from worldsim.maps import generate
from worldsim.metrics import METRICS, PAPER_ROVERS, Metric, paper_rows, per_rover, shown_in

from experiments.evaluate import format_table
from experiments.paper import PAPER_RL, TABLE6
from policies.learned.selection import best_logged_row

RESULTS = Path("docs/results")
PAPER_EXP = "paper_experiment"
# run kinds: the paper's configuration, its no-shaping ablation, our potential shaping, and the paper's
# configuration with Rainbow's noisy nets instead of epsilon-greedy; each with the flags it adds
SHAPINGS = {"paper": "--shaping paper", "none": "--shaping none", "potential": "--shaping potential",
            "paper-noisy": "--shaping paper --exploration noisy --noisy-sigma0 0.5"}
HANDWRITTEN = ("apf-descent", "window-planner", "belief-greedy")
PAPER_ROWS = paper_rows()  # the Table 6 path rows the targets compare with


@dataclass(frozen=True)
class Style:
    """How one of the report's tables writes its metrics (those whose METRICS row shows them in `table`)."""

    table: str
    digits: int = 2  # of a mean
    with_std: bool = False  # a mean (std), not the mean alone
    counts: bool = False  # a share with the number of episodes it is of
    labels: dict[str, str] = field(default_factory=dict)  # headers other than the metrics' own labels
    rule: str = "---|"  # the divider under the header, per column

    def header(self, before: list[str], after: list[str]) -> list[str]:
        """The table's header and divider lines: its own columns around the metrics'."""
        cols = before + [self.labels.get(m.name, m.label) for m in shown_in(self.table)] + after
        return ["| " + " | ".join(cols) + " |", "|" + self.rule * len(cols)]

    def cells(self, summary: dict | None) -> str:
        """An eval summary (or the paper's) in the table's metric columns: "—" for what it lacks."""
        return " | ".join(self._cell(m, summary) for m in shown_in(self.table))

    def _cell(self, m: Metric, summary: dict | None) -> str:
        v = None if summary is None else summary.get(m.key)
        if v is None:
            return "—"
        if m.pooled == "share":
            return f"{100 * v:.1f}%" + (f" ({summary['episodes']})" if self.counts and "episodes" in summary else "")
        if not isinstance(v, (tuple, list)):
            return f"{v:.1f}"
        if v[0] != v[0]:  # no successful episode to take a mean over
            return "—"
        return f"{v[0]:.{self.digits}f} ({v[1]:.{self.digits}f})" if self.with_std else f"{v[0]:.{self.digits}f}"


PAPER_EXP_STYLE = Style("paper_experiment", labels={"success": "validation success"})
E2E_STYLE = Style("end_to_end")
FLEET_STYLE = Style("fleet", counts=True, labels={"success": "success (maps)"})
FLEET_SEEDS_STYLE = Style("fleet_seeds")
LARGE_STYLE = Style("large", digits=1, with_std=True, counts=True, rule=" --- |")
PAPER_RL_SUMMARY = TABLE6[PAPER_RL] | per_rover(TABLE6[PAPER_RL], PAPER_ROVERS)  # the paper's RL as a summary


def _load_evals(d: Path) -> list[dict]:
    order = ["rainbow", "rainbow-e2e", "rainbow3-e2e", "rainbow-seed2", "rainbow-seed3", "rainbow-pure", "rainbow-paper", "rainbow-paper-none",
             "rainbow-paper-shaping", "rainbow-no-shaping", "rainbow-paper-obs", "mappo", "astar", "belief-greedy",
             "window-planner", "apf-descent", "bfs"]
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


_LINK_TARGET = re.compile(r"(\]\()([^)#\s]+)")  # a markdown link's or image's path, before any #anchor


def notes_of(folder: Path, d: Path) -> list[str]:
    """`folder`'s hand-written notes.md and a blank line ([] if it has none), its relative links rebased
    from its own folder to the report's (docs/results.md sits beside `d`), so each link resolves from both."""
    path = folder / "notes.md"
    if not path.exists():
        return []

    def rebase(m: re.Match) -> str:
        target = m[2]
        if "://" in target or target.startswith(("/", "mailto:")):
            return m[0]
        return m[1] + os.path.relpath(folder / target, d.parent)
    return [_LINK_TARGET.sub(rebase, path.read_text()), ""]


def training_curves(d: Path, out: Path) -> str | None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    logs = {p.stem.removeprefix("train_"): _read_csv(p) for p in sorted(d.glob("train_*.csv"))}  # not paper_experiment/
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
    panels = [(m.name, f"{m.title} ({m.figure})") for m in METRICS if m.figure]
    rows = -(-len(panels) // 2)
    fig, axes = plt.subplots(rows, 2, figsize=(11, 3.75 * rows), squeeze=False)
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

    by = {e["policy"]: e for e in evals}
    if "rainbow" not in by or "astar" not in by:
        return None
    seed = by["rainbow"]["episodes"][0]["seed"]
    cfg = preset(by["rainbow"].get("preset", "paper"))
    trajs = [replay(cfg, seed, next(r for r in by[name]["episodes"] if r["seed"] == seed)["actions"]).trajectory
             for name in ("rainbow", "astar")]
    path = out / "paths_rl_vs_astar.png"
    render.save_png(generate(cfg, seed), trajs[0], path, title=f"validation map {seed}: RL (solid) vs MA-A* (dashed)",
                    compare=trajs[1], label="RL", compare_label="MA-A*")
    return path.name


def _runs(d: Path) -> dict[str, dict[int, dict]]:
    """shaping -> seed -> {"log": CSV columns, "eval": eval JSON or None} of the paper-experiment runs."""
    out: dict[str, dict[int, dict]] = {}
    for p in sorted((d / PAPER_EXP).glob("train_*_s*.csv")):
        shaping, seed = p.stem.removeprefix("train_").rsplit("_s", 1)
        ev = p.with_name(f"eval_{shaping}_s{seed}.json")
        out.setdefault(shaping, {})[int(seed)] = {"log": _read_csv(p),
                                                  "eval": json.loads(ev.read_text()) if ev.exists() else None}
    return out


def _best_row(log: dict[str, np.ndarray]) -> int:
    """The first evaluation with the run's highest selection success."""
    return int(np.argmax(log["eval_success"]))


def failure_anatomy(e: dict) -> dict[str, float]:
    """Where the failed episodes of an evaluation stood: replayed from their recorded actions.

    collected / arrived: share of rovers (over failed episodes) that took their material / reached
    the zone with it; looping: share of rovers that visited at most 2 distinct cells in the
    episode's last 100 decisions (oscillating or standing). For a Rainbow checkpoint also, in reward
    units on every 10th decision: the median gap between its best and second-best move's expected Q,
    and the median |Q| of its best move — how small the preferences it learned are."""
    cfg = preset(e.get("preset", "paper"))
    failed = [r for r in e["episodes"] if not r["success"]]
    if not failed:
        return {}
    moves_q = None  # a Rainbow checkpoint's moves' expected Q, best first, in reward units, every 10th decision
    if str(e.get("policy_arg", e["policy"])).endswith(".pt"):
        from policies.learned.rainbow_policy import RainbowPolicy
        net = RainbowPolicy(e.get("policy_arg", e["policy"]))
        scale = net.meta["rainbow_config"]["reward_scale"]
        moves_q = lambda w: (None if w.t % 10 else
                             np.sort(net.q_values(w.observe()[None].astype(np.float32))[0, :4])[::-1] / scale)
    gaps, values = [], []
    collected = arrived = looping = 0
    for r in failed:
        w = World.from_seed(cfg, r["seed"])
        for _, q, _ in replay_steps(w, r["actions"], moves_q):
            if q is not None:
                gaps.append(q[0] - q[1])
                values.append(abs(q[0]))
        tail = np.array(w.trajectory[-100:])  # (T, N, 2)
        collected += int(w.carrying.sum())
        arrived += int(w.arrived.sum())
        looping += sum(len({tuple(p) for p in tail[:, i]}) <= 2 for i in range(cfg.n_rovers))
    n = len(failed) * cfg.n_rovers
    out = {"failed": len(failed), "collected": collected / n, "arrived": arrived / n, "looping": looping / n}
    if gaps:
        out.update(q_gap=float(np.median(gaps)), q_abs=float(np.median(values)))
    return out


def paper_curves(runs: dict, out: Path, filename: str = "paper_experiment_curves.png") -> str | None:
    """Figs. 4-7 per kind of run (shaping mode): the seeds' mean, their range shaded."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not runs:
        return None
    panels = [("mean_reward", "training episode reward (Fig. 4)"), ("loss", "loss (Fig. 5)"),
              ("mean_length", "training episode length, decisions (Fig. 6)"),
              ("eval_success", "greedy success, 200 selection maps (Fig. 7)")]
    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5))
    for k, shaping in enumerate([s for s in SHAPINGS if s in runs] + [s for s in runs if s not in SHAPINGS]):
        logs = [r["log"] for r in runs[shaping].values()]
        n = min(len(g["decisions"]) for g in logs)
        x = logs[0]["decisions"][:n]
        for ax, (key, title) in zip(axes.flat, panels):
            ys = np.stack([g[key][:n] for g in logs])
            with warnings.catch_warnings():  # evaluations before the first finished episode have no reward yet
                warnings.simplefilter("ignore", RuntimeWarning)
                ax.plot(x, np.nanmean(ys, axis=0), color=f"C{k}", label=f"{shaping} ({len(logs)} seed{'s' * (len(logs) > 1)})")
                if len(logs) > 1:
                    ax.fill_between(x, np.nanmin(ys, axis=0), np.nanmax(ys, axis=0), color=f"C{k}", alpha=0.2)
            ax.set_title(title)
            ax.set_xlabel("decisions")
            ax.grid(alpha=0.3)
    axes.flat[0].set_yscale("symlog", linthresh=100)  # each shaping mode pays on its own scale
    axes.flat[0].set_title("training episode reward, own shaping, symlog (Fig. 4)")
    rl_success = TABLE6[PAPER_RL]["success"]
    axes.flat[3].axhline(rl_success, color="k", ls="--", lw=1, label=f"paper's RL, {100 * rl_success:.1f}%")
    axes.flat[3].legend(fontsize=8)
    fig.tight_layout()
    path = out / filename
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path.name


def paper_experiment(d: Path, evals: list[dict]) -> list[str]:
    """The section on the paper's own configuration: per run, the best selection checkpoint on the
    validation maps beside the memoryless baselines, and its agreement with the hand-written policies."""
    runs = _runs(d)
    if not runs:
        return []
    by = {e["policy"]: e for e in evals}
    head = PAPER_EXP_STYLE.header(["policy", "learned?", "selection success (at decisions)"],
                                  ["agreement: " + " / ".join(HANDWRITTEN)])
    # column "selection success": the run's highest, at the first evaluation that reached it
    lines = ["## The paper's experiment at its budget", "",
             "Eq. 12 observation, the paper's own APF shaping (K_t, D_t in `worldsim/apf.py`: `APF_PAPER`), "
             "epsilon-greedy exploration, Table 3 as the start (`RainbowConfig` `PAPER_EXPERIMENT`); no guide, "
             "no demonstration loss, no stall breaker, no route hints: learned end to end. Each run's best "
             "selection checkpoint (seeds 2000–2199) played the 200 validation maps; agreement is the share of "
             "its validation decisions on which each hand-written policy picks the same action in the same state. "
             "Mean return is over all 200 episodes in the evaluation world's reward (task rewards plus `paper` "
             "shaping), the same for every row.",
             ""] + head
    fmt = lambda e: PAPER_EXP_STYLE.cells(e and e["summary"])  # noqa: E731

    for shaping in (s for s in SHAPINGS if s in runs):
        for seed, r in sorted(runs[shaping].items()):
            log, e = r["log"], r["eval"]
            b = _best_row(log)
            agree = " / ".join(f"{100 * e['agreement'][h]['rate']:.1f}%" if e and h in e.get("agreement", {}) else "—"
                               for h in HANDWRITTEN)
            lines.append(f"| Rainbow, `{SHAPINGS[shaping]}`, seed {seed} | end to end | {100 * log['eval_success'][b]:.1f}% "
                         f"({int(log['decisions'][b]):,}) | " + fmt(e) + f" | {agree} |")
    for h in HANDWRITTEN:
        lines.append(f"| `{h}` | hand-written | — | " + fmt(by.get(h)) + " | — |")
    lines += [f"| paper's RL (Table 6) | — | — | {PAPER_EXP_STYLE.cells(PAPER_RL_SUMMARY)} | — |", "",
              "Where the failed validation episodes stood (replayed; share of rovers): took its material / reached "
              "the zone with it / looped on at most 2 cells over the last 100 decisions; and, for the network, how much "
              "it prefers its chosen move (median gap to the next-best move) against the size of its values.", ""]
    for shaping in (s for s in SHAPINGS if s in runs):
        for seed, r in sorted(runs[shaping].items()):
            fa = failure_anatomy(r["eval"]) if r["eval"] else {}
            if fa:
                q = (f"; best-vs-second move gap {fa['q_gap']:.2f} reward units against |Q| {fa['q_abs']:.0f}"
                     if "q_gap" in fa else "")
                lines.append(f"- {shaping}, seed {seed}: {fa['failed']} failed; collected {100 * fa['collected']:.0f}%, "
                             f"arrived {100 * fa['arrived']:.0f}%, looping {100 * fa['looping']:.0f}%{q}")
    lines += ["", "Commands:", ""]
    for shaping in (s for s in SHAPINGS if s in runs):
        for seed in sorted(runs[shaping]):
            lines.append(f"- `lunarfleet train --base paper-experiment {SHAPINGS[shaping]} --seed {seed} "
                         f"--out runs/paper-{shaping}-s{seed}`, then `lunarfleet eval --policy "
                         f"{d}/{PAPER_EXP}/checkpoints/{shaping}_s{seed}.pt --agree-with {','.join(HANDWRITTEN)} "
                         f"--json {d}/{PAPER_EXP}/eval_{shaping}_s{seed}.json`")
    lines += [""] + notes_of(d / PAPER_EXP, d)
    name = paper_curves(runs, d)
    if name:
        lines += [f"![The paper's experiment: training curves](results/{name})", ""]
    return lines


E2E = "end_to_end"
E2E_SUITES = {"validation": ("paper", "validation maps (seeds 1000–1199)"),
              "fresh": ("paper", "fresh maps (seeds 5000–5199, never used before)"),
              "paper3": ("paper3", "`paper3` validation maps (3 rovers)")}
E2E_BASELINES = ("window-planner", "belief-greedy")


def waiting_moves(e: dict) -> dict[str, float]:
    """How the successful episodes spent the decisions of rovers that had already arrived in the zone
    (replayed from the recorded actions): moves (they count in the path) and waits, per episode.
    Table 4 charges a wait 2 and a move 0.5, so a return-maximiser moves while it waits."""
    cfg = preset(e.get("preset", "paper"))
    ok = [r for r in e["episodes"] if r["success"]]
    moves = waits = 0
    in_zone = lambda w: w.arrived[w.turn]  # the rover whose turn it is has already arrived
    for r in ok:
        for a, arrived, _ in replay_steps(World.from_seed(cfg, r["seed"]), r["actions"], in_zone):
            if arrived:
                moves += a < 4
                waits += a == 4
    n = max(len(ok), 1)
    return {"moves": moves / n, "waits": waits / n, "path": float(np.mean([r["path_length"] for r in ok])) if ok else float("nan")}


def end_to_end(d: Path) -> list[str]:
    """The end-to-end policy beside the hand-written policies that see the same information, per suite,
    with its agreement rates, its targets checked and its training runs."""
    e2e = d / E2E
    evals = {p.stem.removeprefix("eval_"): json.loads(p.read_text()) for p in sorted(e2e.glob("eval_*.json"))}
    if not evals:
        return []
    runs = {int(p.stem.removeprefix("train_s")): _read_csv(p) for p in sorted(e2e.glob("train_s*.csv"))}
    runs3 = {int(p.stem.removeprefix("train3_s")): _read_csv(p) for p in sorted(e2e.glob("train3_s*.csv"))}
    lines = ["## Learned end to end: `rainbow-e2e`", "", E2E_ABOUT, "", E2E_TERMS, ""]
    lines += _e2e_tables(evals) + _e2e_targets(evals) + _e2e_waiting(evals) + _e2e_training(e2e, runs, runs3)
    lines += ["", "Commands: `scripts/end_to_end.sh` (training, export, every evaluation above).", ""]
    lines += notes_of(e2e, d)
    kinds = {"end-to-end, paper": {seed: {"log": log} for seed, log in runs.items()}}
    if runs3:
        kinds["end-to-end, paper3"] = {seed: {"log": log} for seed, log in runs3.items()}
    name = paper_curves(kinds, e2e, "end_to_end_curves.png") if runs else None
    if name:
        lines += [f"![End to end: training curves](results/{E2E}/{name})", ""]
    return lines


E2E_ABOUT = ("What decides is the network's greedy action alone: its input is the egocentric crop of the belief "
             "map the fleet has seen (terrain, unknown, off-map, this rover's visit counts, the other rovers, its "
             "target; `policies/features/ego.py`) plus the target offset, flags and the last action — memory, no planner "
             "output: no route hints, no distances on the belief, no stall breaker, no fallback. Training "
             "(`RainbowConfig` `END_TO_END`) used the `potential` shaping (geodesic distances: privileged, in the "
             "reward only), epsilon-greedy exploration, no guide and no demonstration loss. Its observation does "
             "not depend on the number of rovers, so the `paper` network also plays `paper3` zero-shot; "
             "`rainbow3-e2e` is the same recipe trained on `paper3`.")
E2E_TERMS = ("Task return is Table 4 alone, over all episodes: the `potential` shaping telescopes to "
             "−Φ(start) on a success, the same for every policy on a map, so this is the return the learner is "
             "ranked by. Agreement: share of its decisions on which the hand-written policy picks the same action "
             "in the same state (and episodes identical action for action).")


def _e2e_tables(evals: dict[str, dict]) -> list[str]:
    """One table per suite: the learned policies, the hand-written baselines, the paper's RL on `paper`."""
    head = E2E_STYLE.header(["suite", "policy"], ["agreement: " + " / ".join(E2E_BASELINES)])
    lines = []
    for suite, (preset_name, title) in E2E_SUITES.items():
        learned = ("rainbow3-e2e", "rainbow-e2e") if suite == "paper3" else ("rainbow-e2e",)
        rows = [(name, evals.get(f"{name}_{suite}")) for name in learned + E2E_BASELINES]
        if all(e is None for _, e in rows[:len(learned)]):
            continue
        lines += [f"**{title}**", ""] + head
        for name, e in rows:
            if e is None:
                continue
            ag = e.get("agreement", {})
            agree = " / ".join(f"{100 * ag[h]['rate']:.1f}% ({ag[h]['episodes_identical']}/{ag[h]['episodes']})"
                               if h in ag else "—" for h in E2E_BASELINES)
            lines.append(f"| {suite} | `{name}` | {E2E_STYLE.cells(e['summary'])} | {agree} |")
        if preset_name == "paper":
            lines.append(f"| {suite} | paper's RL (Table 6, validation) | {E2E_STYLE.cells(PAPER_RL_SUMMARY)} | — |")
        lines.append("")
    return lines


def _e2e_targets(evals: dict[str, dict]) -> list[str]:
    """The learned policy checked against the paper's RL and the hand-written policies that see what it sees:
    its training is worth something only where it beats both."""
    lines = ["Targets: on the validation maps, better than the paper's RL on every Table 6 path row; on every suite, "
             "success >= 99% and a task return at least that of the hand-written policies that see the same "
             "information:", ""]
    for suite in E2E_SUITES:
        e = evals.get(f"{'rainbow3-e2e' if suite == 'paper3' else 'rainbow-e2e'}_{suite}")
        if e is None:
            continue
        sm = e["summary"]
        checks = [("success >= 99%", sm["success"] >= 0.99)]
        if suite == "validation":
            checks += [(f"{k} < {TABLE6[PAPER_RL][k][0]}", sm[k][0] < TABLE6[PAPER_RL][k][0]) for k in PAPER_ROWS]
        for b in E2E_BASELINES:
            be = evals.get(f"{b}_{suite}")
            if be is not None:
                checks.append((f"task return >= {b}'s {be['summary']['mean_task_return']:.1f}",
                               sm["mean_task_return"] >= be["summary"]["mean_task_return"]))
        lines.append(f"- {suite} (`{e['policy']}`): " + "; ".join(f"{c} **{'met' if ok else 'missed'}**" for c, ok in checks))
    return lines


def _e2e_waiting(evals: dict[str, dict]) -> list[str]:
    """How the learned policy and the baselines spend the decisions of rovers already in the zone."""
    lines = ["", "Waiting in the zone (successful validation episodes, per episode): decisions of a rover that has "
             "already arrived with its material, spent moving (counted in the path) or waiting:", ""]
    for name in ("rainbow-e2e",) + E2E_BASELINES:
        e = evals.get(f"{name}_validation")
        if e is not None:
            wm = waiting_moves(e)
            lines.append(f"- `{name}`: {wm['moves']:.1f} moves, {wm['waits']:.1f} waits; path {wm['path']:.2f}, "
                         f"{wm['path'] - wm['moves']:.2f} without the waiting moves")
    return lines


def _e2e_training(e2e: Path, runs: dict[int, dict], runs3: dict[int, dict]) -> list[str]:
    """Each training run's best selection checkpoint and, where evaluated, that checkpoint on the validation maps."""
    lines = ["", "Training runs (selection suite, seeds 2000–2199; the best selection checkpoint is the one evaluated):",
             ""]
    for seed, log in [(s, l) for s, l in runs.items()] + [(f"{s} (paper3)", l) for s, l in runs3.items()]:
        b = _best_row(log)
        val = e2e / f"eval_seed{seed}.json"
        v = json.loads(val.read_text())["summary"] if val.exists() else None
        lines.append(f"- seed {seed}: best selection success {100 * log['eval_success'][b]:.1f}% at "
                     f"{int(log['decisions'][b]):,} decisions (path {log['eval_path_length'][b]:.1f}), "
                     f"{int(log['decisions'][-1]):,} decisions in {log['wall_s'][-1] / 60:.0f} min"
                     + (f"; that checkpoint on the validation maps: {100 * v['success']:.1f}%, path "
                        f"{v['path_length'][0]:.2f}, task return {v['mean_task_return']:.1f}" if v else ""))
    return lines


def agreement_table(evals: list[dict]) -> list[str]:
    """Every evaluated policy that carries agreement figures: is it its own policy or a copy?"""
    rows = [e for e in evals if e.get("agreement")]
    if not rows:
        return []
    lines = ["## Agreement with the hand-written policies", "",
             "Share of the policy's own validation decisions on which a hand-written policy, fed the same "
             "observations from the same start, picks the same action (`lunarfleet eval --agree-with ...`), and "
             "the episodes that are identical action for action. `belief-greedy` sees what the belief-observation "
             "policies see; `window-planner` and `apf-descent` see only Eq. 12 (no memory).", "",
             "| policy | " + " | ".join(HANDWRITTEN) + " | stall breaker: fired / changed the action |",
             "|---" * (len(HANDWRITTEN) + 2) + "|"]
    for e in rows:
        cells = []
        for h in HANDWRITTEN:
            a = e["agreement"].get(h)
            cells.append("—" if a is None else f"{100 * a['rate']:.2f}% ({a['episodes_identical']}/{a['episodes']})")
        sb = e["summary"].get("stall_breaker")
        sb_cell = "—" if not sb else (f"{sb['fires']} / {sb['changed_action']} of {sb['decisions']} decisions")
        lines.append(f"| `{e['policy']}` | " + " | ".join(cells) + f" | {sb_cell} |")
    return lines + [""]


LARGE = "large"
# the planner's success to reach on 100 / 50 validation maps: a fleet of many rovers must still finish
LARGE_TARGETS = {"large16": 0.99, "large64": 0.95}
SEES = {"pibt": "full map", "astar": "full map", "belief-pibt": "what the fleet has seen (Eq. 12)"}


def large_presets(d: Path, fleet: Path = Path("benchmarks/results/large_fleet.json")) -> list[str]:
    """The planners on large16 / large64 in process, the targets checked, a picture of one episode's
    paths, and the real fleets of 16 and 64 rover processes."""
    evals = [json.loads(p.read_text()) for p in sorted((d / LARGE).glob("eval_*.json"))]
    if not evals:
        return []
    lines = ["## Many rovers: `large16` (64×64, 16 rovers) and `large64` (128×128, 64 rovers)", "",
             "In process (`lunarfleet eval`, the scalar engine), validation seeds from 1000: 100 maps on large16, "
             "50 on large64. Decisions, path, small, near-large and spread: mean (std) over successful "
             "episodes; path/rover is the path length divided by N; spread is the decisions between the first "
             "and the last arrival in the zone; plan ms is one decision round's plan (all N rovers): the median over "
             "episodes of each episode's median and 99th percentile, and the worst round seen; memory is the eval process's peak RSS "
             "(interpreter and numba included).", "",
             *LARGE_STYLE.header(["preset", "policy", "sees"], ["plan ms p50 / p99 / max", "peak RSS MiB"])]
    for e in sorted(evals, key=lambda e: (e["preset"], e["policy"] != "pibt", e["policy"])):
        s = e["summary"]
        p99 = f"{s['round_ms_p99']:.1f}" if "round_ms_p99" in s else "—"
        plan = f"{s['round_ms_p50']:.2f} / {p99} / {s['round_ms_max']:.1f}" if "round_ms_p50" in s else "—"
        lines.append(f"| {e['preset']} | `{e['policy']}` | {SEES.get(e['policy'], '')} | {LARGE_STYLE.cells(s)} "
                     f"| {plan} | {s['peak_rss_mib']:.0f} |")
    lines += ["", "Targets (the planner `pibt`: a fleet of 16 or 64 rovers must still finish nearly every "
              "map):", ""]
    for preset_name, target in LARGE_TARGETS.items():
        got = [e for e in evals if e["preset"] == preset_name and e["policy"] == "pibt"]
        if got:
            ok = got[0]["summary"]["success"]
            lines.append(f"- {preset_name}: success {100 * ok:.1f}% of {got[0]['summary']['episodes']} maps, target "
                         f">= {100 * target:.0f}%: **{'met' if ok >= target else 'missed'}**")
    lines += ["", "Commands: `scripts/large_presets.sh` (each line is `lunarfleet eval --policy P --preset large16 "
              "--seeds 1000:1100` or `--preset large64 --seeds 1000:1050`, `--json docs/results/large/...`).", ""]
    pic = _large_paths(d, [e for e in evals if e["preset"] == "large64" and e["policy"] == "pibt"])
    if pic:
        lines += [f"![paths of the 64 rovers on a large64 map](results/{pic})", ""]
    if fleet.exists():
        bench = json.loads(fleet.read_text())
        runs = bench["runs"]
        lines += ["### The real fleet: one process per rover", "",
                  f"`python benchmarks/bench_large_fleet.py --out {fleet}` (the presets' default policy when it ran, "
                  f"{', '.join(sorted({'`' + r['policy'] + '`' for r in runs if 'policy' in r}))}, over Zenoh, "
                  f"on this {bench['cpus']}-core machine):", "",
                  "| preset | rovers | processes | episodes | success | wall s / episode | decisions/s | response p50 / p99 µs "
                  "| RSS MiB: world / coordinator / rover mean / max |", "|" + " --- |" * 9]
        for r in runs:
            if "error" in r:
                lines.append(f"| {r['preset']} | — | — | — | {r['error']} | | | | |")
                continue
            m = r["rss_mib"]
            lines.append(f"| {r['preset']} | {r['n_rovers']} | {r['processes']} | {r['episodes']} "
                         f"| {100 * r['success_rate']:.0f}% | {', '.join(f'{x:.0f}' for x in r['episode_wall_s'])} "
                         f"| {r['decisions_per_s']:.0f} | {r['response_us']['p50']:.0f} / {r['response_us']['p99']:.0f} "
                         f"| {m['world']:.0f} / {m['coordinator']:.0f} / {m['rover_mean']:.0f} / {m['rover_max']:.0f} |")
        lines.append("")
    lines += notes_of(d / LARGE, d)
    return lines


def _large_paths(d: Path, evals: list[dict]) -> str | None:
    """One large64 episode's paths, replayed from its recorded actions (no policy needed)."""
    if not evals:
        return None
    from worldsim.render import save_png
    row = evals[0]["episodes"][0]
    world = replay(preset("large64"), row["seed"], row["actions"])
    name = "large64_paths.png"
    save_png(world.map, world.trajectory, d / name,
             title=f"large64 seed {row['seed']}: pibt, {'success' if world.metrics.success else 'failure'} in "
                   f"{world.metrics.decisions} decisions")
    return name


FLEET = "fleet"
FLEET_PRESETS = {"paper": ("belief-greedy", "belief-pibt", "astar", "rainbow-e2e"), "paper3": ("belief-greedy", "rainbow3"),
                 "large16": ("pibt", "belief-pibt"), "large64": ("pibt", "belief-pibt")}
FLEET_SUITES = {"validation": "validation seeds (from 1000)", "fresh": "fresh seeds (from 7000, never used before)"}
FLEET_AGREE = ("belief-greedy", "belief-pibt")
FLEET_LEARNED = ("rainbow-fleet", "rainbow-fleet-round1", "rainbow-fleet-unshielded", "rainbow-fleet-ce")  # the policy and its ablations
FLEET_ABOUT = (
    "`rainbow-fleet` is one network, one set of weights, for every preset: Rainbow's dueling C51 network on the "
    "`fleet` layout of the egocentric belief crop (`policies/features/ego.py`: what the fleet has seen around the "
    "acting rover, its target, visit counts, the other rovers, size-free scalars; no planner output). **Learned:** "
    "every action on `paper` and `paper3` (the greedy action of the network alone, no shield, no stall breaker, no "
    "fallback) and, on `large16`/`large64`, the order of each rover's candidate moves. **Hand-written:** the teacher "
    "it learned from (`policies/planners/teacher.py`: full-map cost-to-go with the APF concerns as step costs, "
    "waiting in the zone; its map is only ever the label, never the input) and, from 4 rovers, the collision shield "
    "(`policies/planners/pibt.py` `OrderedPibt`: PIBT on the fleet's belief map taking the network's scores as each "
    "rover's order of cells; a cell another rover holds is scored by the network's values with the other rovers left "
    "out of its crop, so that PIBT can push; it decides who goes first, who is pushed and who waits, never a route; "
    "it also applies the fleet's blender synchronisation, as the coordinator does for every policy, and a stall "
    "breaker: a cell's score drops with the rounds the rover has stood on it). "
    "**Method:** two rounds of DAgger (`lunarfleet train-fleet`, `policies/learned/fleet.py`) in a mix of worlds on "
    "the batch engine — paper, paper3, 32×32 with 6 rovers, large16, large64 — the teacher labelling every state "
    "reached: round 1 with the teacher driving a share of the decisions (beta, annealed), round 2 from round 1's best "
    "with the student driving every decision and more worlds with many rovers; the student's expected action values "
    "regress the teacher's advantage of every action (so that, seeing part of the map, it picks the least expected "
    "cost, not the teacher's most frequent action). RL fine-tuning was not run (see the ablations).")


def _fleet_evals(d: Path) -> dict[str, dict]:
    """The fleet's evaluations; the planners' large-preset validation rows are those of docs/results/large."""
    evals = {p.stem.removeprefix("eval_"): json.loads(p.read_text()) for p in sorted((d / FLEET).glob("eval_*_*_*.json"))}
    for p in sorted((d / LARGE).glob("eval_*_large*.json")):
        evals.setdefault(p.stem.removeprefix("eval_") + "_validation", json.loads(p.read_text()))
    return evals


def _shield_share(e: dict) -> str:
    rows = e["episodes"]
    n = sum(r.get("shield_decisions", 0) for r in rows)
    return f"{100 * sum(r.get('shield_changed', 0) for r in rows) / n:.1f}%" if n else "—"


def _fleet_row(name: str, e: dict) -> str:
    ag = e.get("agreement", {})
    agree = " / ".join(f"{100 * ag[h]['rate']:.1f}% ({ag[h]['episodes_identical']}/{ag[h]['episodes']})" if h in ag
                       else "—" for h in FLEET_AGREE)
    return f"| `{name}` | {FLEET_STYLE.cells(e['summary'])} | {agree} | {_shield_share(e)} |"


def _path_per_rover(e: dict, on: dict) -> float:
    """e's mean path per rover over its successful episodes on the maps `on` solved."""
    seeds, n = {r["seed"] for r in on["episodes"] if r["success"]}, preset(e["preset"]).n_rovers
    paths = [r["path_length"] / n for r in e["episodes"] if r["success"] and r["seed"] in seeds]
    return float(np.mean(paths)) if paths else float("nan")


def _fleet_targets(evals: dict[str, dict]) -> list[str]:
    """Every target of the fleet policy, met or missed, with its number."""
    lines = ["Targets, on each suite:", ""]
    get = lambda name, p, suite: evals.get(f"{name}_{p}_{suite}")
    for suite in FLEET_SUITES:
        for p, need in (("paper", 0.995), ("paper3", 0.995), ("large16", 0.99), ("large64", 0.95)):
            e = get("rainbow-fleet", p, suite)
            if e is None:
                continue
            sm = e["summary"]
            checks = [(f"success {100 * sm['success']:.1f}% >= {100 * need:.1f}%", sm["success"] >= need)]
            ref = {"paper": None, "paper3": get("rainbow3", p, suite)}.get(p, get("pibt", p, suite))
            if p == "paper":
                checks += [(f"{k} {sm[k][0]:.2f} < {TABLE6[PAPER_RL][k][0]}", sm[k][0] < TABLE6[PAPER_RL][k][0])
                           for k in PAPER_ROWS]
            elif p == "paper3" and ref is not None:
                checks += [(f"{k} {sm[k][0]:.2f} < rainbow3's {ref['summary'][k][0]:.2f}",
                            sm[k][0] < ref["summary"][k][0]) for k in PAPER_ROWS]
            elif ref is not None:
                mine, theirs = _path_per_rover(e, e), _path_per_rover(ref, e)
                checks.append((f"path/rover {mine:.1f} within 10% of pibt's {theirs:.1f} on the maps it solved "
                               f"({100 * (mine / theirs - 1):+.1f}%)", mine <= 1.1 * theirs))
            ident = [e["agreement"][h]["episodes_identical"] / max(e["agreement"][h]["episodes"], 1)
                     for h in FLEET_AGREE if h in e.get("agreement", {})]
            if ident:
                checks.append((f"episodes identical to a hand-written policy {100 * max(ident):.1f}% < 50%", max(ident) < 0.5))
            lines.append(f"- {p}, {suite}: " + "; ".join(f"{c} **{'met' if ok else 'missed'}**" for c, ok in checks))
    return lines


def _fleet_bench_targets(bench: Path = Path("benchmarks/results")) -> list[str]:
    """The fleet's latency and training-speed targets, from the committed benchmark JSON."""
    lines = []
    lat = bench / "policies_fleet.json"
    if lat.exists():
        b = json.loads(lat.read_text())
        dec, rnd = b["decision"]["rainbow-fleet"]["p50_us"], b["fleet_large64_round"]
        lines.append(f"- latency, NumPy in process ({b['machine']['cpu']}; `benchmarks/bench_policies.py --fleet-only`): "
                     f"`paper` p50 {dec:.1f} us per decision <= 150 us **{'met' if dec <= 150 else 'missed'}**; `large64` "
                     f"one round of 64 decisions p50 {rnd['round_p50_ms']:.2f} ms (shield included; "
                     f"the network's batched pass {rnd['p50_ms']:.2f} ms of it) <= 5 ms "
                     f"**{'met' if rnd['round_p50_ms'] <= 5 else 'missed'}**")
    tr = bench / "training.json"
    if tr.exists():
        b = json.loads(tr.read_text())
        best = max(b["configs"].values(), key=lambda c: c["decisions_per_s"])
        lines.append(f"- training speed ({b['machine']['cpu']}, {', '.join(b['machine']['cpu_flags'])}; "
                     f"`benchmarks/bench_training.py`): best {best['decisions_per_s']:,.0f} decisions/s at "
                     f"{best['replayed_samples_per_decision']:.2f} replayed per decision, precision "
                     f"{best['precision_resolved']} (auto) >= 5,000 **{'met' if best['decisions_per_s'] >= 5000 else 'missed'}**")
    return lines


def _fleet_seeds(d: Path) -> list[str]:
    """Each seed's best selection checkpoint of each DAgger round on the `paper` validation maps, and their mean
    (std) per round: eval_seed<s>_round1.json / train_s<s>.csv, eval_seed<s>.json / train_s<s>_round2.csv."""
    rows = []
    for p in sorted((d / FLEET).glob("eval_seed*.json")):
        seed, _, rnd = p.stem.removeprefix("eval_seed").partition("_")
        csv_path = d / FLEET / (f"train_s{seed}.csv" if rnd == "round1" else f"train_s{seed}_round2.csv")
        if not csv_path.exists():
            continue
        sm, log = json.loads(p.read_text())["summary"], _read_csv(csv_path)
        best = best_logged_row(log)
        rows.append((1 if rnd == "round1" else 2, seed, int(log["decisions"][best]), log["wall_s"][-1], sm))
    if not rows:
        return []
    lines = ["Seeds and rounds (`paper` validation; each round's best selection checkpoint; round 2 of the first seed "
             "ships):", "", *FLEET_SEEDS_STYLE.header(["round", "seed", "best at (decisions of the round)",
                                                       "round's training wall s"], [])]
    for rnd in sorted({r[0] for r in rows}):
        mine = sorted((r for r in rows if r[0] == rnd), key=lambda r: r[1])
        for _, seed, at, wall, sm in mine:
            lines.append(f"| {rnd} | {seed} | {at:,} | {wall:.0f} | {FLEET_SEEDS_STYLE.cells(sm)} |")
        lines.append(f"| {rnd} | mean (std) | | | " + " | ".join(_over_seeds(m, [r[4] for r in mine])
                                                            for m in shown_in(FLEET_SEEDS_STYLE.table)) + " |")
    return lines + [""]


def _over_seeds(m: Metric, summaries: list[dict]) -> str:
    """A metric's mean (std) over the seeds' summaries: of the shares in %, of the means."""
    v = [100 * s[m.key] if m.pooled == "share" else s[m.key][0] for s in summaries]
    return f"{np.mean(v):.2f} ({np.std(v):.2f})" + ("%" if m.pooled == "share" else "")


def _fleet_pogema(path: Path = Path("benchmarks/results/pogema_fleet.json"),
                  ours: Path = Path("benchmarks/results/pogema.json")) -> list[str]:
    """rainbow-fleet on the POGEMA benchmark's instances beside our planners and the published solvers."""
    if not path.exists():
        return []
    fleet, planners = json.loads(path.read_text())["results"], json.loads(ours.read_text())["results"] if ours.exists() else {}
    lines = [f"On the POGEMA benchmark's random maps (`benchmarks/bench_pogema.py --runners policy:rainbow-fleet`, "
             f"zero-shot: trained on none of POGEMA's maps, played on its MAPF rules), CSR (SoC) per agent count:", "",
             "| agents | rainbow-fleet | our PIBT | our LaCAM | SCRIMP (published) | DCC (published) |", "|---" * 6 + "|"]
    cell = lambda r: f"{r['CSR']:.3f} ({r['SoC']:.0f})" if r else "—"
    for n, res in fleet.items():
        mine = planners.get(n, {}).get("ours", {})
        pub = res["published"]
        lines.append(f"| {n} | {cell(res['ours'].get('policy:rainbow-fleet'))} | {cell(mine.get('pibt'))} | "
                     f"{cell(mine.get('lacam'))} | {cell(pub.get('SCRIMP'))} | {cell(pub.get('DCC'))} |")
    top = fleet.get("64")
    if top:
        csr, scrimp = top["ours"]["policy:rainbow-fleet"]["CSR"], top["published"]["SCRIMP"]["CSR"]
        lines += ["", f"- POGEMA, 64 agents ({top['ours']['policy:rainbow-fleet']['instances']} instances): CSR {csr:.3f} "
                      f"> SCRIMP's {scrimp:.3f} **{'met' if csr > scrimp else 'missed'}**"]
    return lines + [""]


def _fleet_curves(d: Path) -> str | None:
    def label(stem: str) -> str:
        seed, _, rnd = stem.rsplit("_s", 1)[1].partition("_")
        return ("action labels only, " if stem.startswith("train_ce_") else "") + f"seed {seed}" + (", round 2" if rnd else "")
    runs = {label(p.stem): _read_csv(p) for p in sorted((d / FLEET).glob("train_*.csv"))}
    if not runs:
        return None
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for seed, log in runs.items():
        for w, style in (("paper", "-"), ("paper3", "--")):
            axes[0].plot(log["decisions"], 100 * log[f"{w}_success"], style, label=f"{w}, {seed}")
            axes[1].plot(log["decisions"], log[f"{w}_path"], style, label=f"{w}, {seed}")
    axes[0].set(xlabel="decisions", ylabel="selection success %", title="rainbow-fleet (DAgger)")
    axes[1].set(xlabel="decisions", ylabel="selection path length")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    name = "fleet_curves.png"
    fig.savefig(d / FLEET / name, dpi=110)
    plt.close(fig)
    return name


def fleet(d: Path) -> list[str]:
    """rainbow-fleet on every preset beside the baselines, its targets, waiting in the zone, its training."""
    evals = _fleet_evals(d)
    if not evals:
        return []
    lines = ["## One network for the whole fleet: `rainbow-fleet`", "", FLEET_ABOUT, "",
             "Path and path/rover are means over successful episodes; agreement is the share of its decisions on which "
             "the hand-written policy picks the same action in its state (episodes identical action for action); the "
             "shield share is the share of decisions whose action the shield changed.", ""]
    head = FLEET_STYLE.header(["policy"], ["agreement: " + " / ".join(FLEET_AGREE), "shield share"])
    for p, baselines in FLEET_PRESETS.items():
        for suite, title in FLEET_SUITES.items():
            rows = [(n, evals.get(f"{n}_{p}_{suite}")) for n in FLEET_LEARNED + baselines]
            rows = [(n, e) for n, e in rows if e is not None]
            if not rows:
                continue
            lines += [f"**`{p}`, {title}**", ""] + head + [_fleet_row(n, e) for n, e in rows]
            if p == "paper":
                lines.append(f"| paper's RL (Table 6, its validation) | {FLEET_STYLE.cells(PAPER_RL_SUMMARY)} | — | — |")
            lines.append("")
    lines += _fleet_targets(evals) + _fleet_bench_targets() + [""]
    lines += _fleet_seeds(d)
    lines += _fleet_pogema()
    lines += ["Waiting in the zone (successful `paper` validation episodes, per episode): decisions of a rover that "
              "has already arrived, spent moving (counted in the path) or waiting:", ""]
    for name in ("rainbow-fleet", "belief-greedy", "rainbow-e2e"):
        e = evals.get(f"{name}_paper_validation")
        if e is not None:
            wm = waiting_moves(e)
            lines.append(f"- `{name}`: {wm['moves']:.1f} moves, {wm['waits']:.1f} waits")
    lines += ["", "Commands: `scripts/fleet.sh` (training, export, every evaluation above).", ""]
    lines += notes_of(d / FLEET, d)
    name = _fleet_curves(d)
    if name:
        lines += [f"![rainbow-fleet: training curves](results/{FLEET}/{name})", ""]
    return lines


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
    parts += fleet(d)
    parts += end_to_end(d)
    parts += large_presets(d)
    parts += paper_experiment(d, evals)
    parts += agreement_table(evals)
    parts += notes_of(d, d)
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
                       description=__doc__)
    p.add_argument("--results", type=Path, default=RESULTS,
                   help="the committed results to read (eval JSONs, training CSVs, notes); plots are written here too "
                        "(default: %(default)s)")
    p.add_argument("--out", type=Path, default=Path("docs/results.md"), help="the report to write (default: %(default)s)")
    p.set_defaults(func=lambda a: (build(a.results, a.out), print(f"wrote {a.out}"), 0)[-1])
