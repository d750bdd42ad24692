"""learned-mapf: a network trained on POGEMA's task, each agent deciding from its own 11x11 window, with a
CS-PIBT shield; NumPy inference (no torch at play time).

Every step the network scores the five moves of every agent (POGEMA's order: wait, up, down, left,
right) from `mapf_features` in one batched forward pass, and each agent's order of moves is drawn from
the network's softmax (without replacement: Gumbel noise on the log-probabilities, seeded at reset).
PIBT (`planners.pibt.OrderedPibt`) then takes that order as the agent's candidate cells (CS-PIBT,
Veerapaneni et al. 2024): it decides who goes first, who is pushed aside and who waits, never a route,
so the joint step has no vertex or edge conflict whatever the network says. Drawing rather than taking
the argmax order breaks the livelocks a deterministic order repeats: on 16 held-out generated
instances of 48-64 agents it solved 12, the argmax order 2 (docs/pogema.md). Priorities are PIBT's: the
steps an agent has pursued its goal, back to a random tie-break on arrival or after STALL_ROUNDS steps
without getting closer. `joint_stats` counts the moves made other than the network's argmax and other
than the drawn first choice (what the shield itself changed).

Trained by policies/learned/train_mapf.py (scripts/mapf.sh) on instances POGEMA's generator made,
never on the benchmark's; docs/pogema.md has its numbers.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from worldsim.config import WorldConfig
from worldsim.maps import LARGE, Map
from worldsim.pogema_adapter import POGEMA_MOVES

from policies import checkpoint
from policies.learned.families import family_of
from policies.learned.mapf_features import N_FEATURES, RADIUS, MapfFeatures
from policies.planners.lacam import uniform_costs
from policies.planners.pibt import STALL_ROUNDS, OrderedPibt

SHIPPED = Path(__file__).resolve().parents[1] / "shipped" / "learned_mapf.npz"
MOVES = np.asarray(POGEMA_MOVES, dtype=np.int64)  # the network's outputs, in POGEMA's action order


class MapfNet:
    """The MLP of a checkpoint (the project's plain-weights container, policies.checkpoint): layers w0, b0,
    w1, b1, ... (ReLU between, none after the last)."""

    def __init__(self, path: Path | str):
        ck = checkpoint.load(Path(path))
        if family_of(ck["rainbow_config"]).name != "mapf":
            raise checkpoint.CheckpointError(f"{path}: a {family_of(ck['rainbow_config']).name} checkpoint, not "
                                             "learned-mapf's (scripts/mapf.sh trains one)")
        sd = ck["state_dict"]
        k = sum(name.startswith("w") for name in sd)
        self.layers = [(np.asarray(sd[f"w{i}"], np.float32), np.asarray(sd[f"b{i}"], np.float32)) for i in range(k)]
        if self.layers[0][0].shape[0] != N_FEATURES or self.layers[-1][0].shape[1] != len(MOVES):
            raise ValueError(f"{path}: a net of {self.layers[0][0].shape[0]} inputs and {self.layers[-1][0].shape[1]} "
                             f"outputs, not the {N_FEATURES} features and {len(MOVES)} moves of mapf_features; "
                             "retrain it with scripts/mapf.sh")

    def __call__(self, x: np.ndarray) -> np.ndarray:
        for i, (w, b) in enumerate(self.layers):
            x = x @ w + b
            if i < len(self.layers) - 1:
                np.maximum(x, 0.0, out=x)
        return x


class LearnedMapfPolicy:
    """The network and its shield; plays POGEMA's simultaneous moves through `joint_step` only."""

    name = "learned-mapf"
    needs_full_map = True  # the shield and the cost-to-go fields are built from it; the network sees its window

    def __init__(self, path: Path | str = SHIPPED, sample: bool = True):
        self.net = MapfNet(path)
        self.sample = sample  # False: the argmax order (deterministic whatever the seed)

    def reset(self, cfg: WorldConfig, world_map: Map | None, seed: int) -> None:
        if world_map is None:
            raise ValueError(f"{self.name} needs the map (its shield and cost-to-go fields)")
        obstacles = world_map.grid == LARGE
        self.w, self.shape = world_map.shape[1], world_map.shape
        self.goals = np.asarray(world_map.mines, dtype=np.int64)
        self.features = MapfFeatures(obstacles, self.goals)
        self.shield = OrderedPibt(uniform_costs(obstacles), np.ones(obstacles.shape, dtype=bool), self.goals)
        n = len(self.goals)
        self._rng = np.random.default_rng(seed)
        self.priority = self._rng.random(n) * 1e-3  # integer part: steps pursued; fraction: tie-break
        self._best = np.full(n, np.inf)
        self._stall = np.zeros(n, dtype=np.int64)
        self.decisions = self.off_argmax = self.changed = 0

    def act(self, obs: np.ndarray) -> int:
        raise NotImplementedError(f"{self.name} plays simultaneous moves only: call joint_step (bench_pogema.py)")

    def scores(self, rc: np.ndarray) -> np.ndarray:
        """(N, 5) the network's scores of every agent's moves, agents at rc (N, 2)."""
        return self.net(self.features(rc))

    def joint_step(self, cur: list[int]) -> list[int]:
        """Every agent's next flat cell for one simultaneous step from flat cells `cur`."""
        rc = np.column_stack(np.divmod(np.asarray(cur, dtype=np.int64), self.w))
        q = self.scores(rc)
        dest = rc[:, None, :] + MOVES[None]  # (N, 5, 2)
        h, w = self.shape
        inside = (dest[..., 0] >= 0) & (dest[..., 0] < h) & (dest[..., 1] >= 0) & (dest[..., 1] < w)
        flat = np.where(inside, dest[..., 0] * w + dest[..., 1], -1)
        order = q - np.log(np.exp(q - q.max(1, keepdims=True)).sum(1, keepdims=True)) - q.max(1, keepdims=True)
        if self.sample:
            order = order + self._rng.gumbel(size=q.shape)
        prefer = [dict(zip(f.tolist(), s.tolist())) for f, s in zip(flat, order)]
        self._update_priorities(rc)
        n = len(cur)
        nxt = np.asarray(self.shield.plan_ordered(list(cur), prefer, [False] * n, self.priority.tolist(), None,
                                                  [False] * n))
        rows = np.arange(n)
        self.decisions += n
        self.off_argmax += int(np.sum(flat[rows, np.argmax(np.where(flat >= 0, q, -np.inf), axis=1)] != nxt))
        self.changed += int(np.sum(flat[rows, np.argmax(np.where(flat >= 0, order, -np.inf), axis=1)] != nxt))
        return nxt.tolist()

    def _update_priorities(self, rc: np.ndarray) -> None:
        """PIBT's rule: +1 per step pursuing the goal; tie-break only on the goal or after a stall."""
        d = self.features.dist[np.arange(len(rc)), rc[:, 0] + RADIUS, rc[:, 1] + RADIUS]
        home = d == 0
        closer = d < self._best
        self._best = np.where(closer | home, d, self._best)
        self._stall = np.where(closer | home, 0, self._stall + 1)
        stalled = self._stall >= STALL_ROUNDS
        frac = self.priority % 1.0
        self.priority = np.where(home, frac, self.priority + 1.0)
        if stalled.any():
            self.priority[stalled] = self._rng.random(int(stalled.sum())) * 1e-3
            self._stall[stalled] = 0

    def joint_stats(self) -> dict[str, float]:
        """This episode's shares of agent-moves made other than the network's argmax, and other than the drawn
        first choice (the shield's own changes)."""
        k = max(self.decisions, 1)
        return {"argmax_share": self.off_argmax / k, "shield_share": self.changed / k}
