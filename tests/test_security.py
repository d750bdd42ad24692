"""Only the coordinator moves rovers: the shipped Zenoh access-control and TLS configs
(radio/zenoh_configs/acl_*.json5, tls_*.json5; docs/security.md) on real sessions.

The configs are read from disk as shipped; only endpoints, certificate paths (made in a
temporary directory by scripts/make_test_certs.sh) and, for the controls and the rogues,
`access_control/enabled` are patched with insert_json5.

How a refusal is told from a message that was never sent: every sender puts the keys it
tries, then a "sentinel" on a key it may publish, on the same link (reliable, same priority,
so in order). Once a sentinel has arrived the sender knows the rover's subscription; one more
round is sent, and when its sentinel arrives the round's other puts have arrived too unless
the ACL dropped them. The same scenario with the ACL switched off delivers everything.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import threading
import time
from contextlib import ExitStack
from pathlib import Path

import json5
import pytest
import zenoh

from tests.fleet_helpers import ROOT, free_port
from radio.wire import Keys

CONFIGS = ROOT / "radio" / "zenoh_configs"
SCRIPT = ROOT / "scripts" / "make_test_certs.sh"
TLS = "transport/link/tls/"


def make_certs(directory: Path, n_rovers: int = 2) -> Path:
    if shutil.which("openssl") is None or shutil.which("bash") is None:
        pytest.skip("openssl (and bash) are needed to make the test certificates with scripts/make_test_certs.sh")
    subprocess.run(["bash", str(SCRIPT), str(directory), str(n_rovers)], check=True, capture_output=True, timeout=60)
    return directory


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    return make_certs(tmp_path_factory.mktemp("certs"))


def shipped(name: str) -> dict:
    return json5.loads((CONFIGS / name).read_text())


def config(name: str, certs: Path, role: str | None, *, listen: list[str] | None = None,
           connect: list[str] | None = None, acl: bool | None = None, ca: bool = True,
           connect_timeout_ms: int | None = None) -> zenoh.Config:
    """A shipped config from disk, with this test's endpoints and certificate paths."""
    conf = zenoh.Config.from_json5((CONFIGS / name).read_text())

    def put(key: str, value) -> None:
        conf.insert_json5(key, json.dumps(value))

    put(TLS + "root_ca_certificate", str(certs / "ca.pem") if ca else None)
    sides = ("listen", "connect") if role else ()
    for side in sides:
        put(f"{TLS}{side}_certificate", str(certs / f"{role}.pem"))
        put(f"{TLS}{side}_private_key", str(certs / f"{role}.key"))
    if role is None:  # no certificate of its own to present
        put(TLS + "connect_certificate", None)
        put(TLS + "connect_private_key", None)
        put(TLS + "enable_mtls", False)
    if listen is not None:
        put("listen/endpoints", listen)
    if connect is not None:
        put("connect/endpoints", connect)
    if acl is not None:
        put("access_control/enabled", acl)
    if connect_timeout_ms is not None:
        put("connect/timeout_ms", connect_timeout_ms)
    return conf


class Inbox:
    """Everything one subscriber receives, as (key, payload) pairs."""

    def __init__(self):
        self.items: list[tuple[str, str]] = []
        self._cond = threading.Condition()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._cond:
            self.items.append((str(sample.key_expr), sample.payload.to_string()))
            self._cond.notify_all()

    def wait(self, pred, timeout: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: any(pred(p) for _, p in self.items), timeout)

    def tried(self) -> set[tuple[str, str]]:
        """(sender, kind) of every non-sentinel payload received."""
        with self._cond:
            return {tuple(p.split("|")[:2]) for _, p in self.items if "|sentinel|" not in p}


def drive(session: zenoh.Session, who: str, attempts: dict[str, str], sentinel: str, inbox: Inbox,
          timeout: float = 10.0) -> None:
    """Put every attempt then the sentinel until a sentinel arrives; then one round more,
    whose sentinel must arrive (so its attempts were sent on a link that was up)."""
    deadline = time.monotonic() + timeout
    n = 0

    def round_(n: int) -> None:
        for kind, key in attempts.items():
            session.put(key, f"{who}|{kind}|{n}")
        session.put(sentinel, f"{who}|sentinel|{n}")

    while True:
        round_(n)
        if inbox.wait(lambda p: p.startswith(f"{who}|sentinel|"), 0.1):
            break
        assert time.monotonic() < deadline, f"{who}: nothing it sent reached the rover in {timeout:.0f} s"
        n += 1
    round_(n + 1)
    assert inbox.wait(lambda p: p == f"{who}|sentinel|{n + 1}", timeout), f"{who}: last round lost"


@pytest.mark.parametrize("topology", ["peer", "router"])
@pytest.mark.parametrize("acl", [True, False], ids=["acl", "no-acl"])
def test_only_the_coordinator_commands_and_only_the_world_sends_visions(certs, topology, acl):
    """Under the shipped ACL, rover 0 gets the coordinator's command and the world's vision,
    and none from sessions of other roles holding valid certificates (another rover's, the
    recorder's) nor the coordinator's vision or the world's command; nor does it see another
    rover's session claim the coordinator's or the world's liveliness token. Without the ACL
    (the same configs, access_control off) all of them arrive."""
    k = Keys(f"lunar/security/t{os.getpid()}-{topology}-{int(acl)}")
    ep = f"tls/127.0.0.1:{free_port()}"
    inbox = Inbox()
    with ExitStack() as stack:
        def open_(conf: zenoh.Config) -> zenoh.Session:
            return stack.enter_context(zenoh.open(conf))

        if topology == "peer":
            # every fleet session carries the ACL and enforces it on what comes in
            def member(role: str, *, rogue: bool = False, **kw) -> zenoh.Session:
                return open_(config("acl_peer.json5", certs, role, acl=False if rogue else acl, **kw))

            # the world listens on the well-known endpoint; the others find each other by gossip
            world = member("world", listen=[ep])
        else:
            # the router carries the ACL; clients (tls_client.json5, no ACL) listen on nothing
            open_(config("acl_router.json5", certs, "router", listen=[ep], acl=acl))

            def member(role: str, *, rogue: bool = False, **kw) -> zenoh.Session:
                return open_(config("tls_client.json5", certs, role, **kw))

            world = member("world", connect=[ep])
        rover = member("rover-0", connect=[ep])
        stack.enter_context(rover.declare_subscriber(k.everything, inbox))
        # (a rogue runs whatever config it likes: its own ACL is off)
        senders = {
            "coordinator": (member("coordinator", connect=[ep]), k.control),
            "world": (world, k.event),
            "rover-1": (member("rover-1", rogue=True, connect=[ep]), k.obs(1)),
            "recorder": (member("recorder", rogue=True, connect=[ep]), k.stats("recorder")),
        }
        attempts = {"cmd": k.cmd(0), "vision": k.vision(0)}
        for who, (session, sentinel) in senders.items():
            drive(session, who, attempts, sentinel, inbox)
        # presence: the rogue rover claims to be the coordinator and the world, then itself.
        # Its own token is seen live or in the history answer; a put sent after that comes
        # behind either on the same link, so when it is in, every token that passed is too.
        alive: set[str] = set()
        seen = threading.Event()

        def on_token(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                alive.add(str(sample.key_expr))
                if str(sample.key_expr) == k.alive("rover/1"):
                    seen.set()

        stack.enter_context(rover.liveliness().declare_subscriber(k.all_alive, on_token, history=True))
        rogue = senders["rover-1"][0]
        for role in ("coordinator", "world", "rover/1"):
            stack.enter_context(rogue.liveliness().declare_token(k.alive(role)))
        assert seen.wait(10), "the rogue's own liveliness token never arrived"
        rogue.put(k.obs(1), "rover-1|sentinel|tokens")
        assert inbox.wait(lambda p: p == "rover-1|sentinel|tokens", 10)
    allowed = {("coordinator", "cmd"), ("world", "vision")}
    everything = {(who, kind) for who in senders for kind in attempts}
    assert inbox.tried() == (allowed if acl else everything)
    claimed = {k.alive(role) for role in ("coordinator", "world")}
    assert alive == {k.alive("rover/1")} | (set() if acl else claimed)


def test_tls_sessions_exchange_over_mutual_tls(certs):
    """A TLS router (tls_router.json5) and two TLS clients (tls_client.json5) with the
    generated certificates: a put goes from one client to the other over tls/127.0.0.1."""
    ep = f"tls/127.0.0.1:{free_port()}"
    key = f"lunar/security/t{os.getpid()}-tls/rover/0/cmd"
    inbox = Inbox()
    with ExitStack() as stack:
        router = stack.enter_context(zenoh.open(config("tls_router.json5", certs, "router", listen=[ep])))
        rover = stack.enter_context(zenoh.open(config("tls_client.json5", certs, "rover-0", connect=[ep])))
        stack.enter_context(rover.declare_subscriber(key, inbox))
        coordinator = stack.enter_context(zenoh.open(config("tls_client.json5", certs, "coordinator", connect=[ep])))
        assert list(coordinator.info.routers_zid()) == [router.zid()]
        deadline = time.monotonic() + 10
        while not inbox.wait(lambda p: p == "over tls", 0.1):
            assert time.monotonic() < deadline, "the put never arrived over TLS"
            coordinator.put(key, "over tls")


def test_tls_refuses_who_cannot_prove_it_belongs(certs, tmp_path):
    """Against a TLS router: a client that does not trust the fleet's CA, one without a
    certificate, and one whose certificate another CA signed all fail to open their session;
    a tcp endpoint is refused by a TLS-only config. A fleet client still connects after them."""
    other = make_certs(tmp_path / "other-ca", 0)  # a CA of the rogue's own and certificates it signed
    ep = f"tls/127.0.0.1:{free_port()}"
    with zenoh.open(config("tls_router.json5", certs, "router", listen=[ep])) as router:
        def client(role, ca=True, cert_dir=certs, root_ca=None) -> zenoh.Config:
            conf = config("tls_client.json5", cert_dir, role, connect=[ep], ca=ca, connect_timeout_ms=0)
            if root_ca is not None:
                conf.insert_json5(TLS + "root_ca_certificate", json.dumps(str(root_ca)))
            return conf

        refused = {
            "no CA (trusts only the system's roots)": client("coordinator", ca=False),
            "no client certificate": client(None),
            "certificate signed by another CA": client("coordinator", cert_dir=other, root_ca=certs / "ca.pem"),
            "trusts another CA only": client("coordinator", cert_dir=other),
        }
        for why, conf in refused.items():
            with pytest.raises(zenoh.ZError):
                zenoh.open(conf).close()
                pytest.fail(f"a client with {why} opened a session")
        with pytest.raises(zenoh.ZError, match="(?i)unsupported protocol"):
            zenoh.open(config("acl_peer.json5", certs, "world", listen=["tcp/127.0.0.1:0"])).close()
        with zenoh.open(client("coordinator")) as ok:
            assert list(ok.info.routers_zid()) == [router.zid()]


def test_acl_configs_agree_and_cover_the_fleet_keys():
    """acl_peer and acl_router carry the same ACL; its rules' key expressions include the
    keys wire.Keys spells (any run name), and rover-0..63 are all subjects."""
    peer, router = shipped("acl_peer.json5"), shipped("acl_router.json5")
    assert peer["access_control"] == router["access_control"]
    acl = peer["access_control"]
    assert acl["enabled"] and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert subjects["rovers"]["cert_common_names"] == [f"rover-{i}" for i in range(64)]
    for prefix in ("lunar/default", "lunar/security/deep/run"):
        k = Keys(prefix)
        owned = {"coordinator-only": [k.cmd(0), k.cmd(63), k.control, k.alive("coordinator")],
                 "world-only": [k.vision(0), k.vision(63), k.start, k.map, k.event, k.result, k.alive("world")],
                 "rovers-only": [k.obs(5), k.act(5), k.alive("rover/5")]}
        for rule, keys in owned.items():
            for key in keys:
                assert any(zenoh.KeyExpr(e).includes(zenoh.KeyExpr(key)) for e in rules[rule]["key_exprs"]), (rule, key)
        for key in [k.everything, k.all_alive, k.stats("rover/1"), k.alive("recorder")] + owned["world-only"]:
            assert zenoh.KeyExpr(rules["fleet"]["key_exprs"][0]).includes(zenoh.KeyExpr(key))
        # nothing of the fleet's own traffic is denied to the role that sends it
        assert not any(zenoh.KeyExpr(e).intersects(zenoh.KeyExpr(k.stats("world")))
                       for r in ("coordinator-only", "world-only", "rovers-only") for e in rules[r]["key_exprs"])
    policies = {p["id"]: p for p in acl["policies"]}
    assert set(policies["members"]["subjects"]) == set(subjects)
    for rule, owner in (("coordinator-only", "coordinator"), ("world-only", "world"), ("rovers-only", "rovers")):
        (policy,) = [p for p in acl["policies"] if rule in p["rules"]]
        assert set(policy["subjects"]) == set(subjects) - {owner}


def test_cert_script_is_idempotent_and_names_the_roles(certs):
    """A second run keeps every file; each certificate's CN is its role, signed by the CA."""
    before = {p.name: p.read_bytes() for p in certs.iterdir()}
    roles = ["coordinator", "world", "recorder", "router", "rover-0", "rover-1"]
    assert set(before) == {"ca.pem", "ca.key"} | {f"{r}.{ext}" for r in roles for ext in ("pem", "key")}
    make_certs(certs)
    assert {p.name: p.read_bytes() for p in certs.iterdir()} == before
    for role in roles:
        out = subprocess.run(["openssl", "x509", "-in", str(certs / f"{role}.pem"), "-noout", "-subject"],
                             check=True, capture_output=True, text=True).stdout
        assert out.strip().endswith(f"CN = {role}") or out.strip().endswith(f"CN={role}"), out
    subprocess.run(["openssl", "verify", "-CAfile", str(certs / "ca.pem")] + [str(certs / f"{r}.pem") for r in roles],
                   check=True, capture_output=True)
    bad = subprocess.run(["bash", str(SCRIPT), str(certs), "two"], capture_output=True, text=True)
    assert bad.returncode == 2 and "N_ROVERS" in bad.stderr


@pytest.mark.parametrize("topology", ["peer", "router"])
def test_launch_secure_runs_a_whole_fleet_over_tls_and_acl(certs, topology, tmp_path):
    """`launch --secure`: every process with its own certificate and the shipped ACL; the fleet
    takes the same actions as in process, and the recording is complete."""
    from coordinator.coordinator import resolve_policy, run_in_process
    from tests.fleet_helpers import load_json, run_cli
    from worldsim.server import run_config

    r = run_cli("launch", "--policy", "bfs", "--episodes", "1", "--secure", str(certs), "--topology", topology,
                "--record", str(tmp_path / "r.mcap"), "--json", str(tmp_path / "s.json"), timeout=180)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "tls (ACL" in r.stdout
    s = load_json(tmp_path / "s.json")
    ref = run_in_process(resolve_policy("bfs"), run_config("paper"), [1000])
    assert s["episodes"][0]["actions"] == ref[0]["actions"] and s["recording"]["ok"]
