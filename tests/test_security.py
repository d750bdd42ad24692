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

from tests.fleet_helpers import ROOT, free_port, run_cli
from radio.acl import fleet_acl, with_fleet_acl, write_fleet_configs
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
    conf = zenoh.Config.from_json5((CONFIGS / name).read_text() if "/" not in name else Path(name).read_text())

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


def fleet_config(name: str, certs: Path, role: str | None, **kw) -> zenoh.Config:
    """A shipped ACL config with the ACL generated for the test fleet (2 rovers), as launch writes it."""
    out = certs.parent / f"{certs.name}-acl"
    if not (out / name).exists():
        write_fleet_configs(CONFIGS, out, 2)
    return config(str(out / name), certs, role, **kw)


@pytest.mark.parametrize("topology", ["peer", "router"])
@pytest.mark.parametrize("acl", [True, False], ids=["acl", "no-acl"])
def test_each_certificate_speaks_only_for_its_own_role_and_rover(certs, topology, acl):
    """Under the generated ACL, the recorder's session (it subscribes to everything) gets from the
    coordinator only its command and control, from the world only its vision, and from a rogue
    holding rover 1's certificate (its own ACL off) only rover 1's act and stats: not rover 0's act
    or report, no command, vision, control or the world's stats. Rover 0's session is not sent
    rover 1's vision. The rogue's liveliness tokens claiming the coordinator, the world or rover 0
    do not arrive. Without the ACL (access_control off) all of them arrive."""
    k = Keys(f"lunar/security/t{os.getpid()}-{topology}-{int(acl)}")
    ep = f"tls/127.0.0.1:{free_port()}"
    inbox, rover_inbox = Inbox(), Inbox()
    with ExitStack() as stack:
        def open_(conf: zenoh.Config) -> zenoh.Session:
            return stack.enter_context(zenoh.open(conf))

        if topology == "peer":
            # every fleet session carries the ACL and enforces it on what comes in
            def member(role: str, *, rogue: bool = False, **kw) -> zenoh.Session:
                return open_(fleet_config("acl_peer.json5", certs, role, acl=False if rogue else acl, **kw))

            # the world listens on the well-known endpoint; the others find each other by gossip
            world = member("world", listen=[ep])
        else:
            # the router carries the ACL; clients (tls_client.json5, no ACL) listen on nothing
            open_(fleet_config("acl_router.json5", certs, "router", listen=[ep], acl=acl))

            def member(role: str, *, rogue: bool = False, **kw) -> zenoh.Session:
                return open_(config("tls_client.json5", certs, role, **kw))

            world = member("world", connect=[ep])
        recorder = member("recorder", connect=[ep])
        stack.enter_context(recorder.declare_subscriber(k.everything, inbox))
        rover = member("rover-0", connect=[ep])
        stack.enter_context(rover.declare_subscriber(k.everything, rover_inbox))
        # (a rogue runs whatever config it likes: its own ACL is off)
        senders = {
            "coordinator": (member("coordinator", connect=[ep]), k.control),
            "world": (world, k.event),
            "rover-1": (member("rover-1", rogue=True, connect=[ep]), k.obs(1)),
        }
        attempts = {"cmd": k.cmd(0), "vision": k.vision(0), "act0": k.act(0), "obs0": k.obs(0), "act1": k.act(1),
                    "control": k.control, "stats-world": k.stats("world"), "stats-rover1": k.stats("rover/1")}
        for who, (session, sentinel) in senders.items():
            drive(session, who, attempts, sentinel, inbox)
        # rover 1's vision then rover 0's, from the world: rover 0's arrives behind the other on the same link
        world.put(k.vision(1), "world|vision1|0")
        deadline = time.monotonic() + 10
        while not rover_inbox.wait(lambda p: p == "world|vision0|x", 0.1):
            assert time.monotonic() < deadline, "rover 0 never got its own vision"
            world.put(k.vision(0), "world|vision0|x")
        # presence: the rogue rover claims the coordinator, the world and rover 0, then itself.
        alive: set[str] = set()
        seen = threading.Event()

        def on_token(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                alive.add(str(sample.key_expr))
                if str(sample.key_expr) == k.alive("rover/1"):
                    seen.set()

        stack.enter_context(recorder.liveliness().declare_subscriber(k.all_alive, on_token, history=True))
        rogue = senders["rover-1"][0]
        for role in ("coordinator", "world", "rover/0", "rover/1"):
            stack.enter_context(rogue.liveliness().declare_token(k.alive(role)))
        assert seen.wait(10), "the rogue's own liveliness token never arrived"
        rogue.put(k.obs(1), "rover-1|sentinel|tokens")
        assert inbox.wait(lambda p: p == "rover-1|sentinel|tokens", 10)
    allowed = {("coordinator", "cmd"), ("coordinator", "control"), ("world", "vision"), ("world", "stats-world"),
               ("rover-1", "act1"), ("rover-1", "stats-rover1")}
    everything = {(who, kind) for who in senders for kind in attempts}
    assert {t for t in inbox.tried() if t[1] in attempts} == (allowed if acl else everything)
    assert ("world", "vision1") not in rover_inbox.tried() if acl else ("world", "vision1") in rover_inbox.tried()
    claimed = {k.alive(role) for role in ("coordinator", "world", "rover/0")}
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


@pytest.mark.parametrize("n_rovers", [2, 100])
def test_generated_acl_binds_each_role_and_rover_to_its_own_keys(n_rovers):
    """fleet_acl(N) for any N (no upper bound): each rover's subject may put only its own rover's
    obs, act, liveliness and stats, and is sent only its own vision and command; the fixed roles
    put only their own keys; the shipped files carry the same transport and the ACL for no rover."""
    peer, router = shipped("acl_peer.json5"), shipped("acl_router.json5")
    assert peer["access_control"] == router["access_control"] == fleet_acl(0)
    acl = json5.loads(with_fleet_acl((CONFIGS / "acl_peer.json5").read_text(), n_rovers))["access_control"]
    assert acl["enabled"] and acl["default_permission"] == "deny"
    assert not any(r["permission"] == "deny" for r in acl["rules"])  # nothing to override: only allows
    rules = {r["id"]: r for r in acl["rules"]}

    def puts(subject: str) -> list[str]:
        return [e for p in acl["policies"] if subject in p["subjects"] for r in p["rules"]
                if "ingress" in rules[r]["flows"] and "put" in rules[r]["messages"] for e in rules[r]["key_exprs"]]

    def gets(subject: str) -> list[str]:
        return [e for p in acl["policies"] if subject in p["subjects"] for r in p["rules"]
                if "egress" in rules[r]["flows"] and "put" in rules[r]["messages"] for e in rules[r]["key_exprs"]]

    def covered(exprs: list[str], key: str) -> bool:
        return any(zenoh.KeyExpr(e).includes(zenoh.KeyExpr(key)) for e in exprs)

    assert {s["id"] for s in acl["subjects"]} == {"coordinator", "world", "recorder", "viewer"} | {
        f"rover-{i}" for i in range(n_rovers)}
    for prefix in ("lunar/default", "lunar/security/deep/run"):
        k = Keys(prefix)
        owned = {"coordinator": [k.cmd(0), k.cmd(n_rovers - 1), k.control, k.values, k.alive("coordinator"),
                                 k.stats("coordinator")],
                 "world": [k.vision(0), k.vision(n_rovers - 1), k.start, k.map, k.event, k.result, k.sync, k.backfill,
                           k.alive("world"), k.stats("world")],
                 "recorder": [k.recorder_ack, k.alive("recorder"), k.stats("recorder")],
                 "viewer": []}  # it only listens
        for i in (0, n_rovers - 1):
            owned[f"rover-{i}"] = [k.obs(i), k.act(i), k.alive(f"rover/{i}"), k.stats(f"rover/{i}")]
        every = [key for keys in owned.values() for key in keys]
        for subject, mine in owned.items():
            for key in every:
                assert covered(puts(subject), key) == (key in mine), (subject, key)
        for i in (0, n_rovers - 1):
            other = (i + 1) % n_rovers
            assert covered(gets(f"rover-{i}"), k.vision(i)) and covered(gets(f"rover-{i}"), k.cmd(i))
            assert not covered(gets(f"rover-{i}"), k.vision(other)) and not covered(gets(f"rover-{i}"), k.obs(other))
            assert not covered(gets(f"rover-{i}"), k.stats(f"rover/{other}")) and not covered(gets(f"rover-{i}"), k.backfill)
            assert covered(gets("recorder"), k.vision(other)) and covered(gets("world"), k.act(i))
            assert covered(gets("viewer"), k.vision(other)) and covered(gets("viewer"), k.values)


def test_cert_script_is_idempotent_and_names_the_roles(certs):
    """A second run keeps every file; each certificate's CN is its role, signed by the CA."""
    before = {p.name: p.read_bytes() for p in certs.iterdir()}
    roles = ["coordinator", "world", "recorder", "router", "viewer", "rover-0", "rover-1"]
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
    from experiments.evaluate import run_episode
    from policies.registry import load_policy
    from tests.fleet_helpers import load_json, run_cli
    from worldsim.run import run_config

    r = run_cli("launch", "--policy", "bfs", "--episodes", "1", "--secure", str(certs), "--topology", topology,
                "--record", str(tmp_path / "r.mcap"), "--json", str(tmp_path / "s.json"), timeout=180)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "tls (ACL" in r.stdout
    s = load_json(tmp_path / "s.json")
    ref = run_episode(load_policy("bfs"), run_config("paper"), 1000, blender_sync=True)
    assert s["episodes"][0]["actions"] == ref["actions"] and s["recording"]["ok"]


def test_live_view_of_a_secure_fleet(certs, tmp_path):
    """`launch --secure --live`: the viewer presents its own certificate and the ACL lets it listen
    and nothing more; a Foxglove client sees the map, the scenes and the policy's values, and the
    recording under the same ACL holds the coordinator's values (its `coord/values` is allowed)."""
    import uuid

    from radio.mcap_reader import read_recording
    from tests.fleet_helpers import load_json, lunarfleet
    from tests.foxglove_client import Client

    port = free_port()
    proc = lunarfleet("launch", "--run", f"s{uuid.uuid4().hex[:10]}", "--episodes", "2", "--secure", str(certs),
                      "--live", str(port), "--record", str(tmp_path / "r.mcap"), "--json", str(tmp_path / "s.json"))
    client = Client(f"ws://127.0.0.1:{port}")
    reader = client.read()
    out, _ = proc.communicate(timeout=180)
    assert proc.returncode == 0, out
    reader.join(timeout=30)
    s = load_json(tmp_path / "s.json")
    assert s["recording"]["ok"] and not s["problems"]
    assert client.topic("/map") and client.topic("/scene")
    assert len(client.topic("/values")) >= s["episodes"][-1]["metrics"]["decisions"]  # the last episode whole, at least
    assert len(read_recording(tmp_path / "r.mcap").by_kind("values")) == s["decisions"]


def test_secure_live_needs_the_viewers_certificate(certs, tmp_path):
    partial = tmp_path / "old-certs"
    shutil.copytree(certs, partial)
    (partial / "viewer.pem").unlink()
    r = run_cli("launch", "--secure", str(partial), "--live", "0", timeout=60)
    assert r.returncode == 2 and "no viewer.pem" in r.stderr and "lunarfleet certs" in r.stderr, r.stderr
