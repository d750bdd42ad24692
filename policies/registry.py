"""Load any policy — the only way the evaluator, the coordinator and the experiments get one.

A policy is named by one string, the same everywhere (`eval`, `launch`, `experiment`, `--ray`):
a built-in name; a checkpoint path (*.npz, a training *.pt); `module:attr` or `file.py:attr`,
imported from the current folder and the Python path, `attr` a class or a factory; a name an
installed package adds through the entry-point group `lunarfleet.policies`; or `SCHEME:REST`
for a scheme a process registers (`zenoh:KEY`: a policy served over Zenoh, registered by the
processes that can talk). Whatever comes back is checked against `policies.base.Policy` first.
"""
from __future__ import annotations

import importlib
import importlib.util
import sys
from importlib.metadata import EntryPoint, entry_points
from pathlib import Path
from typing import Any, Callable

from policies.base import Policy

ENTRY_POINT_GROUP = "lunarfleet.policies"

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


def _joint(priced: bool) -> Callable[[], Policy]:
    def make() -> Policy:
        from policies.planners.joint import PRICED, JointCosts, JointPlanner
        return JointPlanner(PRICED, name="joint-priced") if priced else JointPlanner(JointCosts())
    return make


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


def _fleet(shield: bool | None = None) -> Callable[[], Policy]:
    def make() -> Policy:
        from policies.learned.fleet_policy import FleetPolicy
        return FleetPolicy(SHIPPED_DIR / "rainbow_fleet.npz", shield=shield)
    return make


def _mappo() -> Policy:
    from policies.learned.mappo_policy import MappoPolicy
    return MappoPolicy(SHIPPED_DIR / "mappo_paper.npz")


BUILTIN: dict[str, Callable[[], Policy]] = {
    "bfs": _bfs,
    "astar": _astar,
    # the exact joint optimum of Table 4's return on 2 rovers (full map): the teacher of the learned planner
    "joint": _joint(priced=False),
    "joint-priced": _joint(priced=True),  # the same with a price per move and near large obstacles: what rainbow-joint learns from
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
    # one network for 2 to 64 rovers on any map (the egocentric crop's fleet layout), learned from a full-map
    # teacher by DAgger; from 4 rovers a PIBT shield resolves its conflicts (-unshielded: the network alone)
    "rainbow-fleet": _fleet(),
    "rainbow-fleet-unshielded": _fleet(shield=False),
    "apf-descent": _memoryless("apf-descent"),  # hand-written, memoryless, Eq. 12 information only
    "window-planner": _memoryless("window-planner"),
    # the paper's own experiment (Eq. 12, paper shaping, epsilon-greedy; docs/results.md): best of 3 seeds
    "rainbow-paper": _shipped("rainbow_paper_experiment", pure=True),
    "rainbow-paper-none": _shipped("rainbow_paper_experiment_none", pure=True),  # its no-shaping ablation
}


# the best shipped policy per preset (docs/results.md): the learned one where one is trained for it
PRESET_DEFAULTS = {"paper": "rainbow", "paper3": "rainbow3-e2e", "large16": "rainbow-fleet", "large64": "pibt"}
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


SCHEMES: dict[str, Callable[[str], Policy]] = {}  # "zenoh" -> make(key): added by register_scheme


def register_scheme(scheme: str, make: Callable[[str], Policy]) -> None:
    """Let `SCHEME:REST` name a policy that `make(REST)` builds (for layers the policies may not import)."""
    SCHEMES[scheme] = make


def installed() -> dict[str, EntryPoint]:
    """Policies that installed packages add by name (entry-point group `lunarfleet.policies`)."""
    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP) if ep.name not in BUILTIN}


def known_policies() -> list[str]:
    return sorted(BUILTIN) + sorted(installed())


def load_policy(spec: str) -> Policy:
    """The policy `spec` names (see the module's docstring); ValueError in one line otherwise."""
    if spec in BUILTIN:
        return BUILTIN[spec]()
    plugins = installed()
    if spec in plugins:
        return conform(_instantiate(lambda: plugins[spec].load(), spec), spec)
    head, sep, rest = spec.partition(":")
    if sep and head in SCHEMES:
        return conform(_instantiate(lambda: SCHEMES[head](rest), spec), spec)
    p = Path(spec)
    if p.suffix in (".pt", ".pth", ".npz") or (p.exists() and not sep):
        return _checkpoint(p)
    if sep and head and rest:
        return conform(_instantiate(lambda: _import_attr(head, rest), spec), spec)
    raise ValueError(f"unknown policy {spec!r}: known policies are {known_policies()}, or give a checkpoint path "
                     "(*.npz, or a training *.pt), module:Class or file.py:Class (docs/policies.md)")


def _checkpoint(p: Path) -> Policy:
    from policies import checkpoint
    ck = checkpoint.load(p)
    if ck["rainbow_config"].get("algo", "rainbow") == "mappo":
        from policies.learned.mappo_policy import MappoPolicy
        return MappoPolicy(p)
    if ck["rainbow_config"].get("observation") == "fleet":
        from policies.learned.fleet_policy import FleetPolicy
        return FleetPolicy(p)
    from policies.learned.rainbow_policy import RainbowPolicy
    return RainbowPolicy(p)


def _import_attr(module: str, attr: str) -> Any:
    """`attr` of a module (dotted name, from the current folder and sys.path) or of a .py file."""
    if module.endswith(".py"):
        path = Path(module)
        if not path.is_file():
            raise ValueError(f"no file {module}")
        spec = importlib.util.spec_from_file_location(f"lunarfleet_user_{path.stem}", path)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = mod
        spec.loader.exec_module(mod)
    else:
        if "" not in sys.path and str(Path.cwd()) not in sys.path:
            sys.path.insert(0, str(Path.cwd()))  # the user's own folder, as `python -m` would
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as e:
            raise ValueError(f"cannot import module {e.name!r} (looked in {Path.cwd()} and the Python path)") from None
    try:
        return getattr(mod, attr)
    except AttributeError:
        raise ValueError(f"module {module!r} has no {attr!r}") from None


def _instantiate(get: Callable[[], Any], spec: str) -> Any:
    """The object a class or factory gives, with any error it raises as one line."""
    try:
        made = get()
        if isinstance(made, type) or (callable(made) and not hasattr(made, "act")):
            made = made()  # a class or a factory
        return made
    except ValueError as e:
        raise ValueError(f"policy {spec!r}: {e}") from None
    except Exception as e:  # the user's code: whatever it raises is one line, not a traceback
        raise ValueError(f"policy {spec!r}: {type(e).__name__}: {e}") from None


def conform(policy: Any, spec: str) -> Policy:
    """`policy` if it has the `policies.base.Policy` interface (act and reset callable; `name` and
    `needs_full_map` default to the spec and False); else ValueError naming what is missing."""
    missing = [m for m in ("act", "reset") if not callable(getattr(policy, m, None))]
    if missing:
        raise ValueError(f"policy {spec!r}: a {type(policy).__name__} has no {' and no '.join(missing)} method: a policy "
                         "needs reset(cfg, world_map, seed) and act(obs) -> action 0..6 (docs/policies.md)")
    for attr, default in (("name", spec), ("needs_full_map", False)):
        if not hasattr(policy, attr):
            setattr(policy, attr, default)
    return policy
