"""A policy that another process serves over Zenoh: `--policy zenoh:KEY[@ENDPOINT]`.

Each call is one Zenoh query on KEY whose payload is a wire message (`policy_info`,
`policy_reset`, `policy_act`; schemas in radio/wire.py, `lunarfleet schemas`) and whose one
reply is a `policy_reply`. The server can be written in any language with Zenoh bindings:
docs/policies.md gives the contract, `lunarfleet serve-policy` serves any of ours. A reply that
does not come within the timeout, does not fit its schema or carries an error raises
`PolicyError`, which stops the run safely with one line.
"""
from __future__ import annotations

import argparse

import numpy as np
import zenoh

from policies.base import PolicyError
from policies.registry import register_scheme
from radio import wire
from radio.session import POLICY_ENDPOINT, build_config
from worldsim.config import WorldConfig
from worldsim.maps import Map
from worldsim.observation import decode

ROLE = "coordinator"
DEFAULT_TIMEOUT_S = 5.0


class ServedPolicy:
    """The `policies.base.Policy` interface, answered by a remote queryable."""

    values_meaning = "q"

    def __init__(self, key: str, endpoint: str = POLICY_ENDPOINT, timeout_s: float = DEFAULT_TIMEOUT_S):
        self.key, self.endpoint, self.timeout_s = key, endpoint, timeout_s
        ns = argparse.Namespace(mode=None, config=None, listen=[], connect=[endpoint], no_multicast_scouting=True,
                                cfg=[], tls_certs=None)
        try:
            self.session = zenoh.open(build_config(ns))
        except zenoh.ZError as e:
            raise PolicyError(f"zenoh:{key}: cannot reach {endpoint} ({str(e).split(' at /')[0]}): is "
                              f"`lunarfleet serve-policy SPEC --key {key} -l {endpoint}` running?") from None
        # the running episode, and the decision index in it (-1: none asked yet), as the requests carry them
        self.episode, self.t, self.last_values = -1, wire.NO_DECISION, None
        info = self._ask("policy_info", {})
        self.name, self.needs_full_map = f"zenoh:{key} ({info['name']})", info["needs_full_map"]

    @classmethod
    def from_spec(cls, rest: str) -> "ServedPolicy":
        """`KEY` or `KEY@ENDPOINT`, as after `zenoh:`."""
        key, _, endpoint = rest.partition("@")
        if not key:
            raise ValueError("zenoh:KEY needs the key the policy is served on, e.g. zenoh:planners/mine")
        return cls(key, endpoint or POLICY_ENDPOINT)

    def reset(self, cfg: WorldConfig, world_map: Map | None, seed: int) -> None:
        self.cfg, self.episode, self.t = cfg, self.episode + 1, wire.NO_DECISION
        self._ask("policy_reset", {"episode": self.episode, "seed": seed, "config": cfg.to_dict(),
                                   "map": {} if world_map is None else _map_body(world_map)})

    def act(self, obs: np.ndarray) -> int:
        parts = decode(obs, self.cfg)
        rover = int(parts["turn"])
        self.t += 1
        reply = self._ask("policy_act", {
            "episode": self.episode, "t": self.t, "obs": np.asarray(obs, dtype="<f4").tobytes(), "rover": rover,
            "positions": parts["positions"].tolist(), "carrying": parts["carrying"].tolist(),
            "mines": parts["mines"].tolist(), "blender": parts["blender"].tolist(), "zone_radius": self.cfg.zone_radius,
            "vision": parts["visions"][rover].tobytes()})
        if reply["action"] < 0:
            raise PolicyError(f"zenoh:{self.key} answered decision {self.t} with no action (-1)")
        self.last_values = np.asarray(reply["values"], dtype=np.float32) if reply["values"] else None
        return reply["action"]

    def _ask(self, kind: str, body: dict) -> dict:
        """One query, one checked reply body; PolicyError for silence, garbage or the server's error."""
        replies = self.session.get(self.key, payload=wire.encode(kind, self.t, body, ROLE), timeout=self.timeout_s)
        for reply in replies:
            if reply.ok is None:
                raise PolicyError(f"zenoh:{self.key} answered {kind} with an error: {reply.err.payload.to_string()!r:.200}")
            try:
                got = wire.decode(reply.ok.payload.to_bytes(), "policy_reply").body
            except wire.WireError as e:
                raise PolicyError(f"zenoh:{self.key} sent a reply that does not fit: {e}") from None
            if got["error"]:
                raise PolicyError(f"zenoh:{self.key}: {got['error']}")
            return got
        raise PolicyError(f"zenoh:{self.key}: no reply to {kind} within {self.timeout_s:g} s "
                          f"(is `lunarfleet serve-policy ... --key {self.key}` listening on {self.endpoint}?)")

    def close(self) -> None:
        self.session.close()


def _map_body(m: Map) -> dict:
    return {"height": int(m.grid.shape[0]), "width": int(m.grid.shape[1]), "grid": m.grid.astype(np.int8).tobytes(),
            "starts": m.starts.tolist(), "mines": m.mines.tolist(), "blender": m.blender.tolist(),
            "zone_radius": int(m.zone_radius)}


def register() -> None:
    """Make `zenoh:KEY[@ENDPOINT]` a policy name in this process."""
    register_scheme("zenoh", ServedPolicy.from_spec)
