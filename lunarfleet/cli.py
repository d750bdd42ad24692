"""`lunarfleet`: the one console command. Each subcommand lives in its own module,
which provides `register(subparsers)`; this file only lists them."""
from __future__ import annotations

import argparse
import importlib
import sys

from coordinator import served_policy
from policies.base import PolicyError
from policies.checkpoint import TRAIN_EXTRA
from radio.cli_types import OneLineParser, SubcommandParser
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
    "radio.viewer",
    "radio.router",
    "lunarfleet.netns",
    "lunarfleet.demo",
    "policies.learned.train",
    "experiments.evaluate",
    "policies.learned.mappo",
    "experiments.report",
    "lunarfleet.dem_import",
    "lunarfleet.certs",
    "lunarfleet.serve_policy",
    "lunarfleet.schemas",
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
    "view": "radio.viewer",
    "router": "radio.router",
    "netns": "lunarfleet.netns",
    "serve-policy": "lunarfleet.serve_policy",
}


# modules that need torch (the `train` extra), and the subcommands they register
TRAINING_MODULES = {"policies.learned.train": ("train", "export-policy"), "policies.learned.mappo": ("train-mappo",)}


def _needs_torch(sub: argparse._SubParsersAction, names: tuple[str, ...]) -> None:
    """Without torch the training subcommands still exist, and say in one line what to install."""
    for name in names:
        sub.add_parser(name, help=f"(needs the train extra: {TRAIN_EXTRA})")
        _WITHOUT_TORCH.add(name)


_WITHOUT_TORCH: set[str] = set()  # training subcommands registered as placeholders (torch missing)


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
        try:
            module = importlib.import_module(mod)
        except ModuleNotFoundError as e:
            if mod in TRAINING_MODULES and e.name == "torch":
                _needs_torch(sub, TRAINING_MODULES[mod])
                continue
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv == ["--version"]:  # without importing every subcommand
        print(version_text())
        return 0
    parser = build_parser(FAST_SUBCOMMANDS.get(argv[0]) if argv else None)
    if argv and argv[0] in _WITHOUT_TORCH:
        print(f"lunarfleet {argv[0]}: training needs torch, which is not installed: {TRAIN_EXTRA} "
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
