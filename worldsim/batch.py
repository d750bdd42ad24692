"""The batch engine: thousands of worlds stepped at once in NumPy, for training (SPEC §7).

`BatchWorld` applies exactly the rules of `engine.World` (tests/test_engines_agree.py holds
the two to each other bit for bit: states, float64 rewards, float32 observations, metrics),
vectorised over environments instead of looped:

* A `MapPool` precomputes everything static per map once — padded terrain layers, the
  shaping tables of `apf.shaping_fields`, the near-large field, the zone mask, starts, mines,
  the blender, and every cell's flat vision window — and environments only index into it.
* Cells are flat indices into the map padded by one ring of off-map cells, so a move is one
  addition and "off the map or into a large obstacle" is one lookup.
* Only the acting rover moves in a decision, so the observation is a cached (B, D) buffer
  updated in place: the mover's vision block, its marks in the other rovers' windows, its
  position slot, the carrying flag and the turn — never rebuilt whole.
* Episodes reset automatically on done, onto a map drawn by a seeded RNG or taken from a
  schedule; `step` returns the finished episodes' metrics (EpisodeMetrics fields) in `info`.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from . import apf
from .config import WorldConfig
from .engine import N_ACTIONS, Action, Event, InvalidActionError, near_large_field
from .maps import LARGE, SMALL, Map, generate
from .metrics import FIELDS, EpisodeMetrics
from .observation import (CH_OWN_MINE, CH_ROVERS, CH_TERRAIN, TERRAIN_SCALE, VISION_CHANNELS, centralized_layout,
                          centralized_size, observation_template, scaled_coordinates, window_layers)

N_EVENTS = len(Event)
_WAIT, _COLLECT, _MIX = int(Action.WAIT), int(Action.COLLECT), int(Action.MIX)  # plain ints: numpy compares faster
# the fields no event counts, besides success (the step's mix) and decisions (`t`): each one a (B,) array `_<name>`
_HELD = tuple(m for m in FIELDS if not m.events and m.name not in ("success", "decisions"))


def _event_table() -> np.ndarray:
    """Event of every (action, target passable, target occupied, target small, collect/mix valid) key."""
    table = np.zeros(N_ACTIONS * 16, dtype=np.int64)
    for a in range(N_ACTIONS):
        for ok in (0, 1):
            for occupied in (0, 1):
                for small in (0, 1):
                    for valid in (0, 1):
                        if a < Action.WAIT:
                            ev = (Event.BLOCKED if not ok else Event.CRASH if occupied
                                  else Event.MOVED_SMALL if small else Event.MOVED)
                        elif a == Action.WAIT:
                            ev = Event.WAITED
                        elif a == Action.COLLECT:
                            ev = Event.COLLECTED if valid else Event.INVALID
                        else:
                            ev = Event.MIXED if valid else Event.INVALID
                        table[a * 16 + ok * 8 + occupied * 4 + small * 2 + valid] = ev
    return table


EVENT_OF_KEY = _event_table()


def _padded(a: np.ndarray, fill: bool | float = 0) -> np.ndarray:
    """(..., H, W) -> (..., (H+2)(W+2)): one ring of `fill` around the map, the cells flattened."""
    return np.pad(a, [(0, 0)] * (a.ndim - 2) + [(1, 1), (1, 1)], constant_values=fill).reshape(a.shape[:-2] + (-1,))


@dataclass(frozen=True, eq=False)
class MapPool:
    """Maps of one configuration with their static tables stacked: (M, ...) arrays.

    Rule cells are flat indices into the map padded by one off-map ring, P = (H+2)(W+2):
    cell (r, c) is (r+1)(W+2) + c+1. `windows[m*H*W + r*W + c]` is the flat vision block of a
    rover at (r, c) on map m with the per-rover channels (rovers, own mine) left 0; at
    5(2n+1)^2 float32 per cell (0.65 MB per 20x20 map) it is the pool's main memory cost.
    """

    cfg: WorldConfig
    maps: tuple[Map, ...]
    passable: np.ndarray  # (M, P) bool: on the map and not a large obstacle
    small: np.ndarray  # (M, P) bool
    zone: np.ndarray  # (M, P) bool
    near_large: np.ndarray  # (M, P) bool
    static: np.ndarray  # (M, P) float64: fields.static
    target: np.ndarray  # (M, N+1, P) float64: fields.target
    rover: np.ndarray  # (M, (2H-1)(2W-1)) float64: fields.rover
    starts: np.ndarray  # (M, N, 2) int64
    mines: np.ndarray  # (M, N, 2) int64
    mine_cells: np.ndarray  # (M, N) int64 padded cells
    windows: np.ndarray  # (M*H*W, 5(2n+1)^2) float32
    templates: np.ndarray  # (M, D) float32: observations with the blender and mine slots filled

    @classmethod
    def from_maps(cls, cfg: WorldConfig, maps: Sequence[Map]) -> "MapPool":
        if not maps:
            raise ValueError("a map pool needs at least one map")
        h, w, n, radius = cfg.height, cfg.width, cfg.n_rovers, cfg.vision_radius
        s = 2 * radius + 1
        cols: dict[str, list[np.ndarray]] = {k: [] for k in ("passable", "small", "zone", "near_large", "static",
                                                             "target", "rover", "windows", "templates")}
        for k, m in enumerate(maps):
            if m.n_rovers != n or m.shape != (h, w):
                raise ValueError(f"map {k} has {m.n_rovers} rovers on {m.shape}; config wants {n} on {(h, w)}")
            f = apf.shaping_fields(m, cfg.shaping)
            cols["passable"].append(_padded(m.grid != LARGE, False))
            cols["small"].append(_padded(m.grid == SMALL, False))
            cols["zone"].append(_padded(m.zone_mask(), False))
            cols["near_large"].append(_padded(near_large_field(m.grid), False))
            cols["static"].append(_padded(f.static))
            cols["target"].append(_padded(f.target))
            cols["rover"].append(f.rover.reshape(-1))
            layers = window_layers(m.grid, m.blender, radius)
            win = np.lib.stride_tricks.sliding_window_view(layers, (s, s), axis=(1, 2))  # (5, H, W, s, s)
            cols["windows"].append(win.transpose(1, 2, 0, 3, 4).reshape(h * w, -1))
            cols["templates"].append(observation_template(cfg, m.blender, m.mines))
        stacked = {k: np.ascontiguousarray(np.stack(v)) for k, v in cols.items()}
        stacked["windows"] = stacked["windows"].reshape(len(maps) * h * w, -1)
        mines = np.stack([m.mines for m in maps]).astype(np.int64)
        return cls(cfg=cfg, maps=tuple(maps), starts=np.stack([m.starts for m in maps]).astype(np.int64), mines=mines,
                   mine_cells=(mines[..., 0] + 1) * (w + 2) + mines[..., 1] + 1, **stacked)

    @classmethod
    def generate(cls, cfg: WorldConfig, seeds: Sequence[int]) -> "MapPool":
        """The pool of the maps of (cfg, seed) for each seed, in order."""
        return cls.from_maps(cfg, [generate(cfg, int(sd)) for sd in seeds])

    def __len__(self) -> int:
        return len(self.maps)


def _in_window(dr: np.ndarray, dc: np.ndarray, side: int) -> np.ndarray:
    """0 <= dr < side and 0 <= dc < side, as one unsigned compare each (negative ints wrap to huge)."""
    return (dr.view(np.uint64) < side) & (dc.view(np.uint64) < side)


def episode_metrics(finished: dict[str, np.ndarray]) -> list[EpisodeMetrics]:
    """info["metrics"] of `BatchWorld.step` as one EpisodeMetrics per finished episode."""
    k = len(finished["success"])
    return [EpisodeMetrics(**{m.name: finished[m.name][j].item() for m in FIELDS}) for j in range(k)]


class BatchWorld:
    """`n_envs` worlds on maps of `pool`, stepped together; one decision per env per `step`.

    State arrays, updated in place (read them, do not write them): `positions` (B, N, 2) int64,
    `carrying`, `arrived` (B, N) bool, `turn`, `t`, `map_ids` (B,) int64.
    """

    def __init__(self, pool: MapPool, n_envs: int, seed: int = 0, schedule: Sequence[int] | None = None):
        """Maps for resets come from `schedule` in order (cycling) if given, else drawn by a PCG64 RNG of `seed`."""
        if n_envs < 1:
            raise ValueError(f"n_envs={n_envs!r} is invalid: must be >= 1")
        cfg = pool.cfg
        if cfg.task != "blend":
            raise ValueError(f"the batch engine plays the blend task only, not task={cfg.task!r}: use worldsim.engine.World")
        self.pool, self.cfg, self.n_envs = pool, cfg, n_envs
        b, n, h, w = n_envs, cfg.n_rovers, cfg.height, cfg.width
        self._rng = np.random.default_rng(seed)
        self._schedule = None if schedule is None else np.asarray(schedule, dtype=np.int64)
        if self._schedule is not None and (self._schedule.size == 0 or self._schedule.min() < 0
                                           or self._schedule.max() >= len(pool)):
            raise ValueError(f"schedule must be a non-empty sequence of map ids in [0, {len(pool)})")
        self._next = 0
        self._ar = np.arange(b)
        self._p = (h + 2) * (w + 2)
        self._delta_cell = np.array([-(w + 2), w + 2, -1, 1, 0, 0, 0], dtype=np.int64)
        self._delta_row, self._delta_col = np.array([-1, 1, 0, 0, 0, 0, 0]), np.array([0, 0, -1, 1, 0, 0, 0])
        rw = cfg.rewards
        reward_of = {Event.MOVED: rw.move_free, Event.MOVED_SMALL: rw.move_small, Event.BLOCKED: rw.blocked,
                     Event.CRASH: rw.crash, Event.WAITED: rw.wait, Event.COLLECTED: rw.collect,
                     Event.INVALID: rw.invalid, Event.MIXED: rw.mix}
        self._reward_of_event = np.array([reward_of[Event(e)] for e in range(N_EVENTS)], dtype=np.float64)
        # observation layout
        radius = cfg.vision_radius
        s = 2 * radius + 1
        self._s, self._v = s, len(VISION_CHANNELS) * s * s
        lay = {name: sl for name, sl, _ in centralized_layout(cfg)}
        self._d = centralized_size(cfg)
        self._o_pos, self._o_carry, self._o_turn = lay["rover_pos"].start, lay["carrying"].start, lay["turn"].start
        coords = scaled_coordinates((h, w))
        self._row_val, self._col_val = coords[:, 0].copy(), coords[:, 1].copy()
        # state
        self.positions = np.zeros((b, n, 2), dtype=np.int64)
        self.carrying = np.zeros((b, n), dtype=bool)
        self.arrived = np.zeros((b, n), dtype=bool)
        self.turn = np.zeros(b, dtype=np.int64)
        self.t = np.zeros(b, dtype=np.int64)
        self.map_ids = np.zeros(b, dtype=np.int64)
        self._cells = np.zeros((b, n), dtype=np.int64)  # padded cells of the rovers
        self._occupied = np.zeros((b, self._p), dtype=bool)
        self._in_zone = np.zeros(b, dtype=np.int64)  # rovers standing in the zone
        self._n_carrying = np.zeros(b, dtype=np.int64)
        self._n_arrived = np.zeros(b, dtype=np.int64)
        self._phi = np.zeros(b, dtype=np.float64)  # Phi(s) of the current state (potential mode)
        # metrics of the running episodes
        self._events = np.zeros((b, N_EVENTS), dtype=np.int64)
        for m in _HELD:
            setattr(self, f"_{m.name}", np.full(b, m.default, np.float64 if isinstance(m.default, float) else np.int64))
        self._obs = np.zeros((b, self._d), dtype=np.float32)
        self._bind_views()
        # per-env offsets into the flat views, so that every lookup is one 1-D gather
        self._obs_rows = self._ar * self._d
        self._ar_n, self._ar_p, self._ar_events = self._ar * n, self._ar * self._p, self._ar * N_EVENTS
        self._zone_flat, self._passable_flat, self._small_flat = (pool.zone.reshape(-1), pool.passable.reshape(-1),
                                                                  pool.small.reshape(-1))
        self._near_flat, self._static_flat, self._target_flat = (pool.near_large.reshape(-1), pool.static.reshape(-1),
                                                                 pool.target.reshape(-1))
        self._rover_flat, self._mine_cells_flat = pool.rover.reshape(-1), pool.mine_cells.reshape(-1)
        self._windows = pool.windows
        self._mine_rows, self._mine_cols = pool.mines[..., 0].reshape(-1), pool.mines[..., 1].reshape(-1)
        self._map_cell = np.zeros(b, dtype=np.int64)  # map_ids * P: into (M, P) tables
        self._map_target = np.zeros(b, dtype=np.int64)  # map_ids * (N+1) * P: into target
        self._map_rover = np.zeros(b, dtype=np.int64)  # map_ids * (2H-1)(2W-1): into rover
        self._map_rovers = np.zeros(b, dtype=np.int64)  # map_ids * N: into (M, N) tables
        self._map_window = np.zeros(b, dtype=np.int64)  # map_ids * H * W: into windows
        self._empty_info = {"env_ids": np.zeros(0, np.int64), "map_ids": np.zeros(0, np.int64),
                            "metrics": self._metrics(np.zeros(0, np.int64)),
                            "final_obs": np.zeros((0, self._d), np.float32)}
        self.reset()

    _VIEWS = ("_blocks", "_obs_view", "_obs_flat", "_cells_flat", "_positions_flat", "_carrying_flat",
              "_arrived_flat", "_occupied_flat", "_events_flat")

    def _bind_views(self) -> None:
        """Views into the state arrays; the step writes through them."""
        b, n = self.n_envs, self.cfg.n_rovers
        self._blocks = self._obs[:, : n * self._v].reshape(b, n, self._v)  # vision block of (env, rover)
        self._obs_view = self._obs.view()
        self._obs_view.flags.writeable = False
        self._obs_flat, self._cells_flat, self._positions_flat = (self._obs.reshape(-1), self._cells.reshape(-1),
                                                                  self.positions.reshape(-1))
        self._carrying_flat, self._arrived_flat = self.carrying.reshape(-1), self.arrived.reshape(-1)
        self._occupied_flat, self._events_flat = self._occupied.reshape(-1), self._events.reshape(-1)

    def __getstate__(self) -> dict:
        """Copies and pickles carry the arrays, not the views (a copied view would no longer write through)."""
        return {k: v for k, v in self.__dict__.items() if k not in self._VIEWS}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._bind_views()

    # ---- maps and resets ---------------------------------------------------------------
    def _draw_maps(self, k: int) -> np.ndarray:
        if self._schedule is None:
            return self._rng.integers(len(self.pool), size=k)
        ids = self._schedule[(self._next + np.arange(k)) % self._schedule.size]
        self._next = (self._next + k) % self._schedule.size
        return ids

    def reset(self, env_ids: Sequence[int] | np.ndarray | None = None,
              map_ids: Sequence[int] | np.ndarray | None = None) -> None:
        """Start new episodes in `env_ids` (all by default) on `map_ids` (drawn by default)."""
        envs = self._ar if env_ids is None else np.asarray(env_ids, dtype=np.int64).reshape(-1)
        if map_ids is None:
            maps = self._draw_maps(len(envs))
        else:
            maps = np.asarray(map_ids, dtype=np.int64).reshape(-1)
            if maps.shape != envs.shape or (maps.size and (maps.min() < 0 or maps.max() >= len(self.pool))):
                raise ValueError(f"map_ids must hold one map id in [0, {len(self.pool)}) per env id")
        if envs.size and (envs.min() < 0 or envs.max() >= self.n_envs or np.unique(envs).size != envs.size):
            raise ValueError(f"env_ids must be distinct env ids in [0, {self.n_envs})")
        self._reset_envs(envs, maps)

    def _reset_envs(self, envs: np.ndarray, maps: np.ndarray) -> None:
        pool, w, n = self.pool, self.cfg.width, self.cfg.n_rovers
        self.map_ids[envs] = maps
        self._map_cell[envs] = maps * self._p
        self._map_target[envs] = maps * (n + 1) * self._p
        self._map_rover[envs] = maps * pool.rover.shape[1]
        self._map_rovers[envs] = maps * n
        self._map_window[envs] = maps * self.cfg.height * w
        self.positions[envs] = pool.starts[maps]
        cells = (pool.starts[maps, :, 0] + 1) * (w + 2) + pool.starts[maps, :, 1] + 1
        self._cells[envs] = cells
        self._occupied[envs] = False
        self._occupied[envs[:, None], cells] = True
        self._in_zone[envs] = pool.zone[maps[:, None], cells].sum(axis=1)
        for a in (self.carrying, self.arrived):
            a[envs] = False
        for a in (self.turn, self.t, self._n_carrying, self._n_arrived, self._events):
            a[envs] = 0
        for m in _HELD:
            getattr(self, f"_{m.name}")[envs] = m.default
        if self.cfg.shaping == "potential":
            self._phi[envs] = self._potential(envs)
        self._write_obs(envs)

    # ---- rules -------------------------------------------------------------------------
    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
        """Apply each env's action for the rover whose turn it is.

        Returns (rewards (B,) float64, terminated (B,) bool, truncated (B,) bool, info). Envs
        that finished are reset already (the returned observation is the new episode's);
        info holds "env_ids" of the finished envs, their "map_ids", "metrics" (EpisodeMetrics
        fields as arrays, see `episode_metrics`) and "final_obs" (their last observation).
        """
        a = self._checked(actions)
        n = self.cfg.n_rovers
        i = self.turn.copy()
        acting = self._ar_n + i  # flat (env, rover) index of the acting rover
        cur = self._cells_flat[acting]
        tgt = cur + self._delta_cell[a]
        carrying = self._carrying_flat[acting]
        moved, collect_ok, terminated, task = self._resolve(a, i, acting, cur, tgt, carrying)
        new, zone_new, mv, mover, dr, dc = self._move(a, acting, cur, tgt, moved)
        carry_after = carrying | collect_ok
        self._carrying_flat[acting] = carry_after
        self._n_carrying += collect_ok
        task = self._arrive(acting, carry_after, zone_new, task)
        self._near_large += self._near_flat[self._map_cell + new]
        reward = self._shaped(task, terminated, i, new, carry_after, zone_new)
        self.t += 1
        self._task_reward += task
        self._total_reward += reward
        truncated = ~terminated & (self.t >= self.cfg.max_decisions)
        np.copyto(self.turn, np.where(i == n - 1, 0, i + 1))
        self._update_obs(mv, collect_ok, i, self._positions_flat[mover], self._positions_flat[mover + 1], dr, dc)
        return reward, terminated, truncated, self._end_episodes(terminated, truncated)

    def _checked(self, actions: np.ndarray) -> np.ndarray:
        """`actions` as int64, or InvalidActionError naming the first bad ones."""
        a = np.asarray(actions)
        if a.shape != (self.n_envs,) or a.dtype.kind not in "iu":
            raise InvalidActionError(f"actions must be an integer array of shape ({self.n_envs},), "
                                     f"got {a.dtype} {a.shape}")
        if a.min() < 0 or a.max() >= N_ACTIONS:
            bad = np.flatnonzero((a < 0) | (a >= N_ACTIONS))
            raise InvalidActionError(f"actions {a[bad[:5]].tolist()} of envs {bad[:5].tolist()} are invalid: "
                                     f"must be integers in [0, {N_ACTIONS}) "
                                     f"({', '.join(x.name.lower() for x in Action)})")
        return a.astype(np.int64, copy=False)

    def _resolve(self, a: np.ndarray, i: np.ndarray, acting: np.ndarray, cur: np.ndarray, tgt: np.ndarray,
                 carrying: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """What each action does, before anything changes: (moved, collected, mixed, task reward);
        the event is counted."""
        n, map_cell = self.cfg.n_rovers, self._map_cell
        ok = self._passable_flat[map_cell + tgt]  # the zone is never full for an entering rover (N_rb >= N)
        occupied = self._occupied_flat[self._ar_p + tgt]
        small = self._small_flat[map_cell + tgt]
        collect_ok = (a == _COLLECT) & ~carrying & (cur == self._mine_cells_flat[self._map_rovers + i])
        mix_ok = (a == _MIX) & (self._n_carrying == n) & (self._in_zone == n)
        event = EVENT_OF_KEY[a * 16 + ok * 8 + occupied * 4 + small * 2 + (collect_ok | mix_ok)]
        self._events_flat[self._ar_events + event] += 1
        return (a < _WAIT) & ok & ~occupied, collect_ok, mix_ok, self._reward_of_event[event]

    def _move(self, a: np.ndarray, acting: np.ndarray, cur: np.ndarray, tgt: np.ndarray,
              moved: np.ndarray) -> tuple[np.ndarray, ...]:
        """Move the acting rovers that can: their cells, the occupancy, positions, zone counts.

        Returns (new cell, in zone after) per env, and for the movers (the envs mv): their
        flat row slots in `positions` and their step (dr, dc).
        """
        map_cell = self._map_cell
        zone_cur = self._zone_flat[map_cell + cur]
        new = np.where(moved, tgt, cur)
        self._cells_flat[acting] = new
        self._occupied_flat[self._ar_p + cur] = False
        self._occupied_flat[self._ar_p + new] = True
        mv = np.flatnonzero(moved)
        mover, dr, dc = 2 * acting[mv], self._delta_row[a[mv]], self._delta_col[a[mv]]
        self._positions_flat[mover] += dr
        self._positions_flat[mover + 1] += dc
        zone_new = np.where(moved, self._zone_flat[map_cell + tgt], zone_cur)
        self._in_zone += zone_new.astype(np.int64) - zone_cur
        return new, zone_new, mv, mover, dr, dc

    def _arrive(self, acting: np.ndarray, carrying: np.ndarray, in_zone: np.ndarray, task: np.ndarray) -> np.ndarray:
        """Rovers entering the zone with their material for the first time: marked, timed, rewarded."""
        entered = carrying & ~self._arrived_flat[acting] & in_zone
        if not entered.any():
            return task
        n = self.cfg.n_rovers
        self._arrived_flat[acting] |= entered
        self._n_arrived += entered
        self._first_arrival = np.where(entered & (self._first_arrival < 0), self.t, self._first_arrival)
        self._last_arrival = np.where(entered & (self._n_arrived == n), self.t, self._last_arrival)
        return np.where(entered, task + self.cfg.rewards.enter_zone, task)

    def _shaped(self, task: np.ndarray, terminated: np.ndarray, i: np.ndarray, new: np.ndarray, carrying: np.ndarray,
                in_zone: np.ndarray) -> np.ndarray:
        """The task reward plus the shaping term of the configured mode."""
        cfg = self.cfg
        if cfg.shaping == "paper":
            return task + self._heuristic(i, new, carrying, in_zone)
        if cfg.shaping == "potential":
            phi = self._potential(self._ar)
            reward = task + (cfg.shaping_gamma * np.where(terminated, 0.0, phi) - self._phi)
            self._phi = phi
            return reward
        return task + 0.0  # World adds its 0.0 shaping too

    def _end_episodes(self, terminated: np.ndarray, truncated: np.ndarray) -> dict:
        """`step`'s info: the finished envs' metrics and last observations, taken before they reset."""
        info = self._empty_info
        done = terminated | truncated
        if done.any():
            envs = np.flatnonzero(done)
            info = {"env_ids": envs, "map_ids": self.map_ids[envs], "metrics": self._metrics(envs, terminated),
                    "final_obs": self._obs[envs]}
            self._reset_envs(envs, self._draw_maps(len(envs)))
        return dict(info)

    # ---- heuristic ---------------------------------------------------------------------
    def _rover_terms(self, envs: np.ndarray, me: np.ndarray, in_zone: np.ndarray) -> np.ndarray:
        """Nearest-other-rover term (engine.World._rover_term) of rover `me` of each env.

        `me` is (k,) (one rover per env) or (k, N) (every rover); a loop over the other rover
        keeps every array that shape, since numpy's reductions over a short axis are slow.
        """
        n, h, w = self.cfg.n_rovers, self.cfg.height, self.cfg.width
        if n < 2:
            return np.zeros(in_zone.shape)
        pos = self.positions if envs is self._ar else self.positions[envs]
        rows, cols = pos[:, :, 0], pos[:, :, 1]
        if me.ndim == 1:
            k = np.arange(len(envs))
            r, c, base = rows[k, me], cols[k, me], self._map_rover[envs]
        else:
            r, c, base = rows, cols, self._map_rover[envs][:, None]
        base = base + (h - 1) * (2 * w - 1) + w - 1 - r * (2 * w - 1) - c
        term = np.full(me.shape, np.inf)
        for q in range(n):
            rq, cq = (rows[:, q], cols[:, q]) if me.ndim == 1 else (rows[:, q, None], cols[:, q, None])
            v = self._rover_flat[base + rq * (2 * w - 1) + cq]
            term = np.minimum(term, np.where(me == q, np.inf, v))
        return np.where(in_zone, 0.0, term)

    def _heuristic(self, i: np.ndarray, cell: np.ndarray, carrying: np.ndarray, in_zone: np.ndarray) -> np.ndarray:
        """h of the acting rover `i` of every env at `cell` (engine.World._heuristic), paper mode."""
        target = np.where(carrying, self.cfg.n_rovers, i)
        return (self._static_flat[self._map_cell + cell] + self._target_flat[self._map_target + target * self._p + cell]
                + self._rover_terms(self._ar, i, in_zone))

    def _potential(self, envs: np.ndarray) -> np.ndarray:
        """Phi(s) of `envs` (non-terminal): sum of phi_i in rover order, as engine.World._potential."""
        n, p = self.cfg.n_rovers, self._p
        cells, map_cell = self._cells[envs], self._map_cell[envs][:, None]
        rovers = np.broadcast_to(np.arange(n), cells.shape)
        target = np.where(self.carrying[envs], n, rovers)
        in_zone = self._zone_flat[map_cell + cells]
        target_cell = self._map_target[envs][:, None] + target * p + cells
        h = (self._static_flat[map_cell + cells] + self._target_flat[target_cell]
             + self._rover_terms(envs, rovers, in_zone))
        total = np.zeros(len(envs))
        for j in range(n):
            total = total + h[:, j]
        return total

    # ---- observations ------------------------------------------------------------------
    def _write_obs(self, envs: np.ndarray) -> None:
        """Rebuild the observation rows of `envs` from their state."""
        pool, n, s, v, radius = self.pool, self.cfg.n_rovers, self._s, self._v, self.cfg.vision_radius
        maps, rows, cols = self.map_ids[envs], self.positions[envs, :, 0], self.positions[envs, :, 1]
        self._obs[envs] = pool.templates[maps]
        for j in range(n):
            self._blocks[envs, j] = pool.windows[self._map_window[envs] + rows[:, j] * self.cfg.width + cols[:, j]]
        flat = self._obs.reshape(-1)
        base = envs[:, None] * self._d + np.arange(n)[None, :] * v  # (k, N) block starts
        mr, mc = pool.mines[maps, :, 0] - rows + radius, pool.mines[maps, :, 1] - cols + radius
        flat[(base + (CH_OWN_MINE * s + mr) * s + mc)[_in_window(mr, mc, s)]] = 1.0
        for q in range(n):  # rover q in the other rovers' windows
            dr, dc = rows[:, q, None] - rows + radius, cols[:, q, None] - cols + radius
            seen = _in_window(dr, dc, s) & (np.arange(n) != q)[None, :]
            flat[(base + (CH_ROVERS * s + dr) * s + dc)[seen]] = 1.0
        slots = envs[:, None] * self._d + np.arange(n)[None, :]
        flat[slots + self._o_pos + np.arange(n)[None, :]] = self._row_val[rows]
        flat[slots + self._o_pos + np.arange(n)[None, :] + 1] = self._col_val[cols]
        flat[slots + self._o_carry] = self.carrying[envs]
        flat[envs * self._d + self._o_turn + self.turn[envs]] = 1.0

    def _update_obs(self, mv: np.ndarray, collected: np.ndarray, old_turn: np.ndarray, rn: np.ndarray, cn: np.ndarray,
                    dr: np.ndarray, dc: np.ndarray) -> None:
        """Bring the cached observation up to date after one decision: only the acting rover changed.

        mv: the envs whose rover moved, to (rn, cn) by (dr, dc); collected: (B,) where it collected.
        """
        flat, n, s, v, radius = self._obs_flat, self.cfg.n_rovers, self._s, self._v, self.cfg.vision_radius
        rows = self._obs_rows
        flat[rows + (self._o_turn + old_turn)] = 0.0
        flat[rows + (self._o_turn + self.turn)] = 1.0
        if collected.any():
            got = np.flatnonzero(collected)
            flat[rows[got] + self._o_carry + old_turn[got]] = 1.0
        if not mv.size:
            return
        i, row0 = old_turn[mv], rows[mv]
        flat[row0 + self._o_pos + 2 * i] = self._row_val[rn]
        flat[row0 + self._o_pos + 2 * i + 1] = self._col_val[cn]
        # the mover's own window, whole, then its own-mine mark
        self._blocks[mv, i] = self._windows[self._map_window[mv] + rn * self.cfg.width + cn]
        my_block = row0 + i * v
        mine = self._map_rovers[mv] + i
        mr, mc = self._mine_rows[mine] - rn + radius, self._mine_cols[mine] - cn + radius
        seen = np.flatnonzero(_in_window(mr, mc, s))
        flat[my_block[seen] + (CH_OWN_MINE * s + mr[seen]) * s + mc[seen]] = 1.0
        # rover marks, only where another rover is within one step of the mover's window
        pos_mv = 2 * n * mv
        for q in range(n):
            rq, cq = self._positions_flat[pos_mv + 2 * q], self._positions_flat[pos_mv + 2 * q + 1]
            near = np.flatnonzero(_in_window(rq - rn + radius + 1, cq - cn + radius + 1, s + 2) & (i != q))
            if not near.size:
                continue
            rq, cq, rn_q, cn_q, my_q = rq[near], cq[near], rn[near], cn[near], my_block[near]
            ro_q, co_q = rn_q - dr[near], cn_q - dc[near]
            r_off, c_off = rq - rn_q + radius, cq - cn_q + radius  # rover q in the mover's window
            flat[(my_q + (CH_ROVERS * s + r_off) * s + c_off)[_in_window(r_off, c_off, s)]] = 1.0
            # the mover in rover q's window: off its old cell, onto the new one
            q_block = row0[near] + (q * v + CH_ROVERS * s * s)
            r_off, c_off = ro_q - rq + radius, co_q - cq + radius
            flat[(q_block + r_off * s + c_off)[_in_window(r_off, c_off, s)]] = 0.0
            r_off, c_off = rn_q - rq + radius, cn_q - cq + radius
            flat[(q_block + r_off * s + c_off)[_in_window(r_off, c_off, s)]] = 1.0

    def observe(self, out: np.ndarray | None = None) -> np.ndarray:
        """(B, D) float32: row b is env b's engine.World.observe().

        Without `out`, the engine's own buffer, read-only and updated in place by the next
        `step` or `reset` (copying 3.4 MB per step at 1024 envs would cost as much as the step);
        copy it, or pass `out` (e.g. a replay-buffer slot), to keep an observation (torch.from_numpy
        warns on a read-only array; torch.tensor copies).
        """
        if out is None:
            return self._obs_view
        np.copyto(out, self._obs)
        return out

    def visions(self) -> np.ndarray:
        """(B, N, 5, 2n+1, 2n+1) int8: each env's engine.World.visions()."""
        s, n = self._s, self.cfg.n_rovers
        v = self._blocks.reshape(self.n_envs, n, len(VISION_CHANNELS), s, s).copy()
        v[:, :, CH_TERRAIN] /= np.float32(TERRAIN_SCALE)
        return v.astype(np.int8)

    # ---- metrics -----------------------------------------------------------------------
    def _metrics(self, envs: np.ndarray, success: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Every EpisodeMetrics field of `envs`: a field with events sums their counts, as the scalar engine counts."""
        ev = self._events[envs]
        kept = {"success": np.zeros(len(envs), bool) if success is None else success[envs].copy(),
                "decisions": self.t[envs]}
        return {m.name: kept[m.name] if m.name in kept else sum(ev[:, Event[e]] for e in m.events) if m.events
                else getattr(self, f"_{m.name}")[envs] for m in FIELDS}

    @property
    def metrics(self) -> dict[str, np.ndarray]:
        """EpisodeMetrics fields of the running episodes, as (B,) arrays."""
        return self._metrics(self._ar)
