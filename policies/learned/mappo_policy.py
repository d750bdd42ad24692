"""A trained MAPPO actor behind the Policy interface (greedy), with a NumPy forward pass:
the fleet and evaluation run it without torch (policies/learned/mappo.py trains it)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from worldsim.config import WorldConfig
from worldsim.maps import Map
from worldsim.observation import centralized_layout

from policies import checkpoint
from policies.features.belief import BeliefTracker, feature_layout


def actor_slices(cfg: WorldConfig) -> np.ndarray:
    """Indices of the belief observation an acting rover knows by itself: everything but Eq. 12's
    state slots (other rovers' positions and carrying flags)."""
    start, keep = 0, []
    for name, size in feature_layout(cfg):
        if name != "eq12_state":
            keep.extend(range(start, start + size))
        start += size
    return np.array(keep)


def actor_input(feats: np.ndarray, cfg: WorldConfig, keep: np.ndarray) -> np.ndarray:
    """Own slots + own position and own mine (chosen by the turn one-hot) + the blender."""
    lay = {name: sl for name, sl, _ in centralized_layout(cfg)}
    n = cfg.n_rovers
    off = lay["rover_pos"].start  # the belief observation starts at Eq. 12's state slots
    sl = {k: slice(v.start - off, v.stop - off) for k, v in lay.items() if v.start >= off}
    rows = np.arange(len(feats))
    turn = np.argmax(feats[:, sl["turn"]], axis=1)
    pos = feats[:, sl["rover_pos"]].reshape(-1, n, 2)[rows, turn]
    mine = feats[:, sl["mine_pos"]].reshape(-1, n, 2)[rows, turn]
    return np.concatenate([feats[:, keep], pos, mine, feats[:, sl["blender_pos"]]], axis=1).astype(np.float32)


class MappoPolicy:
    """The actor MLP (Linear-Tanh ... Linear) of a MAPPO checkpoint, greedy."""

    needs_full_map = False
    values_meaning = "logit"  # last_values: policies.base.action_values
    last_values: np.ndarray | None = None

    def __init__(self, path: Path | str):
        self.path = Path(path)
        ck = checkpoint.load(self.path)
        self.meta = ck
        self.name = f"mappo:{self.path.name}"
        self.wcfg = WorldConfig.from_dict(ck["world_config"])
        self.keep = actor_slices(self.wcfg)
        sd = {k: np.asarray(v, dtype=np.float32) for k, v in ck["state_dict"].items() if k.startswith("actor.")}
        idx = sorted(int(k.split(".")[1]) for k in sd if k.endswith(".weight"))
        self.layers = [(sd[f"actor.{i}.weight"].T.copy(), sd[f"actor.{i}.bias"]) for i in idx]
        if not self.layers or self.layers[0][0].shape[0] != int(ck["actor_in"]):
            raise checkpoint.CheckpointError(f"{self.path}: actor network does not take actor_in={ck.get('actor_in')} inputs")
        self.tracker: BeliefTracker | None = None

    def reset(self, cfg: WorldConfig, world_map: Map | None, seed: int) -> None:
        for key in ("height", "width", "n_rovers", "vision_radius", "zone_radius"):
            if getattr(cfg, key) != getattr(self.wcfg, key):
                raise checkpoint.CheckpointError(f"{self.path}: trained for {key}={getattr(self.wcfg, key)} but the "
                                                 f"world has {key}={getattr(cfg, key)}")
        self.tracker = BeliefTracker(cfg, 1)

    def act(self, obs: np.ndarray) -> int:
        o = obs.reshape(1, -1).astype(np.float32)
        x = actor_input(self.tracker.features(o), self.wcfg, self.keep)
        for k, (w, b) in enumerate(self.layers):
            x = x @ w + b
            if k < len(self.layers) - 1:
                x = np.tanh(x)
        self.last_values = x[0]
        a = int(np.argmax(self.last_values))
        self.tracker.record_actions(o, np.array([a]))
        return a
