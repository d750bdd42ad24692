"""Every learned family, declared once: how its checkpoints are recognised, the class that plays them,
the console commands that train it and the checkpoints shipped in policies/shipped/.

The registry (`policies.registry`: a checkpoint path, the shipped names) and the console
(`lunarfleet.cli`: the training commands and their one-line helps) are projections of `FAMILIES`, so a
new family, command or shipped checkpoint is one row here. This module imports nothing of the networks:
the classes and the training modules are named as strings, and the fleet, `eval` and the demo, which
read this table, run without torch (the `train` extra).
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Any, Callable

from policies.features.ego import FLEET_LAYOUTS

PURE = {"stall_limit": None}  # a guided network alone: no stall breaker (RainbowPolicy's default has one)


@dataclass(frozen=True)
class Command:
    """A console subcommand that trains (or prepares) the family's checkpoints; `module` provides
    `register(subparsers)` and is imported only to run it."""
    name: str
    module: str
    help: str  # its line in `lunarfleet --help`, shown without importing `module`


@dataclass(frozen=True)
class Shipped:
    """A checkpoint in policies/shipped/ under a policy name: `file` played with `options` (keyword
    arguments of the family's class besides the path)."""
    name: str
    file: str
    options: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Family:
    """`recognises(rainbow_config)` says a checkpoint is one of this family's (None: every checkpoint no
    other family claims); `policy` is the class that plays them, as 'module:Class'."""
    name: str
    recognises: Callable[[dict[str, Any]], bool] | None
    policy: str
    commands: tuple[Command, ...] = ()
    shipped: tuple[Shipped, ...] = ()

    def policy_class(self) -> type:
        """The playing class, imported now (NumPy inference: torch is never needed to play)."""
        module, _, attr = self.policy.partition(":")
        return getattr(importlib.import_module(module), attr)


FAMILIES: tuple[Family, ...] = (
    Family("rainbow", None, "policies.learned.rainbow_policy:RainbowPolicy", commands=(
        Command("train", "policies.learned.train",
                "train Rainbow DQN (+APF shaping) with a progress bar, CSV logs and checkpoints"),
        Command("export-policy", "policies.learned.train",
                "slim a training checkpoint (weights + how it was trained) for shipping"),
    ), shipped=(
        Shipped("rainbow", "rainbow_paper.npz"),  # the default: the guided policy below (the end-to-end one missed its targets)
        # the guided policy: a network on belief-greedy's route hints, guided by it, with the stall breaker
        Shipped("rainbow-guided", "rainbow_paper.npz"),
        Shipped("rainbow-pure", "rainbow_paper.npz", PURE),  # the same network alone
        # learned end to end, so that no hand-written policy decides for it: the egocentric belief crop, no planner
        # features, no stall breaker; its observation does not depend on N, so the same network plays paper3
        Shipped("rainbow-e2e", "rainbow_paper_e2e.npz", PURE),
        Shipped("rainbow3-e2e", "rainbow_paper3_e2e.npz", PURE),  # the same recipe trained on paper3
        Shipped("rainbow3", "rainbow_paper3.npz"),
        Shipped("rainbow3-pure", "rainbow_paper3.npz", PURE),
    )),
    Family("mappo", lambda cfg: cfg.get("algo") == "mappo", "policies.learned.mappo_policy:MappoPolicy", commands=(
        Command("train-mappo", "policies.learned.mappo",
                "train the MAPPO baseline (decentralized actors, centralized critic)"),
    ), shipped=(Shipped("mappo", "mappo_paper.npz"),)),
    # one network for 2 to 64 rovers on any map (the egocentric crop's fleet layout), learned from a full-map
    # teacher by DAgger; from 4 rovers a PIBT shield resolves its conflicts (-unshielded: the network alone)
    Family("fleet", lambda cfg: cfg.get("observation") in FLEET_LAYOUTS, "policies.learned.fleet_policy:FleetPolicy", commands=(
        Command("train-fleet", "policies.learned.fleet",
                "train rainbow-fleet (2 to 64 rovers) by DAgger from a full-map teacher"),
    ), shipped=(
        Shipped("rainbow-fleet", "rainbow_fleet.npz"),
        Shipped("rainbow-fleet-unshielded", "rainbow_fleet.npz", {"shield": False}),
    )),
    # POGEMA's task (every agent to its own goal, simultaneous moves, joint_step only): an MLP on each agent's
    # 11x11 window, learned from our refined LaCAM by DAgger, with a CS-PIBT shield (scripts/mapf.sh)
    Family("mapf", lambda cfg: cfg.get("algo") == "mapf-dagger", "policies.learned.mapf_policy:LearnedMapfPolicy",
           shipped=(Shipped("learned-mapf", "learned_mapf.npz"),)),
    # the paper's own experiment (Eq. 12 observation, paper shaping, epsilon-greedy; docs/results.md), trained by
    # `lunarfleet train --base paper-experiment`: best of 3 seeds
    Family("rainbow-paper", lambda cfg: cfg.get("observation") == "paper", "policies.learned.rainbow_policy:RainbowPolicy",
           shipped=(
               Shipped("rainbow-paper", "rainbow_paper_experiment.npz", PURE),
               Shipped("rainbow-paper-none", "rainbow_paper_experiment_none.npz", PURE),  # its no-shaping ablation
           )),
)


def family_of(rainbow_config: dict[str, Any]) -> Family:
    """The family a checkpoint with this `rainbow_config` belongs to: the one that recognises it, else
    the one that takes every other checkpoint."""
    claimed = [f for f in FAMILIES if f.recognises and f.recognises(rainbow_config)]
    return claimed[0] if claimed else next(f for f in FAMILIES if f.recognises is None)
