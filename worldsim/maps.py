"""Maps: seeded generation, solvability by BFS, a stable hash (SPEC §2).

A map is the static part of a world: terrain, rover starts, mines, blender.
Coordinates are (row, col); row 0 is the top of the picture.
"""
from __future__ import annotations

import hashlib
from collections import deque
from dataclasses import dataclass

import numpy as np

from .config import WorldConfig

FREE, SMALL, LARGE = 0, 1, 2
UNREACHABLE = -1


class MapError(ValueError):
    """A map cannot be generated or is not solvable; the message says what is unreachable."""


@dataclass(frozen=True, eq=False)
class Map:
    grid: np.ndarray  # (H, W) int8: FREE / SMALL / LARGE
    starts: np.ndarray  # (N, 2) int64 rover start cells
    mines: np.ndarray  # (N, 2) int64; mine i holds material i, for rover i
    blender: np.ndarray  # (2,) int64
    zone_radius: int = 1
    seed: int | None = None
    name: str = ""

    @property
    def shape(self) -> tuple[int, int]:
        return self.grid.shape  # type: ignore[return-value]

    @property
    def n_rovers(self) -> int:
        return len(self.starts)

    def in_zone(self, r: int, c: int) -> bool:
        br, bc = self.blender
        return abs(r - int(br)) <= self.zone_radius and abs(c - int(bc)) <= self.zone_radius

    def zone_mask(self) -> np.ndarray:
        h, w = self.shape
        rr, cc = np.mgrid[0:h, 0:w]
        return (np.abs(rr - self.blender[0]) <= self.zone_radius) & (np.abs(cc - self.blender[1]) <= self.zone_radius)

    def hash(self) -> str:
        """sha256 over the terrain and the special cells: equal maps, equal hashes, on any machine."""
        h = hashlib.sha256()
        h.update(np.asarray(self.grid.shape, dtype="<i8").tobytes())
        h.update(self.grid.astype("<i1").tobytes())
        for a in (self.starts, self.mines, self.blender):
            h.update(np.asarray(a, dtype="<i8").tobytes())
        h.update(np.int64(self.zone_radius).astype("<i8").tobytes())
        return h.hexdigest()[:16]

    def check_solvable(self, task: str = "blend") -> None:
        """Raise MapError unless every rover can reach its mine and (blend) from it a zone cell of its own."""
        unreachable = self.unreachable(task)
        if unreachable:
            raise MapError("map is not solvable without crossing large obstacles: " + "; ".join(unreachable))

    def unreachable(self, task: str = "blend") -> list[str]:
        """What cannot be reached, in words ([] for a solvable map).

        blend: each rover's start, its mine and at least N passable zone cells lie in one 4-connected
        component, so the zone can hold the whole fleet at once; reach: each start and its mine do."""
        problems: list[str] = []
        label = components(self.grid)
        zone_labels = label[self.zone_mask() & (self.grid != LARGE)]
        for i in range(self.n_rovers):
            s = tuple(int(x) for x in self.starts[i])
            m = tuple(int(x) for x in self.mines[i])
            if label[m] != label[s]:
                problems.append(f"rover {i} at {s} cannot reach its mine at {m}")
                continue
            if task == "blend" and int(np.sum(zone_labels == label[s])) < self.n_rovers:
                problems.append(f"rover {i} (mine at {m}) cannot reach the mixing zone around blender "
                                f"{tuple(int(x) for x in self.blender)} with room for {self.n_rovers} rovers")
        return problems


def components(grid: np.ndarray) -> np.ndarray:
    """Label of each passable cell's 4-connected component (-1 on large obstacles): one pass for all rovers."""
    h, w = grid.shape
    passable = (grid != LARGE).tolist()
    label = [[-1] * w for _ in range(h)]
    n = 0
    for r0 in range(h):
        for c0 in range(w):
            if not passable[r0][c0] or label[r0][c0] >= 0:
                continue
            label[r0][c0] = n
            stack = [(r0, c0)]
            while stack:
                r, c = stack.pop()
                for rr, cc in ((r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1)):
                    if 0 <= rr < h and 0 <= cc < w and passable[rr][cc] and label[rr][cc] < 0:
                        label[rr][cc] = n
                        stack.append((rr, cc))
            n += 1
    return np.asarray(label, dtype=np.int32)


def bfs_distances(grid: np.ndarray, sources: list[tuple[int, int]]) -> np.ndarray:
    """4-connected BFS step distances over non-large cells from any source; UNREACHABLE elsewhere."""
    h, w = grid.shape
    dist = np.full((h, w), UNREACHABLE, dtype=np.int32)
    passable = grid != LARGE
    q: deque[tuple[int, int]] = deque()
    for r, c in sources:
        if passable[r, c] and dist[r, c] == UNREACHABLE:
            dist[r, c] = 0
            q.append((r, c))
    while q:
        r, c = q.popleft()
        nd = dist[r, c] + 1
        for rr, cc in ((r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1)):
            if 0 <= rr < h and 0 <= cc < w and passable[rr, cc] and dist[rr, cc] == UNREACHABLE:
                dist[rr, cc] = nd
                q.append((rr, cc))
    return dist


def generate(cfg: WorldConfig, seed: int, name: str = "") -> Map:
    """The map of (cfg, seed): obstacles uniform at random, special cells on distinct free cells.

    Uses numpy's PCG64 (`default_rng(seed)`), whose stream is fixed across machines and
    numpy versions; unsolvable draws are redrawn from the same stream, at most
    cfg.max_generation_attempts times.
    """
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise MapError(f"seed={seed!r} is invalid: must be an integer >= 0")
    rng = np.random.default_rng(int(seed))
    h, w, n = cfg.height, cfg.width, cfg.n_rovers
    for _ in range(cfg.max_generation_attempts):
        perm = rng.permutation(h * w)
        grid = np.zeros(h * w, dtype=np.int8)
        grid[perm[: cfg.n_large]] = LARGE
        grid[perm[cfg.n_large: cfg.n_large + cfg.n_small]] = SMALL
        free = perm[cfg.n_large + cfg.n_small:]
        special = np.stack(np.divmod(free[: 2 * n + 1], w), axis=1).astype(np.int64)
        m = Map(grid.reshape(h, w), special[:n], special[n: 2 * n], special[2 * n], cfg.zone_radius, int(seed), name)
        if not m.unreachable(cfg.task):
            return m
    raise MapError(f"no solvable map after max_generation_attempts={cfg.max_generation_attempts} draws for "
                   f"{h}x{w} with {cfg.n_small} small + {cfg.n_large} large obstacles and {n} rovers (seed {seed}); "
                   "lower the obstacle counts or raise max_generation_attempts")


def from_arrays(grid: np.ndarray, starts, mines, blender, zone_radius: int = 1, name: str = "",
                task: str = "blend") -> Map:
    """A map from explicit cells (hand-made or DEM), validated and checked solvable."""
    grid = np.asarray(grid, dtype=np.int8)
    if grid.ndim != 2 or min(grid.shape) < 3:
        raise MapError(f"grid must be 2-D and at least 3x3, got shape {grid.shape}")
    if not np.isin(grid, (FREE, SMALL, LARGE)).all():
        raise MapError("grid values must be 0 (free), 1 (small obstacle) or 2 (large obstacle)")
    starts = np.asarray(starts, dtype=np.int64).reshape(-1, 2)
    mines = np.asarray(mines, dtype=np.int64).reshape(-1, 2)
    blender = np.asarray(blender, dtype=np.int64).reshape(2)
    if len(starts) != len(mines) or len(starts) < 1:
        raise MapError(f"need one mine per rover: got {len(starts)} starts and {len(mines)} mines")
    h, w = grid.shape
    cells = [("start", i, p) for i, p in enumerate(starts)] + [("mine", i, p) for i, p in enumerate(mines)] + [("blender", 0, blender)]
    seen: dict[tuple[int, int], str] = {}
    for kind, i, (r, c) in cells:
        label = f"{kind} {i}" if kind != "blender" else "blender"
        if not (0 <= r < h and 0 <= c < w):
            raise MapError(f"{label} at {(int(r), int(c))} is off the {h}x{w} grid")
        if grid[r, c] == LARGE:
            raise MapError(f"{label} at {(int(r), int(c))} is on a large obstacle")
        if (int(r), int(c)) in seen:
            raise MapError(f"{label} and {seen[(int(r), int(c))]} share cell {(int(r), int(c))}")
        seen[(int(r), int(c))] = label
    m = Map(grid, starts, mines, blender, zone_radius, None, name)
    m.check_solvable(task)
    return m
