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
from policies.learned.families import FAMILIES, Family, Shipped, family_of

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


def _shipped(family: Family, shipped: Shipped) -> Callable[[], Policy]:
    def make() -> Policy:
        return family.policy_class()(SHIPPED_DIR / shipped.file, **shipped.options)
    return make


_BESIDE_BASELINES = "rainbow-paper"  # the family of the paper's Eq. 12 experiment, listed after the Eq. 12 baselines


def _learned(beside_baselines: bool) -> dict[str, Callable[[], Policy]]:
    """The learned families' shipped checkpoints by name (policies/learned/families.py), in its order."""
    return {s.name: _shipped(f, s) for f in FAMILIES for s in f.shipped
            if (f.name == _BESIDE_BASELINES) == beside_baselines}


BUILTIN: dict[str, Callable[[], Policy]] = {
    "bfs": _bfs,
    "astar": _astar,
    # the exact joint optimum of Table 4's return on 2 rovers (full map): the teacher of the learned planner
    "joint": _joint(priced=False),
    # the same with prices per move, near large obstacles and before arriving: the DAgger student's teacher
    "joint-priced": _joint(priced=True),
    # many rovers, where A* runs out of memory: PIBT rounds on the full map, and the same planner on what the
    # fleet has seen
    "pibt": _pibt(belief=False),
    "belief-pibt": _pibt(belief=True),
    "belief-greedy": _belief_greedy,
    **_learned(beside_baselines=False),
    "apf-descent": _memoryless("apf-descent"),  # hand-written, memoryless, Eq. 12 information only
    "window-planner": _memoryless("window-planner"),
    **_learned(beside_baselines=True),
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
    return family_of(checkpoint.load(p)["rainbow_config"]).policy_class()(p)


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
