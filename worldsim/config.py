"""World configuration: presets and validation (SPEC §2).

Every field is checked at construction; an error names the field and the range
it must lie in, so a bad configuration is refused before anything runs.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Any

from .rewards import Rewards

SHAPING_MODES = ("paper", "potential", "none")
# blend: the paper's task (collect at the own mine, all meet in the zone, mix);
# reach: multi-agent path finding (POGEMA's task): every rover on its own mine at once ends the episode
TASKS = ("blend", "reach")


class ConfigError(ValueError):
    """A configuration field is out of range; the message names it."""


@dataclass(frozen=True)
class WorldConfig:
    height: int = 20
    width: int = 20
    n_rovers: int = 2  # rover i collects material i at mine i, so N_m = N_mb = n_rovers
    n_small: int = 56
    n_large: int = 24
    vision_radius: int = 4  # n in the paper's (2n+1)x(2n+1) window
    max_decisions: int = 1000
    zone_radius: int = 1  # mixing zone = blender cell and its Chebyshev neighbours
    zone_capacity: int = 2  # N_rb: rovers the zone admits at once
    shaping: str = "paper"
    shaping_gamma: float = 0.99  # gamma of the potential-based shaping F = gamma*Phi(s') - Phi(s)
    max_generation_attempts: int = 1000
    task: str = "blend"
    rewards: Rewards = field(default_factory=Rewards)

    def __post_init__(self) -> None:
        def need(ok: bool, name: str, allowed: str) -> None:
            if not ok:
                raise ConfigError(f"{name}={getattr(self, name)!r} is invalid: must be {allowed}")

        for name in ("height", "width"):
            v = getattr(self, name)
            need(isinstance(v, int) and 3 <= v <= 4096, name, "an integer in [3, 4096]")
        need(isinstance(self.n_rovers, int) and 1 <= self.n_rovers <= 1024, "n_rovers", "an integer in [1, 1024]")
        cells = self.height * self.width
        for name in ("n_small", "n_large"):
            v = getattr(self, name)
            need(isinstance(v, int) and v >= 0, name, "an integer >= 0")
        free_needed = 2 * self.n_rovers + 1
        need(self.n_small + self.n_large + free_needed <= cells, "n_small",
             f"such that n_small + n_large <= cells - (2*n_rovers + 1) = {cells - free_needed}")
        need(isinstance(self.vision_radius, int) and 1 <= self.vision_radius <= 64, "vision_radius", "an integer in [1, 64]")
        need(isinstance(self.max_decisions, int) and self.max_decisions >= 1, "max_decisions", "an integer >= 1")
        need(isinstance(self.zone_radius, int) and 0 <= self.zone_radius <= 16, "zone_radius", "an integer in [0, 16]")
        zone_cells = (2 * self.zone_radius + 1) ** 2
        need(self.n_rovers <= zone_cells, "n_rovers",
             f"<= {zone_cells}, the cells of a mixing zone of zone_radius={self.zone_radius} (all rovers must fit in "
             f"it at once): raise zone_radius")
        need(isinstance(self.zone_capacity, int) and 1 <= self.zone_capacity <= zone_cells, "zone_capacity",
             f"an integer in [1, {zone_cells}] (cells of the zone)")
        need(self.n_rovers <= self.zone_capacity, "zone_capacity",
             f">= n_rovers={self.n_rovers}: N_mb (materials to mix) must not exceed N_rb (rovers the zone admits)")
        need(self.task in TASKS, "task", f"one of {TASKS}")
        need(self.shaping in SHAPING_MODES, "shaping", f"one of {SHAPING_MODES}")
        need(isinstance(self.shaping_gamma, (int, float)) and 0.0 < self.shaping_gamma <= 1.0, "shaping_gamma", "in (0, 1]")
        need(isinstance(self.max_generation_attempts, int) and self.max_generation_attempts >= 1,
             "max_generation_attempts", "an integer >= 1")

    @property
    def n_cells(self) -> int:
        return self.height * self.width

    def with_(self, **changes: Any) -> "WorldConfig":
        return replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "WorldConfig":
        d = dict(d)
        if "rewards" in d and isinstance(d["rewards"], dict):
            d["rewards"] = Rewards(**d["rewards"])
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ConfigError(f"unknown world config fields: {sorted(unknown)}")
        return cls(**d)


def scaled(side: int, n_rovers: int, zone_radius: int, max_decisions: int) -> WorldConfig:
    """A larger world with the paper's obstacle density (80 of 400 cells, 7:3 small:large)."""
    cells = side * side
    return WorldConfig(height=side, width=side, n_rovers=n_rovers, n_small=round(cells * 56 / 400),
                       n_large=round(cells * 24 / 400), zone_radius=zone_radius, zone_capacity=n_rovers,
                       max_decisions=max_decisions)


PRESETS: dict[str, WorldConfig] = {
    "paper": WorldConfig(),
    "paper3": WorldConfig(n_rovers=3, zone_capacity=3),
    "large16": scaled(64, 16, zone_radius=2, max_decisions=40_000),
    "large64": scaled(128, 64, zone_radius=4, max_decisions=300_000),
}


def max_rovers(cfg: WorldConfig) -> int:
    """The most rovers `cfg`'s world admits: all of them fit in the mixing zone at once, and each
    has a start and a mine of its own among the cells the obstacles leave free."""
    zone_cells = (2 * cfg.zone_radius + 1) ** 2
    return max(0, min(zone_cells, (cfg.n_cells - cfg.n_small - cfg.n_large - 1) // 2, 1024))


def fleet_size_error(preset_name: str, n_rovers: int) -> str | None:
    """Why `--rovers n_rovers` does not fit the preset, naming the limit and a fix ('' if it fits)."""
    base = PRESETS[preset_name]
    limit = max_rovers(base)
    if n_rovers <= limit:
        return None
    bigger = [f"{name} (up to {max_rovers(c)})" for name, c in PRESETS.items() if max_rovers(c) >= n_rovers]
    zone_cells = (2 * base.zone_radius + 1) ** 2
    why = (f"all of them must fit in its mixing zone of {zone_cells} cells at once" if limit == zone_cells
           else "each needs a start and a mine of its own among the free cells")
    return (f"--rovers {n_rovers} does not fit preset {preset_name}: its world admits at most {limit} rovers ({why}); "
            f"use --rovers {limit} or fewer" + (f", or --preset {' / '.join(bigger)}" if bigger else ""))


def preset(name: str, **overrides: Any) -> WorldConfig:
    """The named preset, with any fields overridden (validated again)."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}: known presets are {sorted(PRESETS)}")
    return replace(PRESETS[name], **overrides) if overrides else PRESETS[name]


VALIDATION_SEEDS = range(1000, 1200)  # SPEC §2: the 200-map validation suite (preset paper)
SELECTION_SEEDS = range(2000, 2200)  # model selection and tuning; never the validation suite
