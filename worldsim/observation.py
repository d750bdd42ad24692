"""Observations: each rover's (2n+1)x(2n+1) vision (paper Eq. 2) and the centralized
observation of paper Eq. 12 plus whose turn it is.

`centralized_layout` documents the flat vector slot by slot; both engines and the
fleet's coordinator build exactly this layout.
"""
from __future__ import annotations

import numpy as np

from .config import WorldConfig

VISION_CHANNELS = ("terrain", "rovers", "own_mine", "blender", "off_map")
CH_TERRAIN, CH_ROVERS, CH_OWN_MINE, CH_BLENDER, CH_OFF_MAP = range(5)
TERRAIN_SCALE = 0.5  # terrain class 0/1/2 -> 0.0/0.5/1.0 in the flat observation


def vision_side(cfg: WorldConfig) -> int:
    return 2 * cfg.vision_radius + 1


def centralized_layout(cfg: WorldConfig) -> list[tuple[str, slice, str]]:
    """(name, slice, meaning) for every slot of the flat centralized observation.

    Eq. 12: O = <P_ra, P_r, P_b, P_m, C>, plus the turn. Positions are (row, col)
    scaled to [0, 1] by (H - 1, W - 1).
    """
    n, s = cfg.n_rovers, vision_side(cfg)
    per_vision = len(VISION_CHANNELS) * s * s
    slots: list[tuple[str, int, str]] = []
    for i in range(n):
        slots.append((f"vision[{i}]", per_vision,
                      f"rover {i}'s {s}x{s} window, channels {VISION_CHANNELS} in C-order (channel, row, col); "
                      f"terrain scaled by {TERRAIN_SCALE}, others 0/1"))
    slots.append(("rover_pos", 2 * n, "P_r: every rover's (row, col) / (H-1, W-1)"))
    slots.append(("blender_pos", 2, "P_b: the blender's (row, col) / (H-1, W-1)"))
    slots.append(("mine_pos", 2 * n, "P_m: every mine's (row, col) / (H-1, W-1)"))
    slots.append(("carrying", n, "C: 1 where rover i carries its material"))
    slots.append(("turn", n, "one-hot: the rover whose turn it is"))
    out, start = [], 0
    for name, size, meaning in slots:
        out.append((name, slice(start, start + size), meaning))
        start += size
    return out


def centralized_size(cfg: WorldConfig) -> int:
    return centralized_layout(cfg)[-1][1].stop


def padded_static_layers(grid: np.ndarray, radius: int) -> tuple[np.ndarray, np.ndarray]:
    """Terrain and off-map layers padded by the vision radius: a window is then one slice."""
    terrain = np.pad(grid.astype(np.int8), radius, constant_values=0)
    off_map = np.pad(np.zeros(grid.shape, dtype=np.int8), radius, constant_values=1)
    return terrain, off_map


def _scale(shape: tuple[int, int]) -> np.ndarray:
    h, w = shape
    return np.array([max(h - 1, 1), max(w - 1, 1)], dtype=np.float32)


def window_layers(grid: np.ndarray, blender: np.ndarray, radius: int) -> np.ndarray:
    """(5, H+2n, W+2n) float32 layers in flat-observation units (terrain scaled, off-map 1, blender 1).

    The (2n+1)x(2n+1) slice at a rover's cell is its vision as `flatten` encodes it, except
    the per-rover channels (rovers, own mine), which stay 0 for the engine to mark: a
    window then costs one slice copy instead of five int8 windows and a conversion.
    """
    terrain, off_map = padded_static_layers(grid, radius)
    out = np.zeros((len(VISION_CHANNELS),) + terrain.shape, dtype=np.float32)
    out[CH_TERRAIN] = terrain.astype(np.float32) * np.float32(TERRAIN_SCALE)
    out[CH_OFF_MAP] = off_map
    out[CH_BLENDER, int(blender[0]) + radius, int(blender[1]) + radius] = 1.0
    return out


def scaled_coordinates(shape: tuple[int, int]) -> np.ndarray:
    """(max(H, W), 2) float32: row k in column 0, col k in column 1, scaled exactly as `flatten` does."""
    k = np.arange(max(shape), dtype=np.int64)
    return (np.stack([k, k], axis=1) / _scale(shape)).astype(np.float32)


def observation_template(cfg: WorldConfig, blender: np.ndarray, mines: np.ndarray) -> np.ndarray:
    """The flat observation of a map with its static slots (blender and mine positions) filled, the rest 0."""
    out = np.zeros(centralized_size(cfg), dtype=np.float32)
    lay = {name: sl for name, sl, _ in centralized_layout(cfg)}
    scale = _scale((cfg.height, cfg.width))
    out[lay["blender_pos"]] = (blender / scale).astype(np.float32)
    out[lay["mine_pos"]] = (mines / scale).reshape(-1).astype(np.float32)
    return out


def flatten(visions: np.ndarray, positions: np.ndarray, blender: np.ndarray, mines: np.ndarray,
            carrying: np.ndarray, turn: int, shape: tuple[int, int]) -> np.ndarray:
    """The flat Eq. 12 vector from its parts (visions: (N, 5, s, s) int8): the reference encoding.

    The engines build the same vector faster from `window_layers`, `scaled_coordinates` and
    `observation_template`; tests hold them to this function bit for bit.
    """
    scale = _scale(shape)
    v = visions.astype(np.float32)
    v[:, CH_TERRAIN] *= TERRAIN_SCALE
    n = len(positions)
    turn_1h = np.zeros(n, dtype=np.float32)
    turn_1h[turn] = 1.0
    return np.concatenate([v.reshape(-1), (positions / scale).reshape(-1).astype(np.float32),
                           (blender / scale).astype(np.float32), (mines / scale).reshape(-1).astype(np.float32),
                           carrying.astype(np.float32), turn_1h])


def decode(obs: np.ndarray, cfg: WorldConfig) -> dict[str, np.ndarray | int]:
    """The parts of one flat Eq. 12 vector (the inverse of `flatten`): visions (N, 5, s, s) int8
    with terrain classes 0/1/2, positions (N, 2), blender (2,), mines (N, 2), carrying (N,) bool, turn."""
    n, s = cfg.n_rovers, vision_side(cfg)
    lay = {name: sl for name, sl, _ in centralized_layout(cfg)}
    scale = _scale((cfg.height, cfg.width))
    visions = obs[: n * len(VISION_CHANNELS) * s * s].reshape(n, len(VISION_CHANNELS), s, s).copy()
    visions[:, CH_TERRAIN] /= TERRAIN_SCALE
    coords = lambda sl, k: np.rint(obs[sl].reshape(k, 2) * scale).astype(np.int64)
    return {"visions": np.rint(visions).astype(np.int8), "positions": coords(lay["rover_pos"], n),
            "blender": coords(lay["blender_pos"], 1)[0], "mines": coords(lay["mine_pos"], n),
            "carrying": obs[lay["carrying"]] > 0.5, "turn": int(np.argmax(obs[lay["turn"]]))}
