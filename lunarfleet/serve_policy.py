"""`lunarfleet serve-policy SPEC --key KEY`: serve any policy as a Zenoh queryable.

The fleet then plays it with `--policy zenoh:KEY` (or `zenoh:KEY@ENDPOINT` when the server is
not on the default endpoint). Each query's payload is one wire message — `policy_info`,
`policy_reset` or `policy_act` — and its one reply a `policy_reply` (schemas: `lunarfleet
schemas`, docs/policies.md). This server is the reference; any language with Zenoh bindings
and msgpack can answer the same queries.

    lunarfleet serve-policy belief-greedy --key planners/bg            # listens on tcp/127.0.0.1:7460
    lunarfleet launch --policy zenoh:planners/bg --delay 20ms
"""
from __future__ import annotations

import argparse
import sys
import threading
from contextlib import ExitStack

import numpy as np
import zenoh

from policies.base import Policy, action_values
from policies.registry import load_policy
from radio import wire
from radio.lifecycle import add_subcommand, main_of, run_process
from radio.session import POLICY_ENDPOINT, add_zenoh_args, build_config, open_session
from worldsim.config import WorldConfig
from worldsim.maps import Map

ROLE = "policy-server"


class PolicyServer:
    """Answers one query at a time (a policy holds per-episode state)."""

    def __init__(self, policy: Policy):
        self.policy, self.lock, self.served = policy, threading.Lock(), 0

    def on_query(self, query: zenoh.Query) -> None:
        with self.lock:
            query.reply(query.key_expr, self.answer(query.payload.to_bytes() if query.payload else b""))

    def answer(self, data: bytes) -> bytes:
        """The reply's wire bytes: the policy's answer, or the reason it has none."""
        try:
            kind, did, _, _, _ = wire.decode_header(data)
            if kind not in wire.POLICY_REQUESTS:
                raise wire.WireError("wrong_kind", f"{kind!r:.30} is no policy request")
            action, values = self.handle(kind, wire.decode(data, kind).body)
            error = ""
        except wire.WireError as e:
            did, action, values, error = wire.NO_DECISION, -1, [], f"bad request: {e}"
        except Exception as e:  # the policy's own failure travels back as one line
            action, values, error = -1, [], f"{type(e).__name__}: {e}"
        body = {"action": action, "name": self.policy.name, "needs_full_map": bool(self.policy.needs_full_map),
                "values": values, "error": error[:500]}
        return wire.encode("policy_reply", did, body, ROLE)

    def handle(self, kind: str, body: dict) -> tuple[int, list[float]]:
        if kind == "policy_reset":
            cfg = WorldConfig.from_dict(body["config"])
            self.cfg = cfg
            self.policy.reset(cfg, _map_of(body["map"]) if body["map"] else None, body["seed"])
            return -1, []
        if kind == "policy_act":
            action = int(self.policy.act(np.frombuffer(body["obs"], dtype="<f4").copy()))
            if not 0 <= action < wire.N_ACTIONS:
                raise ValueError(f"the policy returned action {action}, outside 0..{wire.N_ACTIONS - 1}")
            self.served += 1
            values = action_values(self.policy)
            return action, [] if values is None else [float(v) for v in values[1]]
        return -1, []  # policy_info: the name and needs_full_map travel in every reply


def _map_of(m: dict) -> Map:
    grid = np.frombuffer(m["grid"], dtype=np.int8).reshape(m["height"], m["width"]).copy()
    return Map(grid, np.asarray(m["starts"], dtype=np.int64), np.asarray(m["mines"], dtype=np.int64),
               np.asarray(m["blender"], dtype=np.int64), int(m["zone_radius"]))


def run(args: argparse.Namespace) -> int:
    def work(closing: ExitStack) -> None:
        server = PolicyServer(load_policy(args.spec))
        session = open_session(build_config(args, listen_default=[POLICY_ENDPOINT]), ROLE)
        closing.callback(session.close)
        queryable = session.declare_queryable(args.key, server.on_query)
        closing.callback(queryable.undeclare)
        print(f"READY {ROLE} {server.policy.name} on {args.key}", flush=True)
        threading.Event().wait()

    return run_process(ROLE, args.verbose, work)


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("spec", metavar="SPEC", help="the policy to serve: a name, a checkpoint, module:Class or file.py:Class")
    p.add_argument("--key", required=True, help="the Zenoh key expression to serve on, e.g. planners/mine")
    add_zenoh_args(p, decision_loop=False)
    p.set_defaults(func=run)


def register(sub: argparse._SubParsersAction) -> None:
    add_subcommand(sub, "serve-policy", "serve a policy over Zenoh, for --policy zenoh:KEY", __doc__, configure_parser)


def main(argv: list[str] | None = None) -> int:
    return main_of("python -m lunarfleet.serve_policy", __doc__, configure_parser, argv)


if __name__ == "__main__":
    sys.exit(main())
