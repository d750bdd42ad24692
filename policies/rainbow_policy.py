"""A trained Rainbow checkpoint behind the Policy interface, with a NumPy forward pass.

Evaluation uses the noisy layers' mean weights, so the policy is deterministic; the
forward pass runs in NumPy (float32) because torch's per-call overhead alone exceeds the
0.1 ms decision-latency budget at batch 1.

Stall breaker (part of the policy, identical in evaluation and in the fleet): a rover
that has stood on its current cell `stall_limit` times in this task phase takes the
belief-greedy action (its route hint) instead of the network's. Every greedy failure
measured on the selection maps was a rover waiting forever; `stall_limit=None` gives
the pure network, reported beside it.
"""
from __future__ import annotations

from pathlib import Path

import numba
import numpy as np

from worldsim.config import WorldConfig
from worldsim.maps import Map

from . import checkpoint
from .belief import VISIT_SCALE, BeliefTracker, belief_size
from .belief_greedy import greedy_actions, slot_starts
from .checkpoint import CheckpointError

STALL_LIMIT = 4

# What a checkpoint must match in the world it is asked to play
_WORLD_KEYS = ("height", "width", "n_rovers", "vision_radius", "zone_radius")


@numba.njit(cache=True)
def _expected_q(v: np.ndarray, a: np.ndarray, support: np.ndarray) -> np.ndarray:
    """Dueling C51 head: softmax over atoms of v + a - mean_a(a), then the mean of the support.
    v: (B, atoms), a: (B, A*atoms). Compiled: at batch 1 NumPy's per-call overhead dominated."""
    b_n, atoms = v.shape
    n_act = a.shape[1] // atoms
    out = np.empty((b_n, n_act), dtype=np.float32)
    mean = np.empty(atoms, dtype=np.float32)
    for b in range(b_n):
        for z in range(atoms):
            acc = 0.0
            for k in range(n_act):
                acc += a[b, k * atoms + z]
            mean[z] = acc / n_act
        for k in range(n_act):
            top = -np.inf
            for z in range(atoms):
                top = max(top, v[b, z] + a[b, k * atoms + z] - mean[z])
            num = 0.0
            den = 0.0
            for z in range(atoms):
                e = np.exp(v[b, z] + a[b, k * atoms + z] - mean[z] - top)
                num += e * support[z]
                den += e
            out[b, k] = num / den
    return out


class RainbowPolicy:
    needs_full_map = False

    def __init__(self, path: Path | str, stall_limit: int | None = STALL_LIMIT):
        self.path = Path(path)
        self.stall_limit = stall_limit
        ck = checkpoint.load(self.path)
        self.meta = ck
        self.world = ck["world_config"]
        self.observation = ck["rainbow_config"].get("observation", "paper")
        self.name = f"rainbow:{self.path.name}" + ("" if stall_limit else ":pure")
        sd = {k: v.numpy().astype(np.float32) for k, v in ck["state_dict"].items()}
        hidden = list(ck["rainbow_config"]["hidden"])
        try:
            self.layers = [(sd[f"trunk.{2 * k}.weight"].T.copy(), sd[f"trunk.{2 * k}.bias"]) for k in range(len(hidden))]
            self.w_v, self.b_v = sd["value.weight_mu"].T.copy(), sd["value.bias_mu"]
            self.w_a, self.b_a = sd["advantage.weight_mu"].T.copy(), sd["advantage.bias_mu"]
        except KeyError as e:
            raise CheckpointError(f"{self.path}: network lacks layer {e} for hidden sizes {hidden}") from None
        if self.layers[0][0].shape[0] != ck["obs_size"]:
            raise CheckpointError(f"{self.path}: first layer takes {self.layers[0][0].shape[0]} inputs but the "
                                  f"checkpoint says obs_size={ck['obs_size']}")
        self.atoms = self.w_v.shape[1]
        self.n_actions = self.w_a.shape[1] // self.atoms
        rc = ck["rainbow_config"]
        self.support = np.linspace(rc["v_min"], rc["v_max"], rc["atoms"]).astype(np.float32)
        self.tracker: BeliefTracker | None = None

    def check_world(self, cfg: WorldConfig) -> None:
        """Refuse a world this checkpoint was not trained for, naming the mismatch."""
        for key in _WORLD_KEYS:
            if getattr(cfg, key) != self.world[key]:
                raise CheckpointError(f"{self.path}: trained for {key}={self.world[key]} but the world has "
                                      f"{key}={getattr(cfg, key)}")
        want = belief_size(cfg) if self.observation == "belief" else None
        if want is not None and want != self.meta["obs_size"]:
            raise CheckpointError(f"{self.path}: obs_size {self.meta['obs_size']} does not fit this world ({want})")

    def reset(self, cfg: WorldConfig, world_map: Map | None, seed: int) -> None:
        self.check_world(cfg)
        if self.observation == "belief":
            if self.tracker is None or self.tracker.cfg != cfg:
                self.tracker = BeliefTracker(cfg, 1)
                self.slots = slot_starts(cfg)
            self.tracker.reset()
        self.stall_fires = self.stall_overrides = 0

    def episode_stats(self) -> dict[str, int]:
        """How often the stall breaker fired this episode, and how often it changed the network's action."""
        return ({"stall_fires": self.stall_fires, "stall_changed": self.stall_overrides}
                if self.tracker is not None and self.stall_limit else {})

    def q_values(self, feats: np.ndarray) -> np.ndarray:
        """Expected Q per action. At batch 1 the first layer reads only the rows of its
        nonzero inputs (about a tenth: visions are mostly empty), since a dense matvec is
        bound by reading the 2.6 MB weight matrix."""
        (w0, b0), rest = self.layers[0], self.layers[1:]
        if len(feats) == 1:
            nz = np.flatnonzero(feats[0])
            x = np.maximum(feats[0, nz] @ w0[nz] + b0, 0.0)[None]
        else:
            x = np.maximum(feats @ w0 + b0, 0.0)
        for w, b in rest:
            x = np.maximum(x @ w + b, 0.0)
        return _expected_q(x @ self.w_v + self.b_v, x @ self.w_a + self.b_a, self.support)

    def act(self, obs: np.ndarray) -> int:
        o = obs.reshape(1, -1).astype(np.float32, copy=False)
        feats = self.tracker.features(o) if self.tracker is not None else o
        a = int(np.argmax(self.q_values(feats)[0]))
        if self.tracker is not None and self.stall_limit and feats[0, self.slots["visits_here"]] >= self.stall_limit * VISIT_SCALE:
            hint = int(greedy_actions(feats, self.slots)[0])
            self.stall_fires += 1
            self.stall_overrides += hint != a
            a = hint
        if self.tracker is not None:
            self.tracker.record_actions(o, np.array([a]))
        return a
