"""What every process of a fleet run shares about the world it plays, apart from any one process:
the run's world config (a preset with the rover count and the decision cap overridden), the bounds
its messages are checked against, the parts of a decision's response time the world records, how
microsecond samples are summarised, and where the coordinator says how far the run is. The world
server, the coordinator, the rovers, the launcher, replay and the benchmarks all read them here,
so no process imports another's module.

Of the radio it knows only the wire's `Limits` (no session, no Zenoh).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from radio.wire import Limits

from .config import ConfigError, WorldConfig, fleet_size_error, preset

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


def progress_path(summary: Path) -> Path:
    """Where the coordinator says how far the run is (beside the run's summary): the launcher's
    progress bar, and the decision a crash is reported at."""
    return summary.with_name(summary.name + ".progress")
