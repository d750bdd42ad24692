"""The fleet's Zenoh access control, generated for a fleet size: each certificate speaks only
for its own role, and a rover's only for its own rover (docs/security.md).

A CN cannot be a pattern, so the ACL names every rover: rover i gets one rule that lets it
put only what a rover sends, on its own keys (`…/rover/i/obs|act`, `…/alive/rover/i`,
`…/stats/rover/i`), and one rule that lets it receive only what is for it (its vision and
command, the control plane, the world's announcements, liveliness). Everything else falls to
`default_permission: deny`: there is no blanket allow for a deny to override, so adding a
role or a key means adding an allow here. The coordinator, the world and the recorder are
bound to their own keys alike (`ROLE_PUTS`); the live viewer may only listen.

The shipped `acl_peer.json5` / `acl_router.json5` carry the transport (mutual TLS) and the
ACL for the roles without rovers; `with_fleet_acl` fills in the ACL for N rovers, which is
what `lunarfleet certs DIR --rovers N` writes next to the certificates and what
`lunarfleet launch --secure` generates for its run.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import json5

# the key expressions each fixed role may put on (ingress), for any run name; "{i}" is a rover id
ROLE_PUTS: dict[str, tuple[str, ...]] = {
    "coordinator": ("lunar/**/rover/*/cmd", "lunar/**/coord/control", "lunar/**/coord/values", "lunar/**/alive/coordinator",
                    "lunar/**/stats/coordinator"),
    "world": ("lunar/**/rover/*/vision", "lunar/**/world/*", "lunar/**/alive/world", "lunar/**/stats/world"),
    "recorder": ("lunar/**/recorder/*", "lunar/**/alive/recorder", "lunar/**/stats/recorder"),
    "viewer": (),  # the live view (radio.viewer) only listens: it declares subscribers and puts nothing
}
ROVER_PUTS = ("lunar/**/rover/{i}/obs", "lunar/**/rover/{i}/act", "lunar/**/alive/rover/{i}", "lunar/**/stats/rover/{i}")
# what a rover's session is sent (egress, checked against the receiver's subject): nothing of another rover
ROVER_GETS = ("lunar/**/rover/{i}/vision", "lunar/**/rover/{i}/cmd", "lunar/**/coord/control", "lunar/**/world/*",
              "lunar/**/alive/**")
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
    roles = list(ROLE_PUTS)
    rovers = [rover_cn(i) for i in range(n_rovers)]
    rules = [_rule("declare", DECLARE_MESSAGES, ["ingress", "egress"], ["lunar/**"]),
             _rule("deliver", PUT_MESSAGES, ["egress"], ["lunar/**"])]
    policies = [{"id": "members", "rules": ["declare"], "subjects": roles + rovers},
                {"id": "deliver-to-roles", "rules": ["deliver"], "subjects": roles}]
    for role, keys in ROLE_PUTS.items():
        if not keys:
            continue
        rules.append(_rule(f"put-{role}", PUT_MESSAGES, ["ingress"], keys))
        policies.append({"id": f"{role}-puts", "rules": [f"put-{role}"], "subjects": [role]})
    for i, cn in enumerate(rovers):
        rules.append(_rule(f"put-{cn}", PUT_MESSAGES, ["ingress"], [k.format(i=i) for k in ROVER_PUTS]))
        rules.append(_rule(f"get-{cn}", PUT_MESSAGES, ["egress"], [k.format(i=i) for k in ROVER_GETS]))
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
