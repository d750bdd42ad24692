"""Load any policy by name or checkpoint path — the only way the evaluator, the coordinator
and the experiments get one."""
from __future__ import annotations

from pathlib import Path
from typing import Callable

from policies.base import Policy

SHIPPED_DIR = Path(__file__).parent / "shipped"


def _bfs() -> Policy:
    from policies.planners.bfs import GreedyBFSPolicy
    return GreedyBFSPolicy()


def _belief_greedy() -> Policy:
    from policies.planners.belief_greedy import BeliefGreedyPolicy
    return BeliefGreedyPolicy()


def _astar() -> Policy:
    from policies.planners.astar import MultiAgentAStar
    return MultiAgentAStar()


def _shipped(name: str, pure: bool = False) -> Callable[[], Policy]:
    def make() -> Policy:
        from policies.learned.rainbow_policy import STALL_LIMIT, RainbowPolicy
        return RainbowPolicy(SHIPPED_DIR / f"{name}.npz", stall_limit=None if pure else STALL_LIMIT)
    return make


def _pibt(belief: bool) -> Callable[[], Policy]:
    def make() -> Policy:
        from policies.planners.pibt import BeliefPibtPolicy, PibtPolicy
        return BeliefPibtPolicy() if belief else PibtPolicy()
    return make


def _memoryless(name: str) -> Callable[[], Policy]:
    def make() -> Policy:
        from policies.planners.memoryless import ApfDescentPolicy, WindowPlannerPolicy
        return {"apf-descent": ApfDescentPolicy, "window-planner": WindowPlannerPolicy}[name]()
    return make


def _mappo() -> Policy:
    from policies.learned.mappo_policy import MappoPolicy
    return MappoPolicy(SHIPPED_DIR / "mappo_paper.npz")


BUILTIN: dict[str, Callable[[], Policy]] = {
    "bfs": _bfs,
    "astar": _astar,
    # many rovers, where A* runs out of memory: PIBT rounds on the full map, and the same planner on what the
    # fleet has seen
    "pibt": _pibt(belief=False),
    "belief-pibt": _pibt(belief=True),
    "belief-greedy": _belief_greedy,
    "rainbow": _shipped("rainbow_paper"),  # the default: the guided policy below (the end-to-end one missed its targets)
    # the guided policy: a network on belief-greedy's route hints, guided by it, with the stall breaker
    "rainbow-guided": _shipped("rainbow_paper"),
    "rainbow-pure": _shipped("rainbow_paper", pure=True),  # the same network alone
    # learned end to end, so that no hand-written policy decides for it: the egocentric belief crop, no planner
    # features, no stall breaker;
    # its observation does not depend on N, so the same network plays paper3
    "rainbow-e2e": _shipped("rainbow_paper_e2e", pure=True),
    "rainbow3-e2e": _shipped("rainbow_paper3_e2e", pure=True),  # the same recipe trained on paper3
    "rainbow3": _shipped("rainbow_paper3"),
    "rainbow3-pure": _shipped("rainbow_paper3", pure=True),
    "mappo": _mappo,
    "apf-descent": _memoryless("apf-descent"),  # hand-written, memoryless, Eq. 12 information only
    "window-planner": _memoryless("window-planner"),
    # the paper's own experiment (Eq. 12, paper shaping, epsilon-greedy; docs/results.md): best of 3 seeds
    "rainbow-paper": _shipped("rainbow_paper_experiment", pure=True),
    "rainbow-paper-none": _shipped("rainbow_paper_experiment_none", pure=True),  # its no-shaping ablation
}


# the best shipped policy per preset (docs/results.md): the learned one where one is trained for it
PRESET_DEFAULTS = {"paper": "rainbow", "paper3": "rainbow3-e2e", "large16": "pibt", "large64": "pibt"}
PLANNER = "pibt"  # plays any world its memory budget admits


def defaults_text() -> str:
    """PRESET_DEFAULTS for --help: 'paper: rainbow, paper3: ...'."""
    return ", ".join(f"{k}: {v}" for k, v in PRESET_DEFAULTS.items())


def default_policy(preset_name: str, cfg) -> str:
    """The preset's best shipped policy if it fits `cfg` (a preset with overrides may not), else the planner."""
    name = PRESET_DEFAULTS.get(preset_name, PLANNER)
    try:
        check_fits(load_policy(name), name, cfg)
    except ValueError:
        return PLANNER
    return name


def check_fits(policy: Policy, spec: str, cfg) -> None:
    """Let the policy refuse `cfg` in one line that names the fix."""
    if not hasattr(policy, "check_world"):
        return
    try:
        policy.check_world(cfg)
    except ValueError as e:
        fix = (f"use --policy {PLANNER} for this world" if spec != PLANNER
               else "use fewer rovers or a smaller grid")
        raise ValueError(f"{spec}: {e}; {fix}") from None


def known_policies() -> list[str]:
    return sorted(BUILTIN)


def load_policy(name_or_path: str) -> Policy:
    """A built-in policy by name, or a Rainbow/MAPPO checkpoint by path."""
    if name_or_path in BUILTIN:
        return BUILTIN[name_or_path]()
    p = Path(name_or_path)
    if p.suffix in (".pt", ".pth", ".npz") or p.exists():
        from policies import checkpoint
        ck = checkpoint.load(p)
        if ck["rainbow_config"].get("algo", "rainbow") == "mappo":
            from policies.learned.mappo_policy import MappoPolicy
            return MappoPolicy(p)
        from policies.learned.rainbow_policy import RainbowPolicy
        return RainbowPolicy(p)
    raise ValueError(f"unknown policy {name_or_path!r}: known policies are {known_policies()}, "
                     "or give a checkpoint path (*.npz, or a training *.pt)")
