"""`lunarfleet`: the one console command. Each subcommand lives in its own module,
which provides `register(subparsers)`; this file only lists them."""
from __future__ import annotations

import argparse
import importlib
import sys

from coordinator import served_policy
from policies.base import PolicyError
from policies.checkpoint import TRAIN_EXTRA
from policies.learned.families import FAMILIES
from radio.cli_types import OneLineParser, SubcommandParser
from worldsim.config import ConfigError
from worldsim.maps import MapError

# The training commands need torch (the `train` extra), which takes seconds to import: the command list
# (`lunarfleet --help`) shows them, with their one-line helps, from the learned families' table alone
# (policies/learned/families.py), and a training module is imported only to run its command.
TRAINING_COMMANDS = {c.name: (c.module, c.help) for f in FAMILIES for c in f.commands}  # subcommand -> (module, help)
TRAINING_MODULES = tuple(dict.fromkeys(module for module, _ in TRAINING_COMMANDS.values()))

# module path -> its subcommand names are declared by the module itself
SUBCOMMAND_MODULES = [
    "lunarfleet.launcher",
    "lunarfleet.experiment",
    "lunarfleet.replay",
    "worldsim.server",
    "rover_agent.agent",
    "coordinator.coordinator",
    "radio.recorder",
    "radio.viewer",
    "radio.router",
    "lunarfleet.netns",
    "lunarfleet.demo",
    *TRAINING_MODULES,
    "experiments.evaluate",
    "experiments.report",
    "lunarfleet.dem_import",
    "lunarfleet.certs",
    "lunarfleet.serve_policy",
    "lunarfleet.schemas",
]

# subcommand -> its module, for the commands that must start fast (the fleet's processes, which
# `launch` spawns by the dozen): only that module is imported, not torch behind `train` & co.
FAST_SUBCOMMANDS = {
    "launch": "lunarfleet.launcher",
    "experiment": "lunarfleet.experiment",
    "replay": "lunarfleet.replay",
    "world": "worldsim.server",
    "rover": "rover_agent.agent",
    "coordinator": "coordinator.coordinator",
    "record": "radio.recorder",
    "view": "radio.viewer",
    "router": "radio.router",
    "netns": "lunarfleet.netns",
    "serve-policy": "lunarfleet.serve_policy",
}


def _listed_only(sub: argparse._SubParsersAction, module: str) -> None:
    """The training commands of `module` in the command list, without importing it."""
    for name, (mod, help_text) in TRAINING_COMMANDS.items():
        if mod == module:
            sub.add_parser(name, help=help_text)


def version_text() -> str:
    """`lunarfleet --version`: this package's version and what it runs on, for bug reports."""
    from importlib.metadata import PackageNotFoundError, version

    def of(dist: str) -> str:
        try:
            return version(dist)
        except PackageNotFoundError:
            return "not installed"
    return f"lunarfleet {of('lunarfleet')} (python {sys.version.split()[0]}, eclipse-zenoh {of('eclipse-zenoh')})"


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="lunarfleet",
        description="Lunar Fleet: collaborative lunar-rover planning (Rainbow DQN + APF heuristics) "
                    "as a real multi-process fleet over Zenoh. Run `lunarfleet SUBCOMMAND --help` for each.",
    )
    parser.add_argument("--version", action="version", version=version_text(),
                        help="print the version (and Python's and Zenoh's) and exit")
    sub = parser.add_subparsers(dest="command", metavar="SUBCOMMAND", parser_class=SubcommandParser)
    for mod in [only] if only else SUBCOMMAND_MODULES:
        if mod in TRAINING_MODULES and only is None:
            _listed_only(sub, mod)
            continue
        try:
            module = importlib.import_module(mod)
        except ModuleNotFoundError as e:
            if mod in TRAINING_MODULES and e.name == "torch":
                raise TorchMissing from None
            raise
        module.register(sub)
    return parser


class TorchMissing(Exception):
    """A training command was asked for and torch is not installed."""


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv == ["--version"]:  # without importing every subcommand
        print(version_text())
        return 0
    first = argv[0] if argv else None
    only = FAST_SUBCOMMANDS.get(first) or (TRAINING_COMMANDS[first][0] if first in TRAINING_COMMANDS else None)
    try:
        parser = build_parser(only)
    except TorchMissing:
        print(f"lunarfleet {first}: training needs torch, which is not installed: {TRAIN_EXTRA} "
              f"(the fleet, eval and the demo run without it)", file=sys.stderr)
        return 2
    args = parser.parse_args(argv)
    served_policy.register()  # `zenoh:KEY` names a policy wherever one is named
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (ConfigError, MapError, PolicyError) as e:  # a world that cannot be, a policy that failed: one line
        print(f"lunarfleet {args.command}: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
