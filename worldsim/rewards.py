"""The task reward table (paper Table 4, SPEC §2) — the one place these numbers live."""
from __future__ import annotations

from dataclasses import dataclass, fields


@dataclass(frozen=True)
class Rewards:
    """Reward of each event for the rover whose turn it is.

    A decision earns exactly one of the movement/action rows; the zone bonus is
    added on top of the move (or collect) that first puts a carrying rover in the
    mixing zone, so the paper's "sum of target rewards" 800 + 2·50 + 2·100 = 1100 holds.
    """

    move_free: float = -0.5
    move_small: float = -3.0
    blocked: float = -8.0  # into a large obstacle or off the map
    crash: float = -10.0  # into another rover
    wait: float = -2.0
    collect: float = 100.0
    enter_zone: float = 50.0
    mix: float = 800.0
    invalid: float = -2.0  # collect or mix when not valid

    def as_dict(self) -> dict[str, float]:
        return {f.name: getattr(self, f.name) for f in fields(self)}
