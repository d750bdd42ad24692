"""A vector of worlds for training and batched evaluation, behind one small interface.

`BatchVecWorlds` wraps the batch engine (training speed), `ScalarVecWorlds` a list of
scalar engines; both auto-reset finished envs onto the next map of their schedule and
return the final observation and metrics of every finished episode.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from worldsim.batch import BatchWorld, MapPool, episode_metrics
from worldsim.config import WorldConfig
from worldsim.engine import World
from worldsim.maps import Map, generate
from worldsim.metrics import EpisodeMetrics


@dataclass
class VecStep:
    obs: np.ndarray  # (B, D) observation after the step (a new episode's first one where done)
    rewards: np.ndarray  # (B,) float64
    terminated: np.ndarray  # (B,) bool
    truncated: np.ndarray  # (B,) bool
    final_obs: np.ndarray  # (B, D): the last observation of the finished episode where done, else = obs
    finished: list[tuple[int, int, EpisodeMetrics]]  # (env, map seed, metrics) of finished episodes


class ScalarVecWorlds:
    """B scalar worlds; env e plays the map seeds next_seed() hands it."""

    def __init__(self, cfg: WorldConfig, seeds: list[int], n_envs: int, rng: np.random.Generator | None,
                 auto_reset: bool = True):
        self.cfg, self.seeds, self.n_envs, self.rng, self.auto_reset = cfg, list(seeds), n_envs, rng, auto_reset
        self._cursor = 0
        self._maps: dict[int, Map] = {}
        self.worlds: list[World] = []
        self.map_seed = np.zeros(n_envs, dtype=np.int64)
        self.active = np.ones(n_envs, dtype=bool)
        for e in range(n_envs):
            self.worlds.append(World(cfg, self._map(self._next_seed(e))))

    def _next_seed(self, e: int) -> int:
        if self.rng is not None:
            s = int(self.seeds[int(self.rng.integers(len(self.seeds)))])
        else:
            s = int(self.seeds[self._cursor % len(self.seeds)])
            self._cursor += 1
        self.map_seed[e] = s
        return s

    def _map(self, seed: int) -> Map:
        m = self._maps.get(seed)
        if m is None:
            m = generate(self.cfg, seed)
            if len(self._maps) < 50_000:
                self._maps[seed] = m
        return m

    def observe(self) -> np.ndarray:
        return np.stack([w.observe() for w in self.worlds])

    def step(self, actions: np.ndarray) -> VecStep:
        b = self.n_envs
        rewards = np.zeros(b)
        term = np.zeros(b, dtype=bool)
        trunc = np.zeros(b, dtype=bool)
        finished = []
        final = [None] * b
        for e, w in enumerate(self.worlds):
            if not self.active[e]:
                continue
            r = w.step(int(actions[e]))
            rewards[e], term[e], trunc[e] = r.reward, r.terminated, r.truncated
            if w.done:
                finished.append((e, int(self.map_seed[e]), w.metrics))
                final[e] = w.observe()
                if self.auto_reset:
                    self.worlds[e] = World(self.cfg, self._map(self._next_seed(e)))
                else:
                    self.active[e] = False
        obs = np.stack([w.observe() for w in self.worlds])
        final_obs = obs.copy()
        for e in range(b):
            if final[e] is not None:
                final_obs[e] = final[e]
        return VecStep(obs, rewards, term, trunc, final_obs, finished)


POOL_BUDGET_BYTES = 4 << 30  # the batch engine's map pool: beyond this, refuse rather than exhaust the machine


def pool_bytes(cfg: WorldConfig, n_maps: int) -> int:
    """Memory of a MapPool of n_maps: the per-cell vision windows dominate (worldsim.batch.MapPool)."""
    side = 2 * cfg.vision_radius + 1
    return n_maps * cfg.height * cfg.width * (5 * side * side * 4 + 64)


def check_pool(cfg: WorldConfig, n_maps: int) -> None:
    """Refuse, naming the way out, a map pool that would not fit its memory budget."""
    need = pool_bytes(cfg, n_maps)
    if need > POOL_BUDGET_BYTES:
        most = POOL_BUDGET_BYTES // pool_bytes(cfg, 1)
        raise ValueError(f"{n_maps} maps would take {need / 2**30:.1f} GiB in the batch engine's map pool "
                         f"(budget {POOL_BUDGET_BYTES / 2**30:.0f} GiB): use --n-train-maps {most} or fewer")


@functools.lru_cache(maxsize=2)
def _map_pool(cfg: WorldConfig, seeds: tuple[int, ...]) -> MapPool:
    """One pool per (config, seeds): training evaluates on the same selection maps every time."""
    return MapPool.generate(cfg, seeds)


class BatchVecWorlds:
    """The same interface over `worldsim.batch.BatchWorld`: one NumPy step for all envs.

    With `auto_reset=False` (evaluation) env e plays map seeds[e] once; it keeps stepping on
    further maps afterwards (the batch engine always resets), but only its first episode counts.
    """

    def __init__(self, cfg: WorldConfig, seeds: list[int], n_envs: int, seed: int | None, auto_reset: bool = True):
        self.seeds = np.asarray(list(seeds), dtype=np.int64)
        check_pool(cfg, len(self.seeds))
        if not auto_reset and n_envs != len(self.seeds):
            raise ValueError("an evaluation vector plays one env per map seed")
        self.pool = _map_pool(cfg, tuple(self.seeds.tolist()))
        schedule = None if auto_reset else np.arange(len(self.seeds))
        self.world = BatchWorld(self.pool, n_envs, seed=0 if seed is None else seed, schedule=schedule)
        self.n_envs, self.auto_reset = n_envs, auto_reset
        self.active = np.ones(n_envs, dtype=bool)

    @property
    def map_seed(self) -> np.ndarray:
        return self.seeds[self.world.map_ids]

    def observe(self) -> np.ndarray:
        return self.world.observe().copy()

    def step(self, actions: np.ndarray) -> VecStep:
        seeds_before = self.map_seed
        rewards, term, trunc, info = self.world.step(np.asarray(actions, dtype=np.int64))
        obs = self.world.observe().copy()
        final_obs = obs.copy()
        envs = info["env_ids"]
        final_obs[envs] = info["final_obs"]
        finished = []
        for e, m in zip(envs.tolist(), episode_metrics(info["metrics"])):
            if self.active[e]:
                finished.append((e, int(seeds_before[e]), m))
            if not self.auto_reset:
                self.active[e] = False
        return VecStep(obs, rewards, term, trunc, final_obs, finished)
