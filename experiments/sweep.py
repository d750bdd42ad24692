"""The sweep behind `lunarfleet experiment`: what communication does to the fleet, point by point.

A grid of link faults (delay x jitter x loss x burst x outage: the axes of the run's fault table, handed
in by the console), redundancy (copies), chaos (kill-every: a process SIGKILLed about that often,
restarted) and the fleet's mode (who runs the policy); every point runs
the same maps, split into shards (first seed, episodes), each one fleet run; a point's row pools its
shards' summaries (success, path, decisions/s, response percentiles against the physical floor
of the mode's one-way hops x delay, stale decisions, what the protocol did); the rows become
points.csv, points.json, points.md and plots. Locally the shards run side by side; with Ray each is a task on a node.

Starting a fleet is the console's (experiments/ may not import it): `lunarfleet experiment`
hands the sweep its `Fleets`, how to run one shard here and on a node.
"""
from __future__ import annotations

import argparse
import csv
import itertools
import json
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from tqdm import tqdm

from worldsim.histogram import Histogram
from worldsim.metrics import METRICS, Metric

# one-way hops per decision, by fleet mode (launch --mode): centralized world->rover->coordinator->rover->world,
# decentralized world->rover j->rover k (its turn)->world
HOPS = {"centralized": 4, "decentralized": 3}


@dataclass(frozen=True)
class Axis:
    """A link fault the sweep varies, projected by the console from the run's fault table
    (radio.impairment.FAULTS; experiments/ imports no radio): the Point field and row column `name`,
    launch's `flag`, the experiment's default values and help, how one value is read (`parse`, as
    launch reads it), whether a point's value is several ','-separated ones, each its own flag
    (`repeat`), and whether the points are ';'-separated (`semicolons`: a value may hold commas)."""

    name: str
    flag: str
    default: str
    help: str
    parse: Callable[[str], Any] = str
    repeat: bool = False
    semicolons: bool = False

    def values(self, text: str) -> list[Any]:
        """The axis's points from the experiment's list ('none': the flag not given); ValueError naming the flag."""
        out: list[Any] = []
        for item in (t.strip() for t in text.split(";" if self.semicolons or ";" in text else ",")):
            try:
                out += [None if item == "none" else self.parse(item)] if item else []
            except (ValueError, argparse.ArgumentTypeError) as e:
                raise ValueError(f"{self.flag} {item!r}: {e}") from None
        return out


class Setting(NamedTuple):
    """One axis's value at a point (None: the flag not given), with what its flags need of the axis; the
    Point's, which travels to Ray's nodes, carries no parser."""

    name: str
    flag: str
    repeat: bool
    value: Any

    @property
    def given(self) -> list[Any]:
        """The values launch is given: none, one, or each of a repeatable flag's."""
        return [] if self.value is None else str(self.value).split(",") if self.repeat else [self.value]

    def flags(self) -> list[str]:
        return [x for v in self.given for x in (self.flag, _text(v))]


def _text(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


@dataclass(frozen=True)
class Point:
    faults: tuple[Setting, ...]  # every fault axis's value at this point, in the fault table's order
    copies: int = 1
    kill_every: str = ""  # "" or a duration: chaos, a process SIGKILLed about that often (and restarted)
    mode: str = "centralized"  # who runs the policy: the coordinator, or every rover on board
    delay_s: float = 0.0  # the delay as the links read it

    def given(self) -> dict[str, Any]:
        """The axes given at this point, by name, as launch's parser leaves them (a list for a repeatable flag)."""
        return {f.name: f.given if f.repeat else f.value for f in self.faults if f.value is not None}

    @property
    def label(self) -> str:
        faults = "".join(f" {f.name}={_text(f.value)}" for f in self.faults if f.value is not None)
        c = f" x{self.copies}" if self.copies > 1 else ""
        k = f" kill={self.kill_every}" if self.kill_every else ""
        return f"{self.mode}{faults}{c}{k}"

    def floor_ms(self) -> float:
        return HOPS[self.mode] * self.delay_s * 1e3

    def flags(self) -> list[str]:
        out = ["--mode", self.mode, "--copies", str(self.copies)] + [x for f in self.faults for x in f.flags()]
        return out + (["--kill-every", self.kill_every, "--restart-on-crash"] if self.kill_every else [])


@dataclass(frozen=True)
class Fleets:
    """How the sweep runs its shards, handed in by the console, which starts fleets."""

    run: Callable[[Point, int, int, Path], dict[str, Any]]  # (point, first seed, episodes, summary file) here
    on_node: Callable[[Point, int, int], dict[str, Any]]  # the same as a Ray task: picklable, importable on nodes


def grid(args: argparse.Namespace, axes: Sequence[Axis], link_delay_s: Callable[[Point], float]) -> list[Point]:
    """The sweep's points: every combination of the fault axes' values (`args`' attributes by axis name),
    copies, kill-every and modes; `link_delay_s` reads a point's settings as the launcher will (its
    ValueError names a bad one) and gives its delay, so nothing runs before every point is good."""
    split = lambda text: [t.strip() for t in text.split(";" if ";" in text else ",") if t.strip()]  # noqa: E731
    faults = [[Setting(a.name, a.flag, a.repeat, v) for v in a.values(getattr(args, a.name))] for a in axes]
    copies = [int(c) for c in split(args.copies)]
    if min(copies) < 1:
        raise ValueError("--copies values must be >= 1")
    kills = [k if k != "none" else "" for k in split(getattr(args, "kill_every", "none"))]
    modes = split(getattr(args, "mode", "centralized"))
    if set(modes) - set(HOPS):
        raise ValueError(f"--mode {args.mode!r}: choose among {', '.join(HOPS)}")
    # the modes innermost: each grid point's modes side by side in the tables
    points = [Point(tuple(f), c, k, m) for k, c, *f, m in itertools.product(kills, copies, *faults, modes)]
    return [replace(p, delay_s=link_delay_s(p)) for p in points]


def shards(k: int, parallel: int, seed: int, most: int) -> list[tuple[int, int]]:
    """(first seed, episodes) per fleet run: enough runs to keep `parallel` fleets busy, none
    longer than `most` episodes (so the progress bar moves; each run costs a fleet start)."""
    n = max(min(parallel, k), -(-k // most))
    sizes = [k // n + (1 if i < k % n else 0) for i in range(n)]
    starts = np.cumsum([0] + sizes[:-1])
    return [(seed + int(s), z) for s, z in zip(starts, sizes)]


def run_local(points: list[Point], plan: list[tuple[int, int]], fleets: Fleets, parallel: int,
              progress: bool) -> list[dict[str, Any]]:
    """Point after point, each point's shards `parallel` fleets side by side on this machine."""
    rows = []
    with tempfile.TemporaryDirectory(prefix="lunarfleet-experiment-") as tmp, \
            tqdm(total=len(points) * sum(n for _, n in plan), unit="episode", disable=not progress) as bar:
        for k, point in enumerate(points):
            bar.set_description(point.label)
            with ThreadPoolExecutor(parallel) as pool:
                futs = {pool.submit(fleets.run, point, s, n, Path(tmp) / f"p{k}s{i}.json"): n
                        for i, (s, n) in enumerate(plan)}
                parts = []
                for f in as_completed(futs):
                    parts.append(f.result())
                    bar.update(futs[f])
            rows.append(combine(point, parts))
            for err in rows[-1]["fleet_errors"]:
                tqdm.write(f"{point.label}: {err[-600:]}")
    return rows


def run_on_ray(address: str, points: list[Point], plan: list[tuple[int, int]], fleets: Fleets, cpus_per_fleet: float,
               retries: int, progress: bool) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Every (point, shard) as one Ray task, all submitted at once; the rows as a local run makes them."""
    from experiments.cluster import Outcome, Shard, connect, fit_cpus, run_shards

    t0 = time.perf_counter()
    ray = connect(address)
    try:
        connect_s = time.perf_counter() - t0
        cpus, note = fit_cpus(ray, cpus_per_fleet)
        if note:
            print(note, file=sys.stderr)
        jobs = [Shard((k, i), (point, s, n), n) for k, point in enumerate(points) for i, (s, n) in enumerate(plan)]

        def report_error(o: Outcome) -> None:
            err = o.error or (o.value or {}).get("error")
            if err:
                tqdm.write(f"{points[o.key[0]].label} shard {o.key[1]} on {o.node or '?'}: {err[-600:]}")

        outcomes, report = run_shards(ray, fleets.on_node, jobs, cpus, retries=retries, progress=progress,
                                      desc="experiment", unit="episode", on_done=report_error)
        report.connect_s = connect_s
        report.failed = sum(bool(o.error or "error" in o.value) for o in outcomes)  # fleets that failed count too
    finally:
        ray.shutdown()
    rows = []
    for k, point in enumerate(points):
        parts = []
        for o in outcomes[k * len(plan):(k + 1) * len(plan)]:
            seed, n = plan[o.key[1]]
            part = o.value if o.error is None else {"error": o.error, "seed": seed, "episodes": n}
            if "error" in part:
                part = {**part, "error": f"on {o.node or '?'}: {part['error']}"}
            parts.append(part)
        rows.append(combine(point, parts))
    return rows, report.to_dict()


def combine(point: Point, parts: list[dict[str, Any]]) -> dict[str, Any]:
    """One point's row from its fleets' summaries; its response times are their histograms added."""
    ok = [p for p in parts if "error" not in p]
    eps = [ep for p in ok for ep in p["episodes"]]
    hist = Histogram()
    for p in ok:
        hist.merge(Histogram.from_dict(p["response_hist_us"]))
    decisions = sum(p["decisions"] for p in ok)
    proto = [p["protocol"] for p in ok]
    total = lambda name: sum(sum(pr[name].values()) if isinstance(pr[name], dict) else pr[name] for pr in proto)  # noqa: E731
    r = hist.summary()
    floor = point.floor_ms()
    planned = sum(p["episodes"] for p in parts if "error" in p) + len(eps)
    return {
        "mode": point.mode, **{f.name: f.value for f in point.faults}, "copies": point.copies,
        "kill_every": point.kill_every or None,
        "kills": sum(p.get("chaos", {}).get("kills_total", 0) for p in ok),
        "episodes": len(eps), "episodes_planned": planned, "fleet_errors": [p["error"] for p in parts if "error" in p],
        **_pooled(eps, planned),
        "decisions": decisions,
        # fleets run side by side: each fleet's own rate, summed, is the point's throughput per fleet x fleets
        "decisions_per_s_per_fleet": float(np.median([p["decisions_per_s"] for p in ok])) if ok else 0.0,
        "response_ms": {k: (v / 1e3 if k != "n" else v) for k, v in r.items()},
        "floor_ms": floor, "overhead_p50_ms": (r["p50"] / 1e3 - floor) if r.get("n") else None,
        "retransmits": total("retransmits"), "duplicates": total("duplicates"), "stale_dropped": total("stale_dropped"),
        "safe_stops": total("safe_stops"), "applied": total("applied"),
        "double_applied": total("double_applied"), "impaired": _sum_dicts([pr["impaired"] for pr in proto]),
        # decentralized: decisions a rover took past --share-wait without every share, by age; shares after it
        "stale_decisions": total("stale_decisions"), "stale_age": _sum_dicts([pr["stale_age"] for pr in proto]),
        "late_shares": total("late_shares"),
        "response_hist_us": hist.to_dict(),
    }


def _box_ms(h: Histogram) -> dict[str, float]:
    """A box of the response histogram in ms: quartiles and median, whiskers p1-p99 (empty: NaN)."""
    qs = [q / 1e3 for q in h.quantiles([0.01, 0.25, 0.5, 0.75, 0.99])] if h.n else [np.nan] * 5
    return dict(zip(("whislo", "q1", "med", "q3", "whishi"), qs))


def _sum_dicts(ds: list[dict[str, int]]) -> dict[str, int]:
    out: dict[str, int] = {}
    for d in ds:
        for k, v in d.items():
            out[k] = out.get(k, 0) + v
    return dict(sorted(out.items()))


SWEPT = tuple(m for m in METRICS if m.sweep)  # the metrics a point's row pools, from worldsim.metrics.METRICS


def _pooled(eps: list[dict[str, Any]], planned: int) -> dict[str, Any]:
    """The swept metrics over a point's episodes: a share of the episodes planned (a failed fleet's
    count as failures), else a mean over those played (None if none was)."""
    return {m.sweep: (sum(ep["metrics"][m.name] for ep in eps) / planned if planned else 0.0) if m.pooled == "share"
            else float(np.mean([ep["metrics"][m.name] for ep in eps])) if eps else None for m in SWEPT}


def _text_columns(m: Metric, r: dict[str, Any] | None) -> list[str]:
    """A swept metric's headers (r None) or cells in the terminal's table: a share beside the episodes it is of."""
    if r is None:
        return [m.label, "episodes"] if m.pooled == "share" else [m.label]
    if m.pooled == "share":
        return [f"{100 * r[m.sweep]:.1f}%", f"{r['episodes']}/{r['episodes_planned']}"]
    return [f"{r[m.sweep] or 0:.2f}"]


def _md_cell(m: Metric, r: dict[str, Any]) -> str:
    """A swept metric's cell in points.md: a share with the episodes it is of."""
    if m.pooled == "share":
        return f"{100 * r[m.sweep]:.1f}% ({r['episodes']}/{r['episodes_planned']})"
    return f"{r[m.sweep]:.2f}"


def _panel(m: Metric) -> tuple[str, Callable[[dict[str, Any]], float]]:
    """A swept metric's plot panel: its title and its value per row (a share in %)."""
    if m.pooled == "share":
        return f"{m.title} (%)", lambda r: 100 * r[m.sweep]
    return f"{m.title} (mean)", lambda r: r[m.sweep]


CSV_FIELDS = ["mode", "delay", "jitter", "loss", "burst", "copies", "kill_every", "kills", "episodes", "episodes_planned", *(m.sweep for m in SWEPT),
              "decisions", "decisions_per_s_per_fleet", "p50_ms", "p90_ms", "p99_ms", "max_ms", "floor_ms",
              "overhead_p50_ms", "retransmits", "duplicates", "stale_dropped", "safe_stops", "applied",
              "double_applied", "stale_decisions", "late_shares"]


def _rounded(v: Any) -> Any:
    """A CSV cell: floats to 4 significant digits past the point (52.6667, not 52.666666666666664)."""
    return round(v, 4) if isinstance(v, float) else v


def write_outputs(rows: list[dict[str, Any]], meta: dict[str, Any], out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "points.csv", "w", newline="") as f:
        w = csv.DictWriter(f, CSV_FIELDS)
        w.writeheader()
        for r in rows:
            w.writerow({k: _rounded(r.get(k)) for k in CSV_FIELDS} | {f"{q}_ms": _rounded(r["response_ms"].get(q))
                                                                       for q in ("p50", "p90", "p99", "max")})
    # the response histograms too (--replot draws from this file alone)
    (out / "points.json").write_text(json.dumps({**meta, "points": rows}, indent=1))
    return [out / "points.csv", out / "points.json", table(rows, out)] + plot(rows, out)


def _delay_ms(r: dict[str, Any]) -> float:
    """A row's one-way delay per hop, from its floor (rows written before the mode axis were centralized)."""
    return r["floor_ms"] / HOPS[r.get("mode", "centralized")]


def plot(rows: list[dict[str, Any]], out: Path) -> list[Path]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = [_response_boxes(plt, rows, out / "response_per_point.png")]
    paths.append(_metric_lines(plt, rows, "delay", out / "metrics_vs_delay.png"))
    paths.append(_metric_lines(plt, rows, "loss", out / "metrics_vs_loss.png"))
    return paths


def _response_boxes(plt, rows: list[dict[str, Any]], path: Path) -> Path:
    """Every point's response distribution against its mode's floor, one panel per redundancy."""
    copies = sorted({r["copies"] for r in rows})
    groups = [[r for r in rows if r["copies"] == c] for c in copies]
    several_modes = len({r.get("mode", "centralized") for r in rows}) > 1
    width = max(6.0, 0.6 * max(len(g) for g in groups) + 1.5)
    fig, axes = plt.subplots(len(groups), 1, figsize=(width, 3.6 * len(groups)), squeeze=False, sharey=True)
    for ax, c, g in zip(axes[:, 0], copies, groups):
        labels = [(f"{r['mode'][:7]}.\n" if several_modes else "") + f"{r['delay']}/{r['jitter']}\nloss {r['loss']:g}"
                  + (f"\nburst {r['burst']}" if r["burst"] else "") for r in g]
        ax.bxp([_box_ms(Histogram.from_dict(r["response_hist_us"])) for r in g], showfliers=False)
        ax.scatter(range(1, len(g) + 1), [r["floor_ms"] for r in g], marker="_", s=300, color="red",
                   label="floor: the mode's hops x delay", zorder=3)
        ax.set_yscale("symlog", linthresh=1)
        ax.set_xticks(range(1, len(g) + 1), labels, fontsize=7)
        ax.set_ylabel("response (ms)")
        ax.set_title(f"{'1 copy' if c == 1 else f'{c} copies'} of each message: box quartiles, whiskers p1-p99",
                     fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    axes[0, 0].legend(loc="upper left", fontsize=8)
    fig.suptitle("Response time per point (delay/jitter per hop, loss per message)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


PANELS = (*(_panel(m) for m in SWEPT),
          ("decisions/s (per fleet)", lambda r: r["decisions_per_s_per_fleet"]),
          ("response p50 (ms)", lambda r: r["response_ms"].get("p50", np.nan)),
          ("response p99 (ms)", lambda r: r["response_ms"].get("p99", np.nan)),
          ("stale decisions per 100 decisions", lambda r: 100 * r.get("stale_decisions", 0) / max(r["decisions"], 1)),
          ("safe stops per episode", lambda r: r["safe_stops"] / max(r["episodes"], 1)))
LOG_PANELS = {"decisions/s (per fleet)", "response p50 (ms)", "response p99 (ms)"}


def _metric_lines(plt, rows: list[dict[str, Any]], axis: str, path: Path) -> Path:
    """Each metric against delay (one line per loss) or loss (one per delay), for every redundancy and
    mode: solid centralized, dashed decentralized, so the two modes read side by side."""
    x_of = _delay_ms if axis == "delay" else (lambda r: r["loss"])
    other = (lambda r: f"loss {r['loss']:g}") if axis == "delay" else (lambda r: f"delay {r['delay']}/{r['jitter']}")
    plain = [r for r in rows if not r["burst"]]
    series: dict[tuple, list[dict[str, Any]]] = {}
    for r in plain:
        series.setdefault((other(r), r["copies"], r.get("mode", "centralized")), []).append(r)
    rows_of_panels = -(-(len(PANELS) + 1) // 4)  # and a slot for the legend
    fig, axes = plt.subplots(rows_of_panels, 4, figsize=(20, 3.8 * rows_of_panels))
    colors = {name: f"C{k}" for k, name in enumerate(dict.fromkeys(other(r) for r in plain))}
    for (name, copies, mode), sel in series.items():
        sel.sort(key=x_of)
        style = dict(color=colors[name], ls="-" if mode == "centralized" else "--", marker="o" if copies == 1 else "s",
                     label=f"{mode}, {name}" + (f", {copies} copies" if copies > 1 else ""))
        for ax, (_, f) in zip(axes.flat, PANELS):
            ax.plot([x_of(r) for r in sel], [f(r) for r in sel], **style)
    for ax, (title, _) in zip(axes.flat, PANELS):
        ax.set_xlabel("one-way delay per hop (ms)" if axis == "delay" else "loss per message")
        ax.set_title(title)
        ax.grid(alpha=0.3)
        if title in LOG_PANELS:
            ax.set_yscale("log")
    axes.flat[0].set_ylim(0, 105)
    handles, labels = axes.flat[0].get_legend_handles_labels()
    axes.flat[-1].axis("off")
    axes.flat[-1].legend(handles, labels, loc="center", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def text_table(rows: list[dict[str, Any]]) -> str:
    """The sweep for the terminal: one aligned row per point under a header row."""
    head = ("delay", "jitter", "loss", "burst", "copies", "mode", "kill every", "kills",
            *(h for m in SWEPT for h in _text_columns(m, None)),
            "dec/s", "p50 ms", "floor ms", "p99 ms", "re-sent", "safe stops", "stale", "twice")
    body = [(str(r["delay"]), str(r["jitter"]), f"{r['loss']:g}", str(r["burst"] or "-"), str(r["copies"]),
             r.get("mode", "centralized"), str(r.get("kill_every") or "-"), str(r.get("kills", 0)),
             *(c for m in SWEPT for c in _text_columns(m, r)),
             f"{r['decisions_per_s_per_fleet']:.1f}", f"{r['response_ms'].get('p50', 0):.1f}", f"{r['floor_ms']:.0f}",
             f"{r['response_ms'].get('p99', 0):.1f}", str(r["retransmits"]), str(r["safe_stops"]),
             str(r.get("stale_decisions", 0)), str(r["double_applied"])) for r in rows]
    widths = [max(len(x) for x in col) for col in zip(head, *body)]
    return "\n".join("  ".join(x.rjust(w) for x, w in zip(row, widths)) for row in [head, *body])


def table(rows: list[dict[str, Any]], out: Path) -> Path:
    """points.md: the sweep as a Markdown table, for the docs."""
    lines = ["| delay | jitter | loss | burst | copies | mode | " + " | ".join(m.label for m in SWEPT)
             + " | decisions/s per fleet | response p50 (ms) "
             "| p99 | floor | p50 - floor | re-sent | safe stops | stale decisions | applied / decided |"]
    lines.append("|" + " --- |" * (lines[0].count("|") - 1))
    for r in rows:
        rm = r["response_ms"]
        lines.append(f"| {r['delay']} | {r['jitter']} | {r['loss']:g} | {r['burst'] or '-'} | {r['copies']} "
                     f"| {r.get('mode', 'centralized')} "
                     "| " + " | ".join(_md_cell(m, r) for m in SWEPT) + " "
                     f"| {r['decisions_per_s_per_fleet']:.1f} | {rm.get('p50', 0):.1f} "
                     f"| {rm.get('p99', 0):.1f} | {r['floor_ms']:.0f} | {r['overhead_p50_ms']:.1f} | {r['retransmits']} "
                     f"| {r['safe_stops']} | {r.get('stale_decisions', 0)} | {r['applied']} / {r['decisions']} |")
    (out / "points.md").write_text("\n".join(lines) + "\n")
    return out / "points.md"


def replot(out: Path) -> list[Path]:
    """Draw the plots and the table again from a sweep's points.json (e.g. after changing the plot code)."""
    rows = json.loads((out / "points.json").read_text())["points"]
    return [table(rows, out)] + plot(rows, out)
