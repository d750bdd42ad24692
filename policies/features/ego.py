"""The egocentric belief observation: raw memory of what the fleet has seen, no planning.

The end-to-end policy's input. The coordinator receives every rover's vision,
so it can keep a belief map (terrain seen so far, unseen cells marked unknown) and per
rover visit counts; this module turns them into a crop centred on the rover whose turn
it is. Nothing here plans or measures routes: every value is a cell of a map the fleet
has seen, a position from Eq. 12, or a count — what to do with it is learned.

Channels of the (2R+1)x(2R+1) crop, R = EGO_RADIUS, centred on the acting rover:

* large, small, unknown, off_map: the belief map's terrain (a cell is one of them or free),
* visits: how often the acting rover stood on the cell in this task phase, min(k / 4, 2),
* rovers: the other rovers,
* target: the acting rover's current target cells (its mine, or the mixing zone once it
  carries); a target outside the crop is drawn at 0.5 where its straight line leaves it.

Then scalars: the target's offset (rows, cols, scaled by the map size) and its Manhattan
distance; flags carrying, on own mine, in zone, every material in the zone; the share of
rovers arrived; visits of the current cell; the rover's last action (one-hot). The layout
does not depend on the number of rovers, so one network can drive paper and paper3.

The `fleet` layout (the fleet policy's, for 2 to 64 rovers on maps of any size) adds scalars
that read the same on every map size: the unit direction to the target, its log distance,
the share of the zone's cells taken and the share of rovers carrying.

The `fleet-stall` layout adds two counts that never saturate, so a stand-off can be seen for as
long as it lasts (the visit count above stops growing after 8): the log of the acting rover's
visits of its cell in this phase, and the log of the decisions since any rover last changed cell.
A stationary policy whose input stops changing repeats its action for ever; with these counts a
wait that has gone on too long reads differently from one that has just begun.

Plain NumPy, vectorised over environments: the trainer calls it for 256 envs at once and
the coordinator for one, and neither needs a compiler (the fleet's coordinator stays small).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from worldsim.config import WorldConfig
from worldsim.observation import VISION_CHANNELS, centralized_layout, vision_side

EGO_RADIUS = 6
EGO_CHANNELS = ("large", "small", "unknown", "off_map", "visits", "rovers", "target")
EGO_SCALARS = ("target_dr", "target_dc", "target_dist", "carrying", "on_own_mine", "in_zone", "all_in_zone",
               "arrived_share", "visits_here") + tuple(f"last_action[{a}]" for a in range(7))
FLEET_SCALARS = ("target_dir_r", "target_dir_c", "target_log_dist", "zone_taken", "carrying_share")
STALL_SCALARS = ("visits_here_log", "fleet_still_log")
LAYOUT_SCALARS = {"ego": (), "fleet": FLEET_SCALARS, "fleet-stall": FLEET_SCALARS + STALL_SCALARS}
LAYOUTS = tuple(LAYOUT_SCALARS)
FLEET_LAYOUTS = ("fleet", "fleet-stall")  # the layouts of the fleet policy's network
STALL_SCALE = 0.2  # a count k enters as log1p(k) * STALL_SCALE (1 at k = 147)
VISIT_SCALE = 0.25  # visit count k enters as min(k * VISIT_SCALE, 2)
UNKNOWN, OFF_MAP = -1, 3  # belief values beside the terrain classes 0/1/2


def scalar_names(layout: str = "ego") -> tuple[str, ...]:
    if layout not in LAYOUTS:
        raise ValueError(f"layout={layout!r} is invalid: must be one of {LAYOUTS}")
    return EGO_SCALARS + LAYOUT_SCALARS[layout]


def ego_size(radius: int = EGO_RADIUS, layout: str = "ego") -> int:
    side = 2 * radius + 1
    return len(EGO_CHANNELS) * side * side + len(scalar_names(layout))


class LastActions:
    """Each env's last action per rover (both trackers' memory of what was done)."""

    last_action: np.ndarray  # (B, N) int64, -1: none yet
    _turn: slice  # the turn one-hot's slots in the Eq. 12 vector

    def record_actions(self, obs: np.ndarray, actions: np.ndarray) -> None:
        """Remember each env's action for its acting rover (call after choosing, before stepping)."""
        turns = np.argmax(obs[:, self._turn], axis=1)
        self.last_action[np.arange(len(actions)), turns] = actions


class _Fleet(NamedTuple):
    """The fleet's state in k Eq. 12 rows, decoded once for every part of the crop."""

    pos: np.ndarray  # (k, N, 2) the rovers' cells
    mines: np.ndarray  # (k, N, 2)
    blender: np.ndarray  # (k, 2)
    carrying: np.ndarray  # (k, N) bool
    i: np.ndarray  # (k,) the acting rover
    in_zone: np.ndarray  # (k, N) bool
    arrived: np.ndarray  # (k, N) bool: carrying and in the zone
    me: np.ndarray  # (k, 2) the acting rover's cell


class EgoTracker(LastActions):
    """Belief maps, visit counts and last actions of B environments, fed observations only,
    turned into egocentric crops (`features`)."""

    def __init__(self, cfg: WorldConfig, n_envs: int, radius: int = EGO_RADIUS, layout: str = "ego"):
        self.cfg, self.n_envs, self.radius, self.layout = cfg, n_envs, radius, layout
        self.n, self.s, self.h, self.w = cfg.n_rovers, vision_side(cfg), cfg.height, cfg.width
        lay = {name: sl for name, sl, _ in centralized_layout(cfg)}
        self._pos, self._blender, self._mines = lay["rover_pos"], lay["blender_pos"], lay["mine_pos"]
        self._carrying, self._turn = lay["carrying"], lay["turn"]
        assert self._pos.stop == self._blender.start and self._blender.stop == self._mines.start, "layout changed"
        self._scale = np.array([max(self.h - 1, 1), max(self.w - 1, 1)])
        self._vision = [lay[f"vision[{j}]"] for j in range(self.n)]
        self._s2 = self.s * self.s
        self._ch_terrain, self._ch_off = VISION_CHANNELS.index("terrain"), VISION_CHANNELS.index("off_map")
        self.pad = max(radius, self.s // 2)  # every crop and every window is a slice of the padded maps
        hp, wp = self.h + 2 * self.pad, self.w + 2 * self.pad
        self.obs_size = ego_size(radius, layout)
        self._zone_cells = (2 * cfg.zone_radius + 1) ** 2
        self._vision_start = np.array([sl.start for sl in self._vision], dtype=np.int64)
        self.belief = np.full((n_envs, hp, wp), OFF_MAP, dtype=np.int8)
        self.visits = np.zeros((n_envs, self.n, hp, wp), dtype=np.int16)
        self.phase = np.zeros((n_envs, self.n), dtype=np.int8)
        self.last_action = np.full((n_envs, self.n), -1, dtype=np.int64)
        self.folded_at = np.full((n_envs, self.n, 2), -1, dtype=np.int64)  # where each rover's window was last folded
        self.still = np.zeros(n_envs, dtype=np.int64)  # decisions since any rover last changed cell
        side = 2 * radius + 1
        self._grid = np.arange(side)
        self._win = np.arange(self.s) - self.s // 2
        z = cfg.zone_radius
        self._zone_off = np.stack(np.meshgrid(np.arange(-z, z + 1), np.arange(-z, z + 1), indexing="ij"), -1).reshape(-1, 2)
        self.reset()

    def reset(self, env_ids: np.ndarray | None = None) -> None:
        ids = slice(None) if env_ids is None else env_ids
        p = self.pad
        self.belief[ids] = OFF_MAP
        self.belief[ids, p:p + self.h, p:p + self.w] = UNKNOWN
        self.visits[ids] = 0
        self.phase[ids] = 0
        self.last_action[ids] = -1
        self.folded_at[ids] = -1
        self.still[ids] = 0

    def features(self, obs: np.ndarray, env_ids: np.ndarray | None = None) -> np.ndarray:
        """(len(obs), obs_size) float32. Row k of `obs` belongs to env env_ids[k] (default: all
        envs in order; ids distinct); each call folds these observations into those envs'
        beliefs and counts one visit of the acting rover."""
        b = np.arange(obs.shape[0]) if env_ids is None else np.asarray(env_ids, dtype=np.int64)
        if len(b) == 1:
            return self._features_one(obs[0], int(b[0]))[None]
        f = self._decode(obs)
        self._fold(obs, b, f)
        return self._crops(b, f)

    def _crops(self, b: np.ndarray, f: _Fleet) -> np.ndarray:
        k, side = len(b), 2 * self.radius + 1
        area = side * side
        out = np.zeros((k, self.obs_size), dtype=np.float32)
        grid = out[:, :7 * area].reshape(k, 7, side, side)
        self._draw_memory(b, f, grid)
        d = self._draw_target(f, grid)
        self._scalars(b, f, d, out[:, 7 * area:])
        return out

    def _decode(self, obs: np.ndarray) -> _Fleet:
        """The fleet's state in each Eq. 12 row, as cells and flags."""
        k, n, scale = obs.shape[0], self.n, self._scale
        pos = np.rint(obs[:, self._pos].reshape(k, n, 2) * scale).astype(np.int64)
        mines = np.rint(obs[:, self._mines].reshape(k, n, 2) * scale).astype(np.int64)
        blender = np.rint(obs[:, self._blender] * scale).astype(np.int64)
        carrying = obs[:, self._carrying] > 0.5
        i = np.argmax(obs[:, self._turn], axis=1)
        in_zone = (np.abs(pos - blender[:, None]) <= self.cfg.zone_radius).all(axis=2)
        return _Fleet(pos, mines, blender, carrying, i, in_zone, carrying & in_zone, pos[np.arange(k), i])

    def _fold(self, obs: np.ndarray, b: np.ndarray, f: _Fleet) -> None:
        """Every rover's window into the belief (on-map cells only); visit counts restart for a rover
        whose task phase changed; one visit of the acting rover."""
        self._count_still(b, f.pos)
        self._fold_windows(obs, b, f.pos)
        self._new_phases(b, f)
        self.visits[b, f.i, f.me[:, 0] + self.pad, f.me[:, 1] + self.pad] += 1

    def _count_still(self, b: np.ndarray, pos: np.ndarray) -> None:
        """One more decision without a move in each env of `b`, or none since one (call before folding)."""
        moved = (pos != self.folded_at[b]).any((1, 2))
        self.still[b] = np.where(moved, 0, self.still[b] + 1)

    def _new_phases(self, b: np.ndarray, f: _Fleet) -> None:
        """Visit counts restart for a rover whose task phase changed."""
        phase = f.carrying.astype(np.int8) + f.arrived
        changed = phase != self.phase[b]
        if changed.any():
            eb, ej = np.nonzero(changed)
            self.visits[b[eb], ej] = 0
            self.phase[b] = phase

    def features_all(self, obs: np.ndarray, env: int = 0) -> np.ndarray:
        """(N, obs_size): the crop of every rover of env `env` as if it were acting, from one Eq. 12 row,
        each counting its visit: the features of a whole round at once (its decisions batched), where
        each rover's own cell is the one it decides from (only the rover itself moves it)."""
        f = self.fold_round(obs, env)
        n = self.n
        rep = lambda a: np.repeat(a, n, axis=0)
        fa = _Fleet(rep(f.pos), rep(f.mines), rep(f.blender), rep(f.carrying), np.arange(n), rep(f.in_zone),
                    rep(f.arrived), f.pos[0])
        return self._crops(np.full(n, env), fa)

    def fold_round(self, obs: np.ndarray, env: int = 0) -> _Fleet:
        """What `features_all` does to the memory (the windows folded, every rover's visit counted),
        without the crops: on board, a round another rover planned. Returns the decoded row."""
        o = obs.reshape(1, -1)
        b = np.array([env])
        f = self._decode(o)
        self._count_still(b, f.pos)
        self._fold_windows(o, b, f.pos)
        self._new_phases(b, f)
        pos, p = f.pos[0], self.pad
        self.visits[env, np.arange(self.n), pos[:, 0] + p, pos[:, 1] + p] += 1
        return f

    def _fold_windows(self, obs: np.ndarray, b: np.ndarray, pos: np.ndarray) -> None:
        """The terrain windows of the rovers that moved since their last fold (a window of an unmoved
        rover shows the same terrain again), on-map cells only, all (env, rover) pairs at once."""
        p, s = self.pad, self.s
        er, ej = np.nonzero((pos != self.folded_at[b]).any(2))
        if not len(er):
            return
        self.folded_at[b[er], ej] = pos[er, ej]
        cols = self._vision_start[ej][:, None] + np.arange(len(VISION_CHANNELS) * self._s2)[None]
        v = obs[er[:, None], cols].reshape(len(er), len(VISION_CHANNELS), s, s)
        on = v[:, self._ch_off] < 0.5
        rr = (pos[er, ej, 0, None, None] + p) + self._win[None, :, None]
        cc = (pos[er, ej, 1, None, None] + p) + self._win[None, None, :]
        bb = np.broadcast_to(b[er][:, None, None], on.shape)
        self.belief[bb[on], np.broadcast_to(rr, on.shape)[on], np.broadcast_to(cc, on.shape)[on]] = \
            np.rint(v[:, self._ch_terrain][on] * 2.0).astype(np.int8)

    def _draw_memory(self, b: np.ndarray, f: _Fleet, grid: np.ndarray) -> None:
        """The crop's channels large, small, unknown, off_map, visits and rovers."""
        p, R, i, me = self.pad, self.radius, f.i, f.me
        side = 2 * R + 1
        cr = (me[:, 0] + p - R)[:, None, None] + self._grid[None, :, None]
        cc = (me[:, 1] + p - R)[:, None, None] + self._grid[None, None, :]
        crop = self.belief[b[:, None, None], cr, cc]
        grid[:, 0] = crop == 2
        grid[:, 1] = crop == 1
        grid[:, 2] = crop == UNKNOWN
        grid[:, 3] = crop == OFF_MAP
        grid[:, 4] = np.minimum(self.visits[b[:, None, None], i[:, None, None], cr, cc] * VISIT_SCALE, 2.0)
        rel = f.pos - me[:, None] + R  # (k, n, 2)
        shown = (rel >= 0).all(2) & (rel < side).all(2) & (np.arange(self.n)[None] != i[:, None])
        er, ej = np.nonzero(shown)
        grid[er, 5, rel[er, ej, 0], rel[er, ej, 1]] = 1.0

    def _draw_target(self, f: _Fleet, grid: np.ndarray) -> np.ndarray:
        """The target channel: the acting rover's mine, or the zone once it carries, or the edge
        cell toward it when none of it is in the crop. Returns the offset to the target (k, 2)."""
        R, me = self.radius, f.me
        side, rows = 2 * R + 1, np.arange(len(me))
        carrying = f.carrying[rows, f.i]
        target = np.where(carrying[:, None], f.blender, f.mines[rows, f.i])
        offs = np.where(carrying[:, None, None], self._zone_off[None], 0)  # (k, cells, 2); the mine: 0 offset
        cells = target[:, None] + offs
        rel = cells - me[:, None] + R
        drawn = ((rel >= 0).all(2) & (rel < side).all(2) & (cells >= 0).all(2) & (cells[..., 0] < self.h)
                 & (cells[..., 1] < self.w))
        er, ec = np.nonzero(drawn)
        grid[er, 6, rel[er, ec, 0], rel[er, ec, 1]] = 1.0
        d = target - me
        far = np.flatnonzero(~drawn.any(1))
        if len(far):  # where the straight line to the target leaves the crop
            m = np.abs(d[far]).max(1, keepdims=True)
            edge = R + np.rint(d[far] * R / m).astype(np.int64)
            grid[far, 6, edge[:, 0], edge[:, 1]] = 0.5
        return d

    def _scalars(self, b: np.ndarray, f: _Fleet, d: np.ndarray, sc: np.ndarray) -> None:
        """The slots of EGO_SCALARS, `d` the offset to the target."""
        h, w, p, i, me = self.h, self.w, self.pad, f.i, f.me
        rows = np.arange(len(b))
        sc[:, 0] = d[:, 0] / h
        sc[:, 1] = d[:, 1] / w
        sc[:, 2] = np.abs(d).sum(1) / (h + w)
        sc[:, 3] = f.carrying[rows, i]
        sc[:, 4] = (me == f.mines[rows, i]).all(1)
        sc[:, 5] = f.in_zone[rows, i]
        sc[:, 6] = (f.carrying & f.in_zone).all(1)
        sc[:, 7] = f.arrived.sum(1) / self.n
        sc[:, 8] = np.minimum(self.visits[b, i, me[:, 0] + p, me[:, 1] + p] * VISIT_SCALE, 2.0)
        la = self.last_action[b, i]
        acted = np.flatnonzero(la >= 0)
        sc[acted, 9 + la[acted]] = 1.0
        if self.layout in FLEET_LAYOUTS:
            dist = np.abs(d).sum(1)
            sc[:, 16:18] = d / np.maximum(dist, 1)[:, None]
            sc[:, 18] = np.log1p(dist) / 5.0
            sc[:, 19] = f.in_zone.sum(1) / self._zone_cells
            sc[:, 20] = f.carrying.sum(1) / self.n
        if self.layout == "fleet-stall":
            sc[:, 21] = np.log1p(self.visits[b, i, me[:, 0] + p, me[:, 1] + p].astype(np.float64)) * STALL_SCALE
            sc[:, 22] = np.log1p(self.still[b]) * STALL_SCALE

    def _features_one(self, o: np.ndarray, b: int) -> np.ndarray:
        """`features` for one row, with slices instead of fancy indexing: the coordinator's
        per-decision path (tests/test_ego.py checks it equals the vectorised one)."""
        n, h, w, p, R, s = self.n, self.h, self.w, self.pad, self.radius, self.s
        pairs = np.rint(o[self._pos.start:self._mines.stop].reshape(-1, 2) * self._scale).astype(np.int64).tolist()
        pos, (br, bc), mines = [tuple(q) for q in pairs[:n]], pairs[n], [tuple(q) for q in pairs[n + 1:]]
        carrying = (o[self._carrying] > 0.5).tolist()
        i = int(np.argmax(o[self._turn]))
        z = self.cfg.zone_radius
        in_zone = [abs(r - br) <= z and abs(c - bc) <= z for r, c in pos]
        s2, half = self._s2, s // 2
        folded = self.folded_at[b].tolist()
        moved = False
        for j in range(n):
            if list(pos[j]) != folded[j]:
                moved = True
                self.folded_at[b, j] = pos[j]
                v = o[self._vision[j]]
                terrain = v[self._ch_terrain * s2:(self._ch_terrain + 1) * s2].reshape(s, s)
                off = v[self._ch_off * s2:(self._ch_off + 1) * s2].reshape(s, s)
                r0, c0 = pos[j][0] + p - half, pos[j][1] + p - half
                np.copyto(self.belief[b, r0:r0 + s, c0:c0 + s], np.rint(terrain * 2.0).astype(np.int8), where=off < 0.5)
            ph = int(carrying[j]) + int(carrying[j] and in_zone[j])
            if ph != self.phase[b, j]:
                self.visits[b, j] = 0
                self.phase[b, j] = ph
        self.still[b] = 0 if moved else self.still[b] + 1
        mr, mc = pos[i]
        self.visits[b, i, mr + p, mc + p] += 1

        side = 2 * R + 1
        area = side * side
        out = np.zeros(self.obs_size, dtype=np.float32)
        grid = out[:7 * area].reshape(7, side, side)
        crop = self.belief[b, mr + p - R:mr + p + R + 1, mc + p - R:mc + p + R + 1]
        np.equal(crop, 2, out=grid[0], casting="unsafe")
        np.equal(crop, 1, out=grid[1], casting="unsafe")
        np.equal(crop, UNKNOWN, out=grid[2], casting="unsafe")
        np.equal(crop, OFF_MAP, out=grid[3], casting="unsafe")
        np.minimum(self.visits[b, i, mr + p - R:mr + p + R + 1, mc + p - R:mc + p + R + 1] * VISIT_SCALE, 2.0,
                   out=grid[4], casting="unsafe")
        for j in range(n):
            a, c = pos[j][0] - mr + R, pos[j][1] - mc + R
            if j != i and 0 <= a < side and 0 <= c < side:
                grid[5, a, c] = 1.0
        tr, tc, tz = (br, bc, z) if carrying[i] else (mines[i][0], mines[i][1], 0)
        drawn = False
        for r in range(tr - tz, tr + tz + 1):
            for q in range(tc - tz, tc + tz + 1):
                a, c = r - mr + R, q - mc + R
                if 0 <= a < side and 0 <= c < side and 0 <= r < h and 0 <= q < w:
                    grid[6, a, c] = 1.0
                    drawn = True
        dr, dc = tr - mr, tc - mc
        if not drawn:
            m = max(abs(dr), abs(dc))
            grid[6, R + int(np.rint(dr * R / m)), R + int(np.rint(dc * R / m))] = 0.5
        sc = out[7 * area:]
        arrived = sum(1 for j in range(n) if carrying[j] and in_zone[j])
        la = int(self.last_action[b, i])
        sc[:9] = (dr / h, dc / w, (abs(dr) + abs(dc)) / (h + w), carrying[i], (mr, mc) == mines[i], in_zone[i],
                  arrived == n, arrived / n, min(int(self.visits[b, i, mr + p, mc + p]) * VISIT_SCALE, 2.0))
        if la >= 0:
            sc[9 + la] = 1.0
        if self.layout in FLEET_LAYOUTS:
            dist = abs(dr) + abs(dc)
            sc[16:21] = (dr / max(dist, 1), dc / max(dist, 1), np.log1p(dist) / 5.0, sum(in_zone) / self._zone_cells,
                         sum(carrying) / n)
        if self.layout == "fleet-stall":
            sc[21:] = (np.log1p(int(self.visits[b, i, mr + p, mc + p])) * STALL_SCALE,
                       np.log1p(int(self.still[b])) * STALL_SCALE)
        return out
