"""The fleet's Zenoh access control, generated for a fleet size: each certificate speaks only
for its own role, and a rover's only for its own rover (docs/security.md).

A CN cannot be a pattern, so the ACL names every rover: rover i gets one rule that lets it
put only what a rover sends, on its own keys (`…/rover/i/obs|act|share`, `…/alive/rover/i`,
`…/stats/rover/i`), and one rule that lets it receive only what is for it (its vision and
command, every rover's share, the control plane, the world's announcements, liveliness). Everything else falls to
`default_permission: deny`: there is no blanket allow for a deny to override, so adding a
role or a key means adding an allow here. The coordinator, the world and the recorder are
bound to their own keys alike; the live viewer may only listen. Who may put what, and who is sent
what, is read from the wire's one route table (`radio.wire.ROUTES`): a new key is one line there.

The shipped `acl_peer.json5` / `acl_router.json5` carry the transport (mutual TLS) and the
ACL for the roles without rovers (`python -m radio.acl` rewrites that block from `fleet_acl(0)`); `with_fleet_acl` fills in the ACL for N rovers, which is
what `lunarfleet certs DIR --rovers N` writes next to the certificates and what
`lunarfleet launch --secure` generates for its run.
"""
from __future__ import annotations

import json
import re
import sys
from pathlib import Path
from typing import Any

import json5

from radio.wire import ROUTES, Route

FIXED_ROLES = ("coordinator", "world", "recorder", "viewer")
LISTENERS = ("viewer",)  # the live view (radio.viewer) only listens: it declares subscribers and puts nothing
SHIPPED = Path(__file__).parent / "zenoh_configs"


def _expr(route: Route, i: str = "*", role: str = "**") -> str:
    return "lunar/**/" + route.path.format(i=i, role=role)  # any run under the default prefix root


def role_puts(role: str) -> tuple[str, ...]:
    """The key expressions a fixed role may put on (ingress), from the wire's route table."""
    if role in LISTENERS:
        return ()
    return tuple(_expr(r) for r in ROUTES.values() if r.sender == role) + tuple(
        _expr(r, role=role) for r in ROUTES.values() if r.sender == "any")


def rover_puts(i: int) -> tuple[str, ...]:
    """What rover i may put: the rovers' routes on its own id, its own liveliness and stats."""
    return tuple(_expr(r, i=str(i)) for r in ROUTES.values() if r.sender == "rover") + tuple(
        _expr(r, role=f"rover/{i}") for r in ROUTES.values() if r.sender == "any")


def rover_gets(i: int) -> tuple[str, ...]:
    """What rover i's session is sent (egress): what is addressed to it and what goes to all; nothing
    of another rover."""
    return tuple(_expr(r, i=str(i)) for r in ROUTES.values() if r.to == "rover") + tuple(
        _expr(r) for r in ROUTES.values() if r.to in ("rovers", "all"))


PUT_MESSAGES = ["put", "delete", "liveliness_token"]
DECLARE_MESSAGES = ["declare_subscriber", "declare_queryable", "query", "reply", "declare_liveliness_subscriber",
                    "liveliness_query"]


def rover_cn(i: int) -> str:
    return f"rover-{i}"


def _rule(rid: str, messages: list[str], flows: list[str], keys: tuple[str, ...] | list[str]) -> dict[str, Any]:
    return {"id": rid, "messages": messages, "flows": flows, "permission": "allow", "key_exprs": list(keys)}


def fleet_acl(n_rovers: int) -> dict[str, Any]:
    """The `access_control` block for a fleet of n_rovers (rover-0 … rover-<n-1>)."""
    if n_rovers < 0:
        raise ValueError(f"n_rovers={n_rovers} is invalid: must be >= 0")
    roles = list(FIXED_ROLES)
    rovers = [rover_cn(i) for i in range(n_rovers)]
    rules = [_rule("declare", DECLARE_MESSAGES, ["ingress", "egress"], ["lunar/**"]),
             _rule("deliver", PUT_MESSAGES, ["egress"], ["lunar/**"])]
    policies = [{"id": "members", "rules": ["declare"], "subjects": roles + rovers},
                {"id": "deliver-to-roles", "rules": ["deliver"], "subjects": roles}]
    for role in FIXED_ROLES:
        keys = role_puts(role)
        if not keys:
            continue
        rules.append(_rule(f"put-{role}", PUT_MESSAGES, ["ingress"], keys))
        policies.append({"id": f"{role}-puts", "rules": [f"put-{role}"], "subjects": [role]})
    for i, cn in enumerate(rovers):
        rules.append(_rule(f"put-{cn}", PUT_MESSAGES, ["ingress"], rover_puts(i)))
        rules.append(_rule(f"get-{cn}", PUT_MESSAGES, ["egress"], rover_gets(i)))
        policies.append({"id": cn, "rules": [f"put-{cn}", f"get-{cn}"], "subjects": [cn]})
    subjects = [{"id": name, "cert_common_names": [name]} for name in roles + rovers]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def with_fleet_acl(config_text: str, n_rovers: int) -> str:
    """A shipped ACL config (JSON5 text) with its access_control generated for n_rovers, as JSON."""
    conf = json5.loads(config_text)
    conf["access_control"] = fleet_acl(n_rovers)
    return json.dumps(conf, indent=1)


def write_fleet_configs(shipped_dir: Path, out_dir: Path, n_rovers: int) -> list[Path]:
    """acl_peer.json5 and acl_router.json5 for n_rovers into out_dir; the paths written."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for name in ("acl_peer.json5", "acl_router.json5"):
        path = out_dir / name
        path.write_text(with_fleet_acl((shipped_dir / name).read_text(), n_rovers))
        written.append(path)
    return written


_BLOCK = re.compile(r"^  access_control: \{.*?^  \},\n", re.S | re.M)


def rewrite_shipped() -> list[Path]:
    """Put `fleet_acl(0)` into the shipped configs' access_control block (their comments kept)."""
    block = json.dumps(fleet_acl(0), indent=2).replace("\n", "\n  ")
    written = []
    for name in ("acl_peer.json5", "acl_router.json5"):
        path = SHIPPED / name
        text, n = _BLOCK.subn(lambda _: f"  access_control: {block},\n", path.read_text())
        if n != 1:
            raise ValueError(f"{path}: no single access_control block to rewrite")
        path.write_text(text)
        written.append(path)
    return written


if __name__ == "__main__":
    sys.exit(print("\n".join(map(str, rewrite_shipped()))))
