"""What every process of a fleet run shares about the world it plays, apart from any one process:
the run's world config (a preset with the rover count and the decision cap overridden), the bounds
its messages are checked against, the parts of a decision's response time the world records, how
microsecond samples are summarised, and where the coordinator says how far the run is. The world
server, the coordinator, the rovers, the launcher, replay and the benchmarks all read them here,
so no process imports another's module.

Of the radio it knows only the wire's `Limits` (no session, no Zenoh).
"""
from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from radio.wire import Limits

from .config import ConfigError, WorldConfig, fleet_size_error, preset
from .histogram import Histogram

# what the world records per decision: the response (visions out -> act in, the world's clock), the
# policy's and the coordinator's share, the rover's handling of the command, and the four one-way hops
RESPONSE_PARTS = ("response_us", "policy_us", "coord_us", "rover_us", "vision_us", "report_us", "cmd_us", "act_us")


def run_config(preset_name: str, n_rovers: int | None = None, max_decisions: int | None = None) -> WorldConfig:
    """The run's world config: a preset with the rover count and the decision cap overridden."""
    overrides: dict[str, Any] = {}
    base = preset(preset_name)
    if n_rovers is not None and n_rovers != base.n_rovers:
        too_many = fleet_size_error(preset_name, n_rovers)
        if too_many:
            raise ConfigError(too_many)
        overrides.update(n_rovers=n_rovers, zone_capacity=max(base.zone_capacity, n_rovers))
    if max_decisions is not None:
        overrides["max_decisions"] = max_decisions
    return preset(preset_name, **overrides)


def limits_of(cfg: WorldConfig) -> Limits:
    return Limits.of(cfg.n_rovers, cfg.height, cfg.width, cfg.vision_radius)


def summarize_us(samples: list[int]) -> dict[str, float]:
    """n, p50, p90, p99, max and mean of microsecond samples (empty: n = 0)."""
    if not samples:
        return {"n": 0}
    a = np.asarray(samples, dtype=np.float64)
    p50, p90, p99 = np.percentile(a, [50, 90, 99])
    return {"n": int(a.size), "p50": round(float(p50), 1), "p90": round(float(p90), 1), "p99": round(float(p99), 1),
            "max": float(a.max()), "mean": round(float(a.mean()), 1)}


def episodes_path(summary: Path) -> Path:
    """Where the episodes of a run are streamed as they finish (JSON Lines beside its summary)."""
    return summary.with_suffix(".jsonl")


def read_episodes(path: Path) -> Iterator[dict[str, Any]]:
    """The episodes a run streamed (`EpisodeLog`), one at a time: what a long run's reader iterates."""
    with open(path) as f:
        for line in f:
            yield json.loads(line)


class EpisodeLog:
    """A run's finished episodes, streamed: each one's line (its metrics, actions and response-time
    summary) appended to a JSON Lines file as it finishes, its response parts added to one histogram
    per part. The run's summary is built from these counts and histograms, so a run of any length
    holds the same memory: nothing per episode or per decision is kept (a bytearray of one byte per
    episode says which have come, since a restarted coordinator is re-sent every result)."""

    def __init__(self, path: Path | None):
        self.path = path
        # written afresh: a restarted coordinator is re-sent every finished result and writes them all again
        self._file: TextIO | None = open(path, "w") if path is not None else None
        self._seen = bytearray()
        self.n = self.successes = self.decisions = 0
        self.wall_ms = 0.0
        self.parts = {name: Histogram() for name in (*RESPONSE_PARTS, "transport_us")}

    def __len__(self) -> int:
        return self.n

    def __contains__(self, episode: int) -> bool:
        return episode < len(self._seen) and bool(self._seen[episode])

    def add(self, result: dict[str, Any]) -> dict[str, Any]:
        """Take one episode's `result` body (once; a second copy is ignored) and return its line."""
        k, resp = result["episode"], result["response"]
        line = {"episode": k, "seed": result["seed"], "map_hash": result["map_hash"], "metrics": result["metrics"],
                "wall_ms": result["wall_ms"], "actions": result["actions"], "response_us": resp["summary"]}
        if k in self:
            return line
        self._seen.extend(b"\0" * (k + 1 - len(self._seen)))
        self._seen[k] = 1
        for name in RESPONSE_PARTS:
            self.parts[name].extend(resp.get(name, []))  # a recording from before the hop split has none
        self.parts["transport_us"].extend(r - c for r, c in zip(resp["response_us"], resp["coord_us"]))
        self.n += 1
        self.successes += bool(result["metrics"]["success"])
        self.decisions += result["metrics"]["decisions"]
        self.wall_ms += result["wall_ms"]
        if self._file is not None:
            self._file.write(json.dumps(line) + "\n")
            self._file.flush()  # in the OS's hands: a killed coordinator loses no finished episode's line
        return line

    def close(self) -> None:
        if self._file is not None:
            self._file.close()


def progress_path(summary: Path) -> Path:
    """Where the coordinator says how far the run is (beside the run's summary): the launcher's
    progress bar, and the decision a crash is reported at."""
    return summary.with_name(summary.name + ".progress")
