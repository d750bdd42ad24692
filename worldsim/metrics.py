"""Per-episode metrics (SPEC §5, paper Table 6 and Figs. 16–20), computed by the world."""
from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass
class EpisodeMetrics:
    success: bool = False
    decisions: int = 0
    path_length: int = 0  # moves made by all rovers, summed
    small_crossings: int = 0  # moves onto small obstacles
    near_large: int = 0  # acting rover's position after a decision has a large obstacle in its 8-neighbourhood
    crashes: int = 0  # moves into another rover
    blocked: int = 0  # moves into a large obstacle or off the map
    waits: int = 0
    invalid: int = 0  # collect or mix when not valid
    first_arrival: int = -1  # decision index at which the first carrying rover reached the zone
    last_arrival: int = -1  # ... and the last one
    total_reward: float = 0.0  # task reward + shaping
    task_reward: float = 0.0  # Table 4 rewards only

    @property
    def arrival_spread(self) -> int:
        """Decisions between the first and the last rover reaching the zone; -1 unless all arrived."""
        return self.last_arrival - self.first_arrival if self.last_arrival >= 0 else -1

    def to_dict(self) -> dict:
        d = asdict(self)
        d["arrival_spread"] = self.arrival_spread
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "EpisodeMetrics":
        return cls(**{k: v for k, v in d.items() if k in cls.__dataclass_fields__})

    def key(self) -> tuple:
        """Every integer field plus success: what two engines must agree on exactly."""
        return (self.success, self.decisions, self.path_length, self.small_crossings, self.near_large, self.crashes,
                self.blocked, self.waits, self.invalid, self.first_arrival, self.last_arrival)
