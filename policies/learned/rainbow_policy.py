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

import numpy as np

from worldsim.config import WorldConfig
from worldsim.maps import Map

from policies import checkpoint
from policies.checkpoint import CheckpointError
from policies.features.ego import VISIT_SCALE, EgoTracker, ego_size

STALL_LIMIT = 4

# What a checkpoint must match in the world it is asked to play
_WORLD_KEYS = ("height", "width", "n_rovers", "vision_radius", "zone_radius")


def _dueling_logits(w_v: np.ndarray, b_v: np.ndarray, w_a: np.ndarray, b_a: np.ndarray,
                    n_actions: int) -> tuple[np.ndarray, np.ndarray]:
    """One matrix for both dueling heads: v + a - mean_a(a) is linear in the trunk's output, so
    logit[k, z] = (W_v[z] + W_a[k, z] - mean_k W_a[k, z]) h + (same for the biases)."""
    atoms = w_v.shape[1]
    wa = w_a.reshape(-1, n_actions, atoms)
    w = (w_v[:, None, :] + wa - wa.mean(axis=1, keepdims=True)).reshape(len(w_v), -1)
    ba = b_a.reshape(n_actions, atoms)
    b = (b_v[None, :] + ba - ba.mean(axis=0, keepdims=True)).reshape(-1)
    return np.ascontiguousarray(w, dtype=np.float32), b.astype(np.float32)


def _expected_q(logits: np.ndarray, support: np.ndarray) -> np.ndarray:
    """C51: softmax over atoms per action, then the mean of the support. logits: (B, A, atoms) -> (B, A)."""
    e = np.exp(logits - logits.max(axis=2, keepdims=True))
    return (e @ support) / e.sum(axis=2)


class RainbowPolicy:
    needs_full_map = False
    values_meaning = "q"  # last_values: policies.base.action_values
    last_values: np.ndarray | None = None

    def __init__(self, path: Path | str, stall_limit: int | None = STALL_LIMIT):
        self.path = Path(path)
        self.stall_limit = stall_limit
        ck = checkpoint.load(self.path)
        self.meta = ck
        self.world = ck["world_config"]
        self.observation = ck["rainbow_config"].get("observation", "paper")
        self.name = f"rainbow:{self.path.name}" + ("" if stall_limit else ":pure")
        sd = {k: np.asarray(v, dtype=np.float32) for k, v in ck["state_dict"].items()}
        hidden = list(ck["rainbow_config"]["hidden"])
        try:
            self.layers = [(sd[f"trunk.{2 * k}.weight"].T.copy(), sd[f"trunk.{2 * k}.bias"]) for k in range(len(hidden))]
            w_v, b_v = sd["value.weight_mu"].T, sd["value.bias_mu"]
            w_a, b_a = sd["advantage.weight_mu"].T, sd["advantage.bias_mu"]
        except KeyError as e:
            raise CheckpointError(f"{self.path}: network lacks layer {e} for hidden sizes {hidden}") from None
        if self.layers[0][0].shape[0] != ck["obs_size"]:
            raise CheckpointError(f"{self.path}: first layer takes {self.layers[0][0].shape[0]} inputs but the "
                                  f"checkpoint says obs_size={ck['obs_size']}")
        self.atoms = w_v.shape[1]
        self.n_actions = w_a.shape[1] // self.atoms
        self.w_head, self.b_head = _dueling_logits(w_v, b_v, w_a, b_a, self.n_actions)
        rc = ck["rainbow_config"]
        self.support = np.linspace(rc["v_min"], rc["v_max"], rc["atoms"]).astype(np.float32)
        self.tracker = None  # BeliefTracker or EgoTracker, per the checkpoint's observation
        self.slots: dict[str, int] = {}  # belief-feature slots (the stall breaker reads them)

    def check_world(self, cfg: WorldConfig) -> None:
        """Refuse a world this checkpoint was not trained for, naming the mismatch."""
        for key in _WORLD_KEYS:
            if key == "n_rovers" and self.observation == "ego":
                continue  # the egocentric crop does not depend on the number of rovers
            if getattr(cfg, key) != self.world[key]:
                raise CheckpointError(f"{self.path}: trained for {key}={self.world[key]} but the world has "
                                      f"{key}={getattr(cfg, key)}")
        if self.observation == "belief":
            from policies.features.belief import belief_size  # numba-compiled route hints: imported only for this observation
            want = belief_size(cfg)
        else:
            want = ego_size() if self.observation == "ego" else None
        if want is not None and want != self.meta["obs_size"]:
            raise CheckpointError(f"{self.path}: obs_size {self.meta['obs_size']} does not fit this world ({want})")

    def reset(self, cfg: WorldConfig, world_map: Map | None, seed: int) -> None:
        self.check_world(cfg)
        if self.observation in ("belief", "ego"):
            if self.tracker is None or self.tracker.cfg != cfg:
                if self.observation == "belief":
                    from policies.features.belief import BeliefTracker
                    from policies.planners.belief_greedy import slot_starts
                    self.tracker, self.slots = BeliefTracker(cfg, 1), slot_starts(cfg)
                else:
                    self.tracker = EgoTracker(cfg, 1)
            self.tracker.reset()
        self.stall_fires = self.stall_overrides = 0

    def episode_stats(self) -> dict[str, int]:
        """How often the stall breaker fired this episode, and how often it changed the network's action."""
        return ({"stall_fires": self.stall_fires, "stall_changed": self.stall_overrides}
                if self.observation == "belief" and self.stall_limit else {})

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
        return _expected_q((x @ self.w_head + self.b_head).reshape(len(x), self.n_actions, self.atoms), self.support)

    def observe(self, obs: np.ndarray) -> None:
        """Another rover's turn, its action not wanted (on board): the belief and visit counts as `act`
        folds them, without the network. The only thing `act` adds to memory is the acting rover's
        last action, which only that rover's own turns read."""
        if self.tracker is not None:
            self.tracker.features(obs.reshape(1, -1).astype(np.float32, copy=False))

    def act(self, obs: np.ndarray) -> int:
        o = obs.reshape(1, -1).astype(np.float32, copy=False)
        feats = self.tracker.features(o) if self.tracker is not None else o
        self.last_values = self.q_values(feats)[0]
        a = int(np.argmax(self.last_values))
        if self.slots and self.stall_limit and feats[0, self.slots["visits_here"]] >= self.stall_limit * VISIT_SCALE:
            from policies.planners.belief_greedy import greedy_actions
            hint = int(greedy_actions(feats, self.slots)[0])
            self.stall_fires += 1
            self.stall_overrides += hint != a
            a = hint
        if self.tracker is not None:
            self.tracker.record_actions(o, np.array([a]))
        return a
