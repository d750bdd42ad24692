"""The house rules of the layout (SPEC §1, docs/architecture.md): dependencies point one way,
`worldsim ← policies ← coordinator` and `radio ← worldsim.server, rover_agent, coordinator,
lunarfleet`, and no module imports a process's module. Read from every module's imports (lazy
ones inside functions included), so a violation fails here before it is a tangle."""
from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("worldsim", "radio", "policies", "coordinator", "rover_agent", "experiments", "lunarfleet")

# package (or module) -> the packages and modules it must not import; the most specific entry applies.
# Policies are sorted by kind: features (belief, ego crop) under planners, planners under the learned
# policies (a planner may be a teacher, never the other way), the registry above them all.
UPPER = {"coordinator", "rover_agent", "experiments", "lunarfleet"}
KINDS = {"policies.features", "policies.planners", "policies.learned", "policies.registry"}
FORBIDDEN: dict[str, set[str]] = {
    "radio": {"worldsim", "policies"} | UPPER,
    "worldsim": {"radio", "zenoh", "policies"} | UPPER,
    "worldsim.server": {"policies"} | UPPER,
    "worldsim.run": {"zenoh", "policies"} | UPPER,  # what the fleet's processes share: the wire's limits, no session
    "policies": {"radio", "zenoh"} | UPPER,
    "policies.base": {"radio", "zenoh"} | UPPER | KINDS,
    "policies.checkpoint": {"radio", "zenoh"} | UPPER | KINDS,
    "policies.features": {"radio", "zenoh"} | UPPER | KINDS - {"policies.features"},
    "policies.planners": {"radio", "zenoh", "policies.learned", "policies.registry"} | UPPER,
    "policies.learned": {"radio", "zenoh", "policies.registry"} | UPPER,
    "coordinator": {"rover_agent", "experiments", "lunarfleet"},
    # in decentralized mode the rover runs the policy itself (SPEC §1): policies below it, never the coordinator
    "rover_agent": {"coordinator", "experiments", "lunarfleet"},
    "experiments": {"radio", "zenoh", "coordinator", "rover_agent", "lunarfleet"},
    "lunarfleet": set(),
}


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported(source: str, module: str, is_package: bool = False) -> set[str]:
    """Every module `source` (the text of `module`) imports, relative imports resolved."""
    package = module if is_package else module.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            out.add(name)
            out.update(f"{name}.{a.name}".lstrip(".") for a in node.names)  # `from radio import wire`: radio.wire
    return out


def rule_for(module: str) -> set[str]:
    parts = module.split(".")
    for n in range(len(parts), 0, -1):
        if ".".join(parts[:n]) in FORBIDDEN:
            return FORBIDDEN[".".join(parts[:n])]
    raise KeyError(module)


def violations(source: str, module: str, is_package: bool = False) -> list[str]:
    bad = rule_for(module)
    return sorted(f"{module} imports {name}" for name in imported(source, module, is_package)
                  if any(name == b or name.startswith(b + ".") for b in bad))


def modules() -> list[tuple[str, Path]]:
    found = [(module_name(p), p) for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))]
    assert {m.split(".")[0] for m, _ in found} == set(PACKAGES)
    return found


@pytest.mark.parametrize("module,path", modules(), ids=lambda v: v if isinstance(v, str) else "")
def test_imports_point_one_way(module: str, path: Path) -> None:
    assert violations(path.read_text(), module, path.name == "__init__.py") == []


@pytest.mark.parametrize("module,source,culprit", [
    ("radio.wire", "from worldsim.config import PRESETS", "worldsim.config"),
    ("radio.kernel_links", "def f():\n    from worldsim import config\n", "worldsim"),  # a lazy import counts too
    ("worldsim.engine", "from radio import wire", "radio"),
    ("worldsim.render", "import zenoh", "zenoh"),
    ("worldsim.apf", "from policies.base import Policy", "policies.base"),
    ("worldsim.server", "from lunarfleet import launcher", "lunarfleet"),
    ("policies.planners.bfs", "from ...radio import wire", "radio"),
    ("coordinator.coordinator", "from lunarfleet.cli import main", "lunarfleet.cli"),
    ("rover_agent.agent", "import coordinator.coordinator", "coordinator.coordinator"),
    ("policies.features.belief", "from policies.planners.pibt import Pibt", "policies.planners.pibt"),
    ("policies.features.ego", "from ..learned import rainbow", "policies.learned"),
    ("policies.planners.pibt", "from policies.learned.rainbow import Agent", "policies.learned.rainbow"),
    ("policies.planners.astar", "from policies.registry import load_policy", "policies.registry"),
    ("policies.learned.train", "def f():\n    from policies.registry import load_policy\n", "policies.registry"),
    ("policies.base", "from policies.planners import bfs", "policies.planners"),
    ("policies.registry", "from experiments.evaluate import evaluate", "experiments.evaluate"),
    ("experiments.report", "from lunarfleet.launcher import run", "lunarfleet.launcher"),
    ("experiments.cluster", "import zenoh", "zenoh"),
    ("experiments.evaluate", "from coordinator.coordinator import run_summary", "coordinator.coordinator"),
])
def test_the_check_catches_a_violation(module: str, source: str, culprit: str) -> None:
    assert f"{module} imports {culprit}" in violations(source, module)


def test_relative_imports_resolve() -> None:
    assert "radio.session" in imported("from .session import Node", "radio.router")
    assert "worldsim.config" in imported("from .config import preset", "worldsim", is_package=True)
    assert "radio" in imported("from ... import radio", "policies.planners.bfs")


def test_old_module_paths_are_gone() -> None:
    """No shims: the radio's and the console's modules live in one place only."""
    for old in ("worldsim/wire.py", "worldsim/zenoh_session.py", "worldsim/reliability.py", "worldsim/impairment.py",
                "worldsim/netns.py", "worldsim/recorder.py", "worldsim/zenoh_configs", "coordinator/cli.py",
                "coordinator/launch.py", "coordinator/experiment.py", "coordinator/replay.py", "coordinator/demo.py",
                "coordinator/dem_cli.py", "coordinator/foxglove_export.py", "policies/evaluate.py", "policies/report.py",
                "policies/cluster.py", "policies/belief.py", "policies/ego.py", "policies/rainbow.py", "policies/train.py",
                "policies/rainbow_policy.py", "policies/mappo.py", "policies/mappo_policy.py", "policies/vec.py",
                "policies/astar.py", "policies/pibt.py", "policies/lacam.py", "policies/bfs.py", "policies/belief_greedy.py",
                "policies/memoryless.py", "radio/netns.py", "lunarfleet/dem.py"):
        assert not (ROOT / old).exists(), old


def process_modules() -> set[str]:
    """The modules that run as a fleet's processes: the subcommands that must start fast
    (lunarfleet/cli.py: FAST_SUBCOMMANDS) that the launcher spawns with `python -m`. Read from the
    two files' text, so a new process is held to the rule below as soon as the launcher starts it."""
    cli = ast.parse((ROOT / "lunarfleet" / "cli.py").read_text())
    fast = next(ast.literal_eval(n.value) for n in ast.walk(cli) if isinstance(n, ast.Assign)
                and any(isinstance(t, ast.Name) and t.id == "FAST_SUBCOMMANDS" for t in n.targets))
    launcher = ast.parse((ROOT / "lunarfleet" / "launcher.py").read_text())
    spawned = {n.value for n in ast.walk(launcher) if isinstance(n, ast.Constant) and isinstance(n.value, str)}
    return set(fast.values()) & spawned


PROCESSES = process_modules()


def process_imports(source: str, module: str) -> list[str]:
    """The process modules (other than itself) that `module` imports."""
    return sorted(f"{module} imports {name}" for name in imported(source, module)
                  if any((name == p or name.startswith(p + ".")) and p != module for p in PROCESSES))


def test_the_processes_are_found() -> None:
    assert {"worldsim.server", "coordinator.coordinator", "rover_agent.agent", "radio.recorder",
            "radio.viewer"} <= PROCESSES, PROCESSES


SCRIPTS = [(module_name(p), p) for folder in ("benchmarks", "scripts") for p in sorted((ROOT / folder).glob("*.py"))]


@pytest.mark.parametrize("module,path", modules() + SCRIPTS, ids=lambda v: v if isinstance(v, str) else "")
def test_no_module_imports_a_process(module: str, path: Path) -> None:
    """A process module is a process, not a library (SPEC §1): what several share (the run's config,
    the response summaries, the MCAP reader, the live server, the in-process episode) lives in a module
    of its own. Only the tests drive a process's classes in process."""
    assert process_imports(path.read_text(), module) == []


@pytest.mark.parametrize("module,source,culprit", [
    ("lunarfleet.replay", "from radio.recorder import read_recording", "radio.recorder"),
    ("rover_agent.agent", "from worldsim.server import run_config", "worldsim.server"),
    ("benchmarks.bench_fleet", "def f():\n    from coordinator.coordinator import run_in_process\n",
     "coordinator.coordinator"),
    ("lunarfleet.replay", "from radio import viewer", "radio.viewer"),
])
def test_the_process_check_catches_an_import(module: str, source: str, culprit: str) -> None:
    assert f"{module} imports {culprit}" in process_imports(source, module)


def spelled_keys(source: str) -> list[str]:
    """String literals in `source` (docstrings aside) that spell a route of the wire's key table
    (a path such as 'world/start' or 'rover/<i>/cmd'): only radio/wire.py may."""
    from radio.wire import ROUTES

    paths = [r.path.replace("{i}", "*").replace("{role}", "*") for r in ROUTES.values()]
    shapes = [re.compile(r"(^|/)" + re.escape(p).replace(r"\*", r"[^/]+") + r"($|/|\*)") for p in paths]
    tree = ast.parse(source)
    docs = {id(n.value) for n in ast.walk(tree) if isinstance(n, ast.Expr) and isinstance(n.value, ast.Constant)}
    texts = [node.value for node in ast.walk(tree)
             if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs]
    texts += ["".join(v.value if isinstance(v, ast.Constant) else "X" for v in node.values)  # f-strings
              for node in ast.walk(tree) if isinstance(node, ast.JoinedStr)]
    return sorted({t for t in texts if any(s.search(t) for s in shapes)})


@pytest.mark.parametrize("module,path", [m for m in modules() if m[0] != "radio.wire"],
                         ids=lambda v: v if isinstance(v, str) else "")
def test_only_the_wire_spells_a_key_expression(module: str, path: Path) -> None:
    assert spelled_keys(path.read_text()) == []


@pytest.mark.parametrize("source", ['k = f"{prefix}/world/start"', 'sub = "lunar/**/rover/*/cmd"', 'x = "coord/control"',
                                    'def f(i):\n    return f"lunar/x/rover/{i}/act"\n'])
def test_the_key_check_catches_a_spelled_key(source: str) -> None:
    assert spelled_keys(source)


def test_the_links_and_the_worlds_kinds_are_projections_of_the_routes() -> None:
    """One table: the decision loop's links are the routes on a rover's keys (sender to recipient, rover i
    spelled rover/<i>) bar the viewer's; the impairment's link kinds and the link names it takes are
    theirs; the world's numbered kinds, which the recording is checked by, are the world's routes bar
    its backfill to the recorder, and the reader of a recording takes them from there."""
    from radio import impairment, mcap_reader, wire

    hops = {r.kind: "->".join("rover/{i}" if side == "rover" else side for side in (r.sender, r.to))
            for r in wire.ROUTES.values() if "{i}" in r.path and r.to != "viewer"}
    assert wire.HOPS == hops
    assert impairment.LINKS == tuple(h.replace("/{i}", "") for h in hops.values())
    for link in [*impairment.LINKS, *(h.format(i=3) for h in hops.values())]:
        assert impairment.ImpairmentConfig.parse(links={link: {"loss": 0.1}}).active, link
    for off in ("rover/0->viewer", "rover->viewer", "world->coordinator"):
        with pytest.raises(impairment.ImpairmentError):
            impairment.ImpairmentConfig.parse(links={off: {"loss": 0.1}})
    assert wire.WORLD_KINDS == {r.kind for r in wire.ROUTES.values() if r.sender == "world"} - {"backfill"}
    keys = wire.Keys("lunar/t")
    for name, route in wire.ROUTES.items():
        assert mcap_reader.is_world_key(keys, keys.key(name, i=0, role="world")) == \
            (route.kind in wire.WORLD_KINDS or name == "stats"), name


# one good value per swept fault (a new axis adds its own)
SAMPLE = {"--delay": "5ms", "--jitter": "1ms", "--loss": "0.1", "--burst": "0.02,0.25", "--outage": "world->*@1s+2s"}


def test_the_fault_flags_axes_and_points_are_projections_of_the_fault_table() -> None:
    """launch's fault flags are FAULTS' in its order, in the faults group; the experiment's axes are its swept
    entries, a sweep Point has one field per axis, and the Point's flags read back through launch's parser
    make the config the table's parsers make of the same values."""
    import argparse

    from experiments.sweep import grid
    from lunarfleet import experiment, launcher
    from radio.impairment import FAULTS, impairment_from
    from radio.run_flags import FAULTS as FAULTS_GROUP

    launch = argparse.ArgumentParser()
    launcher.configure_parser(launch)
    (group,) = [g for g in launch._action_groups if g.title == FAULTS_GROUP]
    assert [a.option_strings[0] for a in group._group_actions][:len(FAULTS)] == [f.flag for f in FAULTS]
    swept = [f for f in FAULTS if f.point]
    assert [(a.name, a.flag) for a in experiment.AXES] == [(f.point, f.flag) for f in swept]
    sweep = argparse.ArgumentParser()
    experiment.configure_parser(sweep)
    args = sweep.parse_args(["--out", "x", "--mode", "centralized"] + [x for f in swept for x in (f.flag, SAMPLE[f.flag])])
    (point,) = grid(args, experiment.AXES, experiment.link_delay_s)
    assert [(s.name, s.flag) for s in point.faults] == [(f.point, f.flag) for f in swept]
    cfg = launcher.impairment_from_args(launch.parse_args(point.flags()))
    by_dest = {f.dest: [SAMPLE[f.flag]] if f.repeat else (f.parse or str)(SAMPLE[f.flag]) for f in swept}
    assert cfg == impairment_from(argparse.Namespace(**by_dest)) and cfg.outages and cfg.default.burst_p == 0.02
    assert point.delay_s == cfg.default.delay_s == 0.005


def test_the_learned_lists_are_projections_of_the_families_table() -> None:
    """One table (policies/learned/families.py): every shipped name plays its row's file with its row's options in
    its family's class, the file's own config names that family (so the path loads the same class), every .npz in
    policies/shipped/ is one family's, and the console lists each training command with its help from the table,
    its module one of the console's and the module the one that registers it."""
    from lunarfleet import cli
    from policies import checkpoint, registry
    from policies.learned.families import FAMILIES, family_of

    rows = [(f, s) for f in FAMILIES for s in f.shipped]
    names = [s.name for _, s in rows]
    assert len(set(names)) == len(names) and set(names) <= set(registry.BUILTIN)
    for f, s in rows:
        policy, path = registry.load_policy(s.name), registry.SHIPPED_DIR / s.file
        assert type(policy) is f.policy_class(), s.name
        assert all(getattr(policy, k) == v for k, v in s.options.items()), s.name
        assert family_of(checkpoint.load(path)["rainbow_config"]) is f, s.file
        assert type(registry.load_policy(str(path))) is f.policy_class(), s.file
    files = sorted(p.name for p in registry.SHIPPED_DIR.glob("*.npz"))
    assert files == sorted({s.file for _, s in rows})
    assert all(len({f.name for f, s in rows if s.file == file}) == 1 for file in files)
    assert sum(f.recognises is None for f in FAMILIES) == 1  # the one that takes every checkpoint no other claims

    commands = [(c, f) for f in FAMILIES for c in f.commands]
    (sub,) = [a for a in cli.build_parser()._actions if a.dest == "command"]
    listed = {a.dest: a.help for a in sub._choices_actions}
    for c, _ in commands:
        assert listed[c.name] == c.help and c.module in cli.SUBCOMMAND_MODULES, c.name
        source = (ROOT / Path(*c.module.split("."))).with_suffix(".py").read_text()
        assert f'add_parser("{c.name}"' in source, f"{c.module} registers no {c.name}"
    assert [name for name in cli.TRAINING_COMMANDS] == [c.name for c, _ in commands]
    assert [m for m in cli.SUBCOMMAND_MODULES if m in cli.TRAINING_MODULES] == list(dict.fromkeys(c.module for c, _ in commands))
