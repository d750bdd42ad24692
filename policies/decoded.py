"""The observation a newcomer can read: the Eq. 12 vector decoded into named parts.

`Policy.act` gets the flat vector (its slots: `worldsim.observation.centralized_layout`). A
policy that would rather not index it subclasses `DecodedPolicy` and writes `decide(view)`:
the view holds the acting rover, every rover's cell and carrying flag, each rover's window as
a 2-D array per channel, the mines, the blender and the zone, and — where the policy sets
`wants_belief` — the map as the fleet has seen it so far. The raw vector rides along
(`view.raw`), so nothing is hidden. docs/policies.md is the contract.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from worldsim.config import WorldConfig
from worldsim.maps import Map
from worldsim.engine import MOVES, Action
from worldsim.observation import CH_OFF_MAP, CH_ROVERS, CH_TERRAIN, decode

UNSEEN = -1  # a belief cell no rover has seen yet


@dataclass(frozen=True)
class Observation:
    """One decision's knowledge, decoded. Cells are (row, col); vision windows are centred on
    their rover, `visions[i, c]` being channel `VISION_CHANNELS[c]` of rover i's window
    (terrain 0 free / 1 small / 2 large; the other channels 0/1)."""

    rover: int  # whose turn it is: the action returned moves this rover
    positions: np.ndarray  # (N, 2) int64
    carrying: np.ndarray  # (N,) bool: rover i holds its material
    mines: np.ndarray  # (N, 2) int64: rover i's own mine
    blender: np.ndarray  # (2,) int64
    zone_radius: int  # the mixing zone: cells within this Chebyshev distance of the blender
    visions: np.ndarray  # (N, 5, 2n+1, 2n+1) int8
    raw: np.ndarray  # the flat Eq. 12 vector, as `Policy.act` gets it
    belief: np.ndarray | None = None  # (H, W) int8 terrain seen so far, UNSEEN elsewhere (wants_belief)

    @property
    def position(self) -> np.ndarray:
        return self.positions[self.rover]

    @property
    def vision(self) -> np.ndarray:
        """The acting rover's own window, (5, 2n+1, 2n+1)."""
        return self.visions[self.rover]

    @property
    def target(self) -> np.ndarray:
        """Where the acting rover is heading: its mine until it carries, then the blender."""
        return self.blender if self.carrying[self.rover] else self.mines[self.rover]

    def in_zone(self, cell: np.ndarray) -> bool:
        return bool(np.max(np.abs(np.asarray(cell) - self.blender)) <= self.zone_radius)

    def open_moves(self) -> list[Action]:
        """The moves the acting rover's window shows lead onto the map, not into a large obstacle
        nor onto another rover (small obstacles are open: they cost, they do not block)."""
        window, r0 = self.vision, self.vision.shape[-1] // 2
        return [a for a, (dr, dc) in MOVES.items()
                if window[CH_OFF_MAP, r0 + dr, r0 + dc] == 0 and window[CH_TERRAIN, r0 + dr, r0 + dc] < 2
                and window[CH_ROVERS, r0 + dr, r0 + dc] == 0]


def observation_of(obs: np.ndarray, cfg: WorldConfig, belief: np.ndarray | None = None) -> Observation:
    """The named parts of one flat observation (the inverse of the engines' encoding)."""
    parts = decode(obs, cfg)
    return Observation(rover=int(parts["turn"]), positions=parts["positions"], carrying=parts["carrying"],
                       mines=parts["mines"], blender=parts["blender"], zone_radius=cfg.zone_radius,
                       visions=parts["visions"], raw=obs, belief=belief)


def fold_visions(belief: np.ndarray, positions: np.ndarray, visions: np.ndarray) -> None:
    """Write every window's terrain (where it is on the map) into `belief`, in place."""
    s = visions.shape[-1]
    r0 = s // 2
    for (row, col), window in zip(positions, visions):
        on_map = window[CH_OFF_MAP] == 0
        rows, cols = np.nonzero(on_map)
        belief[rows + row - r0, cols + col - r0] = window[CH_TERRAIN][on_map]


class DecodedPolicy:
    """Base class for a policy written against `Observation` rather than the flat vector.

    Subclasses implement `decide(view) -> int` and may override `start` (called at each
    episode's reset). The fleet, `eval` and the experiments see an ordinary `Policy`."""

    name: str  # unset here: the loader names a subclass that sets none by its --policy string, in every message
    needs_full_map = False
    wants_belief = False

    def reset(self, cfg: WorldConfig, world_map: Map | None, seed: int) -> None:
        self.cfg = cfg
        self.belief = np.full((cfg.height, cfg.width), UNSEEN, dtype=np.int8) if self.wants_belief else None
        self.start(cfg, world_map, seed)

    def start(self, cfg: WorldConfig, world_map: Map | None, seed: int) -> None:
        """Episode start: seed any randomness here."""

    def act(self, obs: np.ndarray) -> int:
        view = observation_of(obs, self.cfg, self.belief)
        if self.belief is not None:
            fold_visions(self.belief, view.positions, view.visions)
        return self.decide(view)

    def decide(self, view: Observation) -> int:
        raise NotImplementedError(f"{type(self).__name__} must implement decide(view) -> action 0..6")

