"""A Zenoh router in a Python session, for multi-host fleets: what the other processes
connect to (`-m client -e ...`) when they cannot reach each other directly.

    python -m radio.router -l tcp/0.0.0.0:7447      # or: lunarfleet router
"""
from __future__ import annotations

import argparse
import sys
import time
from contextlib import ExitStack

from .lifecycle import add_subcommand, main_of, run_process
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

    return run_process("router", args.verbose, work)


def configure_parser(p: argparse.ArgumentParser) -> None:
    add_zenoh_args(p, decision_loop=False)
    p.set_defaults(func=run)


def register(sub: argparse._SubParsersAction) -> None:
    add_subcommand(sub, "router", "run a Zenoh router (Python session in router mode) for multi-host fleets",
                   __doc__, configure_parser)


def main(argv: list[str] | None = None) -> int:
    return main_of("python -m radio.router", __doc__, configure_parser, argv)


if __name__ == "__main__":
    sys.exit(main())
