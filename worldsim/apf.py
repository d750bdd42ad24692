"""The artificial-potential-field heuristic (paper §3.4, Eqs. 13–21) and the three shaping modes.

All APF equations and constants live here. Distances are Euclidean in cells.

Sign convention (the paper leaves it open): every term added to the reward is
*negative for danger and for distance*, so danger is penalised and progress is
rewarded:

* repulsive gains (Eqs. 15, 17, 19) are K (1/D - 1/q) / q^2 <= 0 for q < D, else 0;
* the attractive term (Eq. 21) enters as -|grad U_t|: -K_t q far (q >= D_t), -K_t D_t near.

A rover standing on an obstacle cell (q = 0, possible for small obstacles) counts
it at q = Q_MIN = 1 cell, which keeps the fields finite.

Shaping modes (SPEC §3):

* ``paper``:     r += h(P') with h = a_l h_l + a_s h_s + a_r h_r + a_t h_t (Eq. 13) at the
                 acting rover's position P' after its decision; h_r is off inside the zone.
* ``potential``: r += gamma Phi(s') - Phi(s) (Ng, Harada & Russell 1999), with
                 Phi(s) = -sum_i [a_l U_l + a_s U_s + a_r U_r + a_t U_t(geodesic)](rover i),
                 U from Eqs. 14, 16, 18, 20 and the target distance measured by BFS around
                 large obstacles; Phi = 0 in the terminal (mixed) state.
* ``none``:      task rewards only.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .maps import LARGE, SMALL, Map, bfs_distances

Q_MIN = 1.0


@dataclass(frozen=True)
class ApfConstants:
    """Weights from paper §4.1; K and D chosen here (the paper gives none).

    The defaults are the `potential` mode's; `paper` mode uses APF_PAPER, whose attraction
    is stronger (see there).
    """

    alpha_large: float = 0.6
    alpha_small: float = 0.6
    alpha_rover: float = 0.6
    alpha_target: float = 5.0
    k_large: float = 4.0  # short range, steep: -1.2 reward next to one large obstacle
    d_large: float = 2.0
    k_small: float = 1.0  # long range, gentle: -0.4 next to one small obstacle
    d_small: float = 3.0
    k_rover: float = 4.0  # short range, steep, like large obstacles
    d_rover: float = 2.0
    k_target: float = 0.02  # -0.1 reward per cell of distance far from the target
    d_target: float = 3.0  # switch from quadratic (far) to linear (near) potential


APF = ApfConstants()

# `paper` mode adds h (Eq. 13) to every reward, so the action a rover prefers at one step is
# decided by differences of h between neighbouring cells. With APF's K_t = 0.02, D_t = 3 the
# attraction (Eq. 21: -a_t K_t q far, -a_t K_t D_t near) was worth 0.1 per cell of progress and
# nothing within 3 cells of the target, while one neighbouring obstacle costs 0.4 (small, Eq. 17
# at q = 1) or 1.2 (large, Eq. 15): greedy rovers froze beside obstacles (0% on 100 maps). Here
# a_t K_t = 2 per cell, so one cell of progress outweighs one adjacent large obstacle (1.2) and
# up to four adjacent small ones (1.6), but not two adjacent large ones (2.4): a rover squeezes
# past one hazard, not through a gap between two. D_t = 1 leaves the near (linear-potential,
# constant-gradient) branch only on the target itself (q = 0: the mine cell, or inside the zone).
APF_PAPER = ApfConstants(k_target=0.4, d_target=1.0)
CONSTANTS = {"paper": APF_PAPER, "potential": APF}


def repulsive_potential(q: np.ndarray | float, k: float, d: float) -> np.ndarray:
    """Eqs. 14/16/18: U = 1/2 K (1/q - 1/D)^2 for q <= D, else 0."""
    q = np.maximum(np.asarray(q, dtype=np.float64), Q_MIN)
    return np.where(q <= d, 0.5 * k * (1.0 / q - 1.0 / d) ** 2, 0.0)


def repulsive_gain(q: np.ndarray | float, k: float, d: float) -> np.ndarray:
    """Eqs. 15/17/19, one obstacle: K (1/D - 1/q) / q^2 for q < D, else 0 (<= 0: a penalty)."""
    q = np.maximum(np.asarray(q, dtype=np.float64), Q_MIN)
    return np.where(q < d, k * (1.0 / d - 1.0 / q) / q**2, 0.0)


def attractive_potential(q: np.ndarray | float, k: float, d: float) -> np.ndarray:
    """Eq. 20: U_t = 1/2 K q^2 for q >= D (far), D K q - 1/2 K D^2 for q < D (near)."""
    q = np.asarray(q, dtype=np.float64)
    return np.where(q >= d, 0.5 * k * q**2, d * k * q - 0.5 * k * d**2)


def attractive_gain(q: np.ndarray | float, k: float, d: float) -> np.ndarray:
    """Eq. 21 with the progress sign: -K q for q >= D, -K D for q < D."""
    q = np.asarray(q, dtype=np.float64)
    return -np.where(q >= d, k * q, k * d)


def _sum_over_cells(mask: np.ndarray, per_distance, radius: int) -> np.ndarray:
    """sum over marked cells o of per_distance(|P - o|), for every cell P (obstacles within radius)."""
    h, w = mask.shape
    pad = np.pad(mask.astype(np.float64), radius)
    out = np.zeros((h, w), dtype=np.float64)
    for dr in range(-radius, radius + 1):
        for dc in range(-radius, radius + 1):
            v = float(per_distance(np.hypot(dr, dc)))
            if v != 0.0:
                out += v * pad[radius + dr: radius + dr + h, radius + dc: radius + dc + w]
    return out


def _target_distances(m: Map, geodesic: bool) -> np.ndarray:
    """(N+1, H, W): distance to mine i for i < N, to the mixing zone at index N."""
    h, w = m.shape
    n = m.n_rovers
    out = np.zeros((n + 1, h, w), dtype=np.float64)
    rr, cc = np.mgrid[0:h, 0:w]
    zone = m.zone_mask()
    if geodesic:
        targets = [[tuple(int(x) for x in m.mines[i])] for i in range(n)]
        targets.append([tuple(p) for p in np.argwhere(zone & (m.grid != LARGE))])
        for k, src in enumerate(targets):
            d = bfs_distances(m.grid, src).astype(np.float64)
            d[d < 0] = d.max() + 1.0  # never occupied (large or sealed off): any finite value
            out[k] = d
    else:
        for i in range(n):
            out[i] = np.hypot(rr - m.mines[i, 0], cc - m.mines[i, 1])
        dr = np.maximum(np.abs(rr - m.blender[0]) - m.zone_radius, 0)
        dc = np.maximum(np.abs(cc - m.blender[1]) - m.zone_radius, 0)
        out[n] = np.hypot(dr, dc)
    return out


@dataclass(frozen=True, eq=False)
class ShapingFields:
    """Everything the shaping needs that is static per map, as lookup tables.

    Both engines read these same tables, which is what makes them agree bit for bit.
    `static[r, c]` is the obstacle term at a cell, `target[k, r, c]` the target term
    (k < N: mine k, k = N: zone), `rover[dr + H - 1, dc + W - 1]` the rover term for
    another rover at offset (dr, dc). In ``paper`` mode they are reward terms h; in
    ``potential`` mode they are potential terms (Phi = their sum over rovers).
    """

    mode: str
    static: np.ndarray
    target: np.ndarray
    rover: np.ndarray


def shaping_fields(m: Map, mode: str, c: ApfConstants | None = None) -> ShapingFields:
    """The tables of `mode` on map m, with the mode's constants (CONSTANTS) unless `c` is given."""
    c = c or CONSTANTS.get(mode, APF)
    h, w = m.shape
    n = m.n_rovers
    if mode == "none":
        return ShapingFields(mode, np.zeros((h, w)), np.zeros((n + 1, h, w)), np.zeros((2 * h - 1, 2 * w - 1)))
    off_r, off_c = np.mgrid[-(h - 1): h, -(w - 1): w]
    off_q = np.hypot(off_r, off_c)
    large, small = m.grid == LARGE, m.grid == SMALL
    rl, rs = int(np.ceil(c.d_large)), int(np.ceil(c.d_small))
    if mode == "paper":
        static = (c.alpha_large * _sum_over_cells(large, lambda q: repulsive_gain(q, c.k_large, c.d_large), rl)
                  + c.alpha_small * _sum_over_cells(small, lambda q: repulsive_gain(q, c.k_small, c.d_small), rs))
        target = c.alpha_target * attractive_gain(_target_distances(m, geodesic=False), c.k_target, c.d_target)
        rover = c.alpha_rover * repulsive_gain(off_q, c.k_rover, c.d_rover)
    elif mode == "potential":
        static = -(c.alpha_large * _sum_over_cells(large, lambda q: repulsive_potential(q, c.k_large, c.d_large), rl)
                   + c.alpha_small * _sum_over_cells(small, lambda q: repulsive_potential(q, c.k_small, c.d_small), rs))
        target = -c.alpha_target * attractive_potential(_target_distances(m, geodesic=True), c.k_target, c.d_target)
        rover = -c.alpha_rover * repulsive_potential(off_q, c.k_rover, c.d_rover)
    else:
        raise ValueError(f"shaping={mode!r} is invalid: must be one of ('paper', 'potential', 'none')")
    rover[h - 1, w - 1] = 0.0  # offset (0, 0) never happens: two rovers never share a cell
    return ShapingFields(mode, static, target, rover)
