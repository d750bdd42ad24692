"""`lunarfleet certs DIR --rovers N`: test certificates for a fleet of N rovers
(scripts/make_test_certs.sh: a CA, one key + certificate per role, CN = the role) and the
ACL configs bound to them (radio/acl.py: rover i's certificate speaks only for rover i):
DIR/acl_peer.json5 and DIR/acl_router.json5, rewritten on every call so they always name
the rovers asked for. docs/security.md.

    lunarfleet certs certs --rovers 4
"""
from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

from radio.acl import write_fleet_configs
from radio.cli_types import positive_int
from radio.lifecycle import add_subcommand
from radio.session import CONFIG_DIR

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "make_test_certs.sh"


def make_certs(directory: Path, n_rovers: int) -> None:
    """Certificates for the roles and rovers 0..n-1 (kept where they exist); RuntimeError in one line."""
    if shutil.which("openssl") is None or shutil.which("bash") is None:
        raise RuntimeError("openssl and bash are needed to make the test certificates")
    if not SCRIPT.is_file():
        raise RuntimeError(f"{SCRIPT} not found (run from a checkout of the repository)")
    r = subprocess.run(["bash", str(SCRIPT), str(directory), str(n_rovers)], capture_output=True, text=True)
    if r.returncode:
        raise RuntimeError(f"{SCRIPT.name} failed: {(r.stderr.strip().splitlines() or ['?'])[-1]}")


def run(args: argparse.Namespace) -> int:
    try:
        make_certs(args.dir, args.rovers)
    except RuntimeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for path in write_fleet_configs(CONFIG_DIR, args.dir, args.rovers):
        print(f"wrote {path} (ACL for rover-0 .. rover-{args.rovers - 1})")
    return 0


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("dir", type=Path, help="where the certificates and the ACL configs go")
    p.add_argument("--rovers", type=positive_int, default=2, help="fleet size: rover-0 .. rover-<N-1> (default 2)")
    p.set_defaults(func=run)


def register(sub: argparse._SubParsersAction) -> None:
    add_subcommand(sub, "certs", "make test certificates and the per-rover ACL configs for a fleet", __doc__,
                   configure_parser)
