"""`lunarfleet`: the one console command. Each subcommand lives in its own module,
which provides `register(subparsers)`; this file only lists them."""
from __future__ import annotations

import argparse
import importlib
import sys

from worldsim.config import ConfigError
from worldsim.maps import MapError

# module path -> its subcommand names are declared by the module itself
SUBCOMMAND_MODULES = [
    "lunarfleet.launch",
    "lunarfleet.experiment",
    "lunarfleet.replay",
    "worldsim.server",
    "rover_agent.agent",
    "coordinator.coordinator",
    "radio.recorder",
    "radio.router",
    "lunarfleet.netns",
    "lunarfleet.demo",
    "policies.train",
    "policies.evaluate",
    "policies.mappo",
    "policies.report",
    "lunarfleet.dem",
]

# subcommand -> its module, for the commands that must start fast (the fleet's processes, which
# `launch` spawns by the dozen): only that module is imported, not torch behind `train` & co.
FAST_SUBCOMMANDS = {
    "launch": "lunarfleet.launch",
    "experiment": "lunarfleet.experiment",
    "replay": "lunarfleet.replay",
    "world": "worldsim.server",
    "rover": "rover_agent.agent",
    "coordinator": "coordinator.coordinator",
    "record": "radio.recorder",
    "router": "radio.router",
    "netns": "lunarfleet.netns",
}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lunarfleet",
        description="Lunar Fleet: collaborative lunar-rover planning (Rainbow DQN + APF heuristics) "
                    "as a real multi-process fleet over Zenoh. Run `lunarfleet SUBCOMMAND --help` for each.",
    )
    sub = parser.add_subparsers(dest="command", metavar="SUBCOMMAND")
    for mod in [only] if only else SUBCOMMAND_MODULES:
        importlib.import_module(mod).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser(FAST_SUBCOMMANDS.get(argv[0]) if argv else None)
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (ConfigError, MapError) as e:  # a world that cannot be: one line, not a traceback
        print(f"lunarfleet {args.command}: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
