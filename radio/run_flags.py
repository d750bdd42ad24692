"""The run flags every fleet process must agree on, declared once.

Each process's parser takes them from here, as zenoh-python's examples take their session flags
from `examples/common/common.py`, and the launchers (`lunarfleet launch`, `lunarfleet netns`)
spell a child's command line from the same table (`run_argv`): a new fleet-wide flag is one
entry in `RUN_FLAGS`, not an edit in every process and every launcher.
"""
from __future__ import annotations

import argparse
from collections.abc import Collection, Mapping
from dataclasses import dataclass, field
from typing import Any

from .cli_types import positive_int, positive_ms, positive_s

WORLD, ROVER, COORDINATOR = "world", "rover", "coordinator"
FLEET = frozenset({WORLD, ROVER, COORDINATOR})
RESENDERS = frozenset({WORLD, COORDINATOR})
RESENT = {WORLD: "visions", COORDINATOR: "a command"}  # what each re-sender re-sends, for its help
CENTRALIZED, DECENTRALIZED = "centralized", "decentralized"
FLEET_MODES = (CENTRALIZED, DECENTRALIZED)

# the groups of `lunarfleet launch --help`, in the order it shows them (what a first run needs first); each run
# flag launch offers names its group here, beside its other launch options
WHAT_TO_RUN, POLICY, FAULTS, OUTPUT, HOSTS, TUNING = LAUNCH_GROUPS = (
    "what to run", "the policy", "faults", "recording and viewing", "many hosts and security", "protocol tuning")


@dataclass(frozen=True)
class RunFlag:
    """One flag of the run: the processes that take it and argparse's keywords for it (a `{resent}`
    in the help names what the process re-sends)."""

    flag: str
    roles: frozenset[str]
    options: Mapping[str, Any] = field(default_factory=dict)
    # what `lunarfleet launch` offers in place of `options` (merged over them); None: launch decides
    # the value itself and offers no flag
    launcher: Mapping[str, Any] | None = field(default_factory=dict)
    # the launcher's own spelling of the flag, where the processes' is taken by Zenoh's (-m/--mode)
    launcher_flag: str | None = None
    # where `lunarfleet launch --help` shows it (LAUNCH_GROUPS): protocol tuning unless the entry names another
    group: str = TUNING

    @property
    def dest(self) -> str:
        return self.flag.removeprefix("--").replace("-", "_")


# the floor of the adaptive re-send timeout: low enough that a loss costs about the link's own round trip
# (1.5x its median), not a fixed 50 ms (`large64` under 10% loss: benchmarks/results/large_fleet_loss.json)
RTO_MIN_MS = 5.0


RUN_FLAGS: tuple[RunFlag, ...] = (
    RunFlag("--preset", FLEET, {"default": "paper", "help": "the world (worldsim/config.py)"}, group=WHAT_TO_RUN),
    RunFlag("--rovers", FLEET, {"type": positive_int, "help": "number of rovers (default: the preset's)"},
            group=WHAT_TO_RUN),
    RunFlag("--expect-recorder", FLEET, {"action": "store_true",
                                         "help": "wait for the recorder before sending anything"}, launcher=None),
    RunFlag("--start-timeout", FLEET, {"type": positive_s, "default": 30.0,
                                       "help": "seconds to wait for the other processes after the last one came up"},
            launcher={"default": None, "help": "seconds the processes wait for each other after the last one came up "
                                               "(default 30 + N/2)"}),
    RunFlag("--rto-ms", RESENDERS, {"type": positive_ms, "default": 200.0,
                                    "help": "first timeout before re-sending {resent}"},
            launcher={"default": None, "help": "first retransmission timeout of the world and the coordinator "
                                               "(default 200; then adaptive, RFC 6298)"}),
    RunFlag("--rto-min-ms", RESENDERS, {"type": positive_ms, "default": RTO_MIN_MS,
                                        "help": "the adaptive timeout never goes below this"},
            launcher={"default": None, "help": f"the floor of the world's and the coordinator's adaptive re-send "
                                               f"timeout (default {RTO_MIN_MS:g}, or --rto-ms if lower)"}),
    RunFlag("--rto-max-ms", RESENDERS, {"type": positive_ms, "default": 1000.0,
                                        "help": "nor above this (each timeout backs off 1.5x up to it)"}, launcher=None),
    # the processes' -m/--mode is Zenoh's session mode (SPEC §6): the fleet's mode is --fleet-mode there
    RunFlag("--fleet-mode", FLEET, {"choices": FLEET_MODES, "default": CENTRALIZED,
                                    "help": "who runs the policy: the coordinator (centralized, the paper's) or each "
                                            "rover on its own vision and the other rovers' shares (decentralized)"},
            launcher={"default": None, "help": "centralized (default, the paper's): the coordinator runs the policy; "
                                               "decentralized: each rover runs it on its own vision and the other "
                                               "rovers' shares (docs/fleet.md)"}, launcher_flag="--mode",
            group=WHAT_TO_RUN),
    RunFlag("--share-wait", frozenset({ROVER}), {
        "type": positive_s, "default": 0.1,
        "help": "decentralized mode: at its turn a rover waits this long for the other rovers' shares of the earlier "
                "decisions, then decides on what it has (a stale decision, counted with its age; default 100ms)"},
            launcher={"default": None}),
    RunFlag("--no-blender-sync", frozenset({COORDINATOR, ROVER}), {
        "action": "store_true", "help": "send the policy's actions unchanged (no blender guard)"}, group=POLICY),
    RunFlag("--policy-timeout", frozenset({COORDINATOR, ROVER}), group=POLICY, options={
        # the default is the world's (policies.base.default_policy_timeout, eval's too): the radio imports no policy
        "type": positive_s, "default": None,
        "help": "a decision that takes the policy longer than this stops the run safely, with one line naming the "
                "policy and the decision (default: 1.5s on worlds of up to 64x64 cells: paper, paper3, large16; "
                "10s beyond: large64; far above the slowest shipped policy's worst decision; a reset is not timed)"}),
)


def add_run_args(p: argparse.ArgumentParser, role: str, presets: Collection[str]) -> None:
    """The run flags `role` takes; `presets` are the world's names (the radio knows no world)."""
    for f in RUN_FLAGS:
        if role in f.roles:
            options = dict(f.options, help=f.options["help"].format(resent=RESENT.get(role, "")))
            if f.flag == "--preset":
                options["choices"] = sorted(presets)
            p.add_argument(f.flag, **options)


def add_launcher_args(groups: Mapping[str, argparse._ArgumentGroup], presets: Collection[str]) -> None:
    """The run flags a launcher offers, to pass on to its children (`run_argv`), each into its help
    group of `groups` (by LAUNCH_GROUPS' titles)."""
    for f in RUN_FLAGS:
        if f.launcher is not None:
            options = dict(f.options) | dict(f.launcher)
            options["help"] = options["help"].format(resent="visions and commands")
            if f.flag == "--preset":
                options["choices"] = sorted(presets)
            names = (f.launcher_flag, f.flag) if f.launcher_flag else (f.flag,)
            groups[f.group].add_argument(*names, dest=f.dest, **options)


def run_values(source: object, **decided: Any) -> dict[str, Any]:
    """Every run flag's value by its dest: `source`'s attribute of that name (a launcher's
    options), overridden by what the launcher decided itself."""
    return {f.dest: getattr(source, f.dest, None) for f in RUN_FLAGS} | decided


def run_argv(role: str, values: Mapping[str, Any]) -> list[str]:
    """The run flags of `role`'s command line, in declaration order; a value None or False is left
    out (the process's own default), True is the bare flag."""
    out: list[str] = []
    for f in RUN_FLAGS:
        value = values.get(f.dest)
        if role in f.roles and value is not None and value is not False:
            out += [f.flag] if value is True else [f.flag, str(value)]
    return out


def launcher_rto_min_ms(args: argparse.Namespace) -> float:
    """The re-senders' timeout floor that a launcher's --rto-ms / --rto-min-ms give them (it follows an
    initial timeout set below it); ValueError naming the flags if the timeouts do not fit together."""
    default = {f.dest: f.options.get("default") for f in RUN_FLAGS}
    init = args.rto_ms or default["rto_ms"]
    floor = args.rto_min_ms or min(RTO_MIN_MS, init)
    rto_of(argparse.Namespace(rto_ms=init, rto_min_ms=floor, rto_max_ms=default["rto_max_ms"]))
    return floor


def rto_of(args: argparse.Namespace) -> tuple[float, float, float]:
    """(initial, min, max) in s; ValueError naming the flags if they do not fit."""
    init, lo, hi = args.rto_ms / 1e3, args.rto_min_ms / 1e3, args.rto_max_ms / 1e3
    if not 0 < lo <= init <= hi:
        raise ValueError(f"--rto-min-ms {args.rto_min_ms} <= --rto-ms {args.rto_ms} <= --rto-max-ms {args.rto_max_ms} "
                         "must hold, all > 0")
    return init, lo, hi
