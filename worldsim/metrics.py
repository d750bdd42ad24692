"""Every metric, declared once (SPEC §5, paper Table 6 and Figs. 16–20): the table `METRICS`.

A row says what a metric is (a field the world counts, a value derived from the fields, a duration
the evaluator times), how an evaluation and a sweep pool it over episodes, the paper's figures for
it and the tables that show it. EpisodeMetrics, both engines' counting, the eval summary, Table 6,
the report's tables and the sweep's columns are read from it, so a new metric is one new row.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field, make_dataclass
from typing import Any

import numpy as np

PAPER_RL, PAPER_ASTAR = "RL (paper)", "MA-A* (paper)"  # Table 6's columns (200 validation maps, 2 rovers)
PAPER_ROVERS = 2
TABLES = ("table6", "paper_experiment", "end_to_end", "fleet", "fleet_seeds", "large")  # the report's (experiments/report.py)


@dataclass(frozen=True)
class Metric:
    """One metric: what it is, how it is pooled, where it is shown."""

    name: str  # its key in an episode's metrics and in an eval row
    doc: str
    default: bool | int | float | None = None  # an EpisodeMetrics field's start value; None: not a field
    events: tuple[str, ...] = ()  # the engine Events (worldsim.engine.Event names) a decision counts it on
    derive: Callable[[dict[str, Any]], Any] | None = None  # per episode, from the fields
    pooled: str = ""  # over an eval: "share" of all episodes, "mean" over all, "mean_std" over the successful ones
    per_rover: str = ""  # pooled as that metric's mean (std) divided by the rovers
    summary_key: str = ""  # its key in an eval summary, if not its name
    paper: dict[str, Any] = field(default_factory=dict)  # Table 6's figure per column (None: the paper gives none)
    figure: str = ""  # the paper's histogram of it, which the report redraws
    title: str = ""  # what a plot calls it
    label: str = ""  # its column header in the report's tables
    shown: tuple[str, ...] = ()  # the report's tables (TABLES) that show it, in this table's order
    sweep: str = ""  # its column in the sweep's rows (experiments/sweep.py): a share of the planned episodes or a mean

    @property
    def key(self) -> str:
        """Its key in an eval summary."""
        return self.summary_key or self.name


_PATH_TABLES = (  # the tables that show Table 6's path rows
    "table6", "paper_experiment", "end_to_end", "fleet", "fleet_seeds")


def _spread(m: dict[str, Any]) -> int:
    """Decisions between the first and the last rover reaching the zone; -1 unless all arrived."""
    return m["last_arrival"] - m["first_arrival"] if m["last_arrival"] >= 0 else -1


METRICS: tuple[Metric, ...] = (
    Metric("success", "the episode ended in a mix (or, task reach, every rover on its mine)", default=False,
           pooled="share", paper={PAPER_RL: 0.915, PAPER_ASTAR: None}, title="success", label="success",
           shown=TABLES, sweep="success_rate"),
    Metric("decisions", "decisions made", default=0, pooled="mean_std", label="decisions", shown=("large",)),
    Metric("path_length", "moves made by all rovers, summed", default=0, events=("MOVED", "MOVED_SMALL"),
           pooled="mean_std", paper={PAPER_RL: (50.68, 15.46), PAPER_ASTAR: (55.26, 14.05)}, figure="Fig. 16",
           title="path length", label="path", shown=_PATH_TABLES, sweep="path_mean"),
    Metric("path_per_rover", "path length over the rovers", per_rover="path_length", label="path/rover",
           shown=("fleet", "large")),
    Metric("small_crossings", "moves onto small obstacles", default=0, events=("MOVED_SMALL",), pooled="mean_std",
           paper={PAPER_RL: (4.96, 2.71), PAPER_ASTAR: (8.64, 3.59)}, figure="Fig. 18",
           title="small-obstacle crossings", label="small", shown=_PATH_TABLES + ("large",)),
    Metric("near_large", "acting rover's position after a decision has a large obstacle in its 8-neighbourhood",
           default=0, pooled="mean_std", paper={PAPER_RL: (19.47, 10.54), PAPER_ASTAR: (24.44, 16.47)},
           figure="Fig. 19", title="near large obstacles", label="near-large", shown=_PATH_TABLES + ("large",)),
    Metric("arrival_spread", _spread.__doc__, derive=_spread, pooled="mean_std", label="spread", shown=("large",)),
    Metric("crashes", "moves into another rover", default=0, events=("CRASH",), pooled="mean_std", label="crashes",
           shown=("large",)),
    Metric("blocked", "moves into a large obstacle or off the map", default=0, events=("BLOCKED",), pooled="mean_std"),
    Metric("waits", "wait actions", default=0, events=("WAITED",), pooled="mean_std"),
    Metric("invalid", "collect or mix when not valid", default=0, events=("INVALID",)),
    Metric("first_arrival", "decision index at which the first carrying rover reached the zone", default=-1),
    Metric("last_arrival", "... and the last one", default=-1),
    Metric("calculating_ms", "wall time of all the policy's work in the episode, its planning included",
           pooled="mean_std", paper={PAPER_RL: (14.08, 4.36), PAPER_ASTAR: (6640.72, 812.75)}, figure="Fig. 20",
           title="calculating duration, ms", shown=("table6",)),
    Metric("responding_ms", "wall time until the policy's first action exists (Fig. 20)", pooled="mean_std",
           paper={PAPER_RL: (0.25, 0.006), PAPER_ASTAR: (3435.64, 657.75)}, shown=("table6",)),
    Metric("total_reward", "task reward + shaping", default=0.0, pooled="mean", summary_key="mean_return",
           label="mean return", shown=("table6", "paper_experiment")),
    # Table 4 alone: potential-based shaping telescopes to -Phi(start) on a success, the same for every
    # policy on a map, so this is the return a potential-shaped learner is ranked by
    Metric("task_reward", "Table 4 rewards only", default=0.0, pooled="mean", summary_key="mean_task_return",
           label="task return", shown=("end_to_end", "fleet")),
)
FIELDS = tuple(m for m in METRICS if m.default is not None)  # what the world counts: EpisodeMetrics
DERIVED = tuple(m for m in METRICS if m.derive is not None)  # what EpisodeMetrics.to_dict adds to its fields
BY_NAME = {m.name: m for m in METRICS}


def shown_in(table: str) -> tuple[Metric, ...]:
    """The metrics a report table shows, in order."""
    return tuple(m for m in METRICS if table in m.shown)


def paper_rows() -> tuple[str, ...]:
    """Table 6's path rows: what the world counts per episode and the paper gives a mean (std) for."""
    return tuple(m.name for m in FIELDS if m.pooled == "mean_std" and m.paper)


def counted_on(event: str) -> tuple[str, ...]:
    """The fields a decision of this event adds one to."""
    return tuple(m.name for m in FIELDS if event in m.events)


def pool_over(rows: list[dict[str, Any]], n_rovers: int) -> dict[str, Any]:
    """Every pooled metric of `rows` (one dict per episode) under its summary key, in table order."""
    ok = [r for r in rows if r["success"]]
    out: dict[str, Any] = {}
    for m in METRICS:
        if m.pooled == "share":
            out[m.key] = sum(bool(r[m.name]) for r in rows) / len(rows) if rows else 0.0
        elif m.pooled == "mean":
            out[m.key] = float(np.mean([r[m.name] for r in rows])) if rows else float("nan")
        elif m.pooled == "mean_std":
            out[m.key] = _mean_std([r[m.name] for r in ok])
    return out | per_rover(out, n_rovers)


def per_rover(summary: dict[str, Any], n_rovers: int) -> dict[str, tuple[float, float]]:
    """The per-rover rows of a summary (an evaluation's, or Table 6's with its 2 rovers) that has their sources."""
    return {m.key: tuple(v / n_rovers for v in summary[BY_NAME[m.per_rover].key])
            for m in METRICS if m.per_rover and BY_NAME[m.per_rover].key in summary}


def _mean_std(vals: list[float]) -> tuple[float, float]:
    return (float(np.mean(vals)), float(np.std(vals))) if vals else (float("nan"), float("nan"))


class _Derived:
    """What EpisodeMetrics adds to its fields: the `derive` rows of METRICS, as properties and in `to_dict`."""

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        return d | {m.name: m.derive(d) for m in DERIVED}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "EpisodeMetrics":
        return cls(**{k: v for k, v in d.items() if k in cls.__dataclass_fields__})

    def key(self) -> tuple:
        """Every integer field plus success: what two engines must agree on exactly."""
        return tuple(getattr(self, m.name) for m in FIELDS if not isinstance(m.default, float))


EpisodeMetrics = make_dataclass("EpisodeMetrics", [(m.name, type(m.default), field(default=m.default)) for m in FIELDS],
                                bases=(_Derived,),
                                namespace={m.name: property(lambda self, m=m: m.derive(asdict(self)), doc=m.doc)
                                           for m in DERIVED})
EpisodeMetrics.__module__ = __name__  # so that pickles (Ray, worker processes) find it here
EpisodeMetrics.__doc__ = "Per-episode metrics, computed by the world: the METRICS rows with a default."
