"""A Zenoh router in a Python session, for multi-host fleets: what the other processes
connect to (`-m client -e ...`) when they cannot reach each other directly.

    python -m radio.router -l tcp/0.0.0.0:7447      # or: lunarfleet router
"""
from __future__ import annotations

import argparse
import sys
import time
from contextlib import ExitStack

from .lifecycle import run_process
from .session import DEFAULT_ENDPOINT, add_zenoh_args, build_config, open_session


def run(args: argparse.Namespace) -> int:
    """A Zenoh router in a Python session, until SIGINT / SIGTERM."""
    def work(closing: ExitStack) -> None:
        args.mode = "router"
        conf = build_config(args, listen_default=[DEFAULT_ENDPOINT])
        session = open_session(conf, "router")
        closing.callback(session.close)
        print(f"READY router {session.zid()} listening on {conf.get_json('listen/endpoints')}", flush=True)
        while True:
            time.sleep(3600)

    return run_process(args.verbose, work, on_shutdown=lambda _: 0)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("router", help="run a Zenoh router (Python session in router mode) for multi-host fleets",
                       description=run.__doc__)
    add_zenoh_args(p)
    p.set_defaults(func=run)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m radio.router", description=run.__doc__)
    add_zenoh_args(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
