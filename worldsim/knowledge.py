"""What a decision maker outside the world rebuilds from the rovers' messages: the centralized
observation (Eq. 12 + turn) patched report by report, and the blender guard.

The coordinator runs them on the rovers' reports (centralized mode) and each rover on its own
vision and the other rovers' shares (decentralized mode): one implementation, so that the two
modes see the same observation and guard the blender alike on the same information.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .config import WorldConfig
from .engine import Action
from .observation import (CH_OFF_MAP, CH_TERRAIN, TERRAIN_SCALE, VISION_CHANNELS, centralized_layout, centralized_size,
                          vision_side)

UNSEEN = 3  # a KnownMap cell none of the visions showed


def blender_guard(action: int, rover: int, positions: Sequence[Sequence[int]], carrying: Sequence[bool],
                  blender: Sequence[int], zone_radius: int) -> tuple[int, bool]:
    """Blender synchronisation: mix as soon as every material is in the zone; an early rover
    in the zone waits instead of mixing. Returns (action, whether it was changed)."""
    br, bc = int(blender[0]), int(blender[1])
    in_zone = [max(abs(int(r) - br), abs(int(c) - bc)) <= zone_radius for r, c in positions]
    if all(carrying) and all(in_zone):
        return int(Action.MIX), action != Action.MIX
    if action == Action.MIX and in_zone[rover]:
        return int(Action.WAIT), True
    return action, False


class ObsAssembler:
    """The centralized observation, patched with each report: the vector `flatten` would build
    from all the reports, at the cost of the reports that changed (tests hold it to `flatten`)."""

    def __init__(self, cfg: WorldConfig):
        lay = {name: sl for name, sl, _ in centralized_layout(cfg)}
        self.n = cfg.n_rovers
        self.vision = [lay[f"vision[{i}]"] for i in range(self.n)]
        self.pos, self.mines, self.blender = lay["rover_pos"].start, lay["mine_pos"].start, lay["blender_pos"]
        self.carrying, self.turn = lay["carrying"].start, lay["turn"].start
        side = 2 * cfg.vision_radius + 1
        self.terrain = slice(CH_TERRAIN * side * side, (CH_TERRAIN + 1) * side * side)
        self.scale = np.array([max(cfg.height - 1, 1), max(cfg.width - 1, 1)], dtype=np.float32)
        self.obs = np.zeros(centralized_size(cfg), dtype=np.float32)

    def _cell(self, at: int, cell) -> None:
        self.obs[at: at + 2] = (np.asarray(cell, dtype=np.int64) / self.scale).astype(np.float32)

    def report(self, i: int, vision: bytes, pos, mine, blender, carrying: bool) -> None:
        v = np.frombuffer(vision, dtype=np.int8).astype(np.float32)
        v[self.terrain] *= TERRAIN_SCALE
        self.obs[self.vision[i]] = v
        self._cell(self.pos + 2 * i, pos)
        self._cell(self.mines + 2 * i, mine)
        self.obs[self.blender] = (np.asarray(blender, dtype=np.int64) / self.scale).astype(np.float32)
        self.obs[self.carrying + i] = 1.0 if carrying else 0.0

    def build(self, turn: int) -> np.ndarray:
        self.obs[self.turn: self.turn + self.n] = 0.0
        self.obs[self.turn + turn] = 1.0
        return self.obs.copy()


class KnownMap:
    """The terrain as one decision maker knows it, folded from the visions it was given (0 free,
    1 small, 2 large obstacle, UNSEEN): in decentralized mode each rover's own, which the live
    view draws as that rover's channel."""

    def __init__(self, cfg: WorldConfig):
        self.h, self.w, self.r = cfg.height, cfg.width, cfg.vision_radius
        self.side = 2 * self.r + 1
        self.grid = np.full((self.h + 2 * self.r, self.w + 2 * self.r), UNSEEN, dtype=np.uint8)  # padded by r

    def fold(self, vision: bytes, pos: Sequence[int]) -> None:
        s = self.side
        v = np.frombuffer(vision, dtype=np.int8).reshape(len(VISION_CHANNELS), s, s)
        r, c = int(pos[0]), int(pos[1])  # the window's top-left in padded cells
        np.copyto(self.grid[r: r + s, c: c + s], v[CH_TERRAIN].astype(np.uint8), where=v[CH_OFF_MAP] == 0)

    def cells(self) -> bytes:
        """(H, W) uint8, C order."""
        r = self.r
        return self.grid[r: r + self.h, r: r + self.w].tobytes()



def history_states(body: dict, cfg: WorldConfig) -> dict[int, list[tuple[int, dict]]]:
    """A `history` message's states by decision: {decision: [(rover, its report's fields)]}, each
    as a vision or a share carries them (vision, pos, mine, blender, carrying), in the order sent."""
    vision_len = len(VISION_CHANNELS) * vision_side(cfg) ** 2
    out: dict[int, list[tuple[int, dict]]] = {}
    for k, (d, r) in enumerate(zip(body["decisions"], body["rovers"])):
        out.setdefault(d, []).append((r, {"vision": body["visions"][k * vision_len: (k + 1) * vision_len],
                                          "pos": body["positions"][k], "mine": body["mines"][r],
                                          "blender": body["blender"], "carrying": body["carrying"][k]}))
    return out
