"""rainbow-fleet: one network for 2 to 64 rovers on any map size, learned from a privileged teacher — one file.

The network is Rainbow's (`rainbow.RainbowNet`: dueling C51 heads, noisy layers held at
their mean), on the `fleet` layout of the egocentric belief crop (`policies.features.ego`:
memory of what the fleet has seen, no planner output), whose size depends on neither the
number of rovers nor the map. It learns by DAgger (Ross et al. 2011): in a mix of worlds
(`paper`, `paper3`, 32x32 with 6 rovers, `large16`, `large64`) on the batch engine, the rollouts
are driven by the student (by the teacher with probability beta, annealed), and every state
they reach is labelled by the full-map teacher (`policies.planners.teacher`: cost-aware
routes, the APF concerns as step costs, waiting in the zone) with its advantage of every
action. The labels aggregate in one dataset; the student's expected action values regress
them (Huber error, plus the cross-entropy of the teacher's best action), so that, seeing only part of the map, it picks the action of the least
expected cost rather than the teacher's most frequent one. The teacher's map never reaches
the student: it sees only its crop.

DAgger + RL (`--td` > 0): the same network then learns by Q-learning on the return shaped by the
teacher's value as a potential (Ng et al. 1999: r + V*(s') - V*(s), which leaves the best policy of
the return unchanged). That shaped reward of the action taken is the teacher's label of it, A*(s, a),
so the target of the action taken is A*(s, a) + gamma * max Q(s', .) at the fleet's next decision (the
cycling world is one agent acting in turn): where the student's own continuation is worse than the
teacher's, Q falls below the teacher's advantage, and the student learns what the full-map choice
costs a fleet that cannot see the map. The teacher's labels of the other actions and its best action's
cross-entropy stay beside it with a weight that decays (DQfD, Hester et al. 2018), and a Double-DQN
target network gives max Q(s', .).

Reads top to bottom: `FleetConfig`; `setup` (worlds, teachers, trackers, network);
the loop's phases `collect` (act, label, store, step), `learn`, `evaluate_and_checkpoint`
(the selection suites of `paper` and `paper3`, never validation); `train`.
"""
from __future__ import annotations

import argparse
import copy
import csv
import json
import sys
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from worldsim.batch import BatchWorld, MapPool, episode_metrics
from worldsim.config import PRESETS, SELECTION_SEEDS, WorldConfig, preset, scaled
from worldsim.engine import N_ACTIONS

from policies import checkpoint
from policies.features.ego import EGO_RADIUS, FLEET_LAYOUTS, EgoTracker, ego_size
from policies.learned.rainbow import RainbowNet, expected_q
from policies.learned.selection import SELECTION_WORLDS, selection_key
from policies.learned.train import field_docs, source_commit
from policies.planners.joint import PRICED, JointCosts, JointTeacher
from policies.planners.teacher import Teacher, TeacherCosts

TEACHERS = ("rules", "joint")


def train_world(name: str) -> WorldConfig:
    """The worlds trained in: the presets, and one between paper and large16."""
    if name == "mid6":
        return scaled(32, 6, zone_radius=1, max_decisions=6000)
    if name not in PRESETS:
        raise ValueError(f"unknown world {name!r}: choose among {sorted(PRESETS) + ['mid6']}")
    return preset(name)


@dataclass
class FleetConfig:
    """Every setting of a run; each attribute's docstring is its `lunarfleet train-fleet --help` text."""

    worlds: tuple[str, ...] = ("paper", "paper3", "mid6", "large16", "large64")
    """the worlds trained in (presets, and mid6: 32x32, 6 rovers)"""
    envs: tuple[int, ...] = (128, 64, 24, 6, 2)
    """worlds of each kind stepped side by side"""
    maps: tuple[int, ...] = (4000, 4000, 400, 60, 16)
    """distinct training maps of each kind (seeds train_seed_base ...)"""
    train_seed_base: int = 100_000
    """training maps use seeds >= this; never the validation (1000-1199), selection (2000-2199) or fresh (5000+) suites"""
    total_decisions: int = 3_000_000
    """decisions collected, all worlds together"""
    seed: int = 1
    """seed of the network, the rollouts and the map draws"""
    beta0: float = 1.0
    """probability that the teacher drives a decision at the start (DAgger's beta)"""
    beta_decisions: int = 600_000
    """decisions over which beta anneals linearly to beta_end"""
    beta_end: float = 0.0
    """beta after the anneal, in worlds of up to 3 rovers"""
    beta_end_many: float = 0.2
    """beta after the anneal in worlds of more rovers (the shield that resolves their conflicts at decision
    time does not run in training, so the teacher keeps some of their episodes moving)"""
    dataset: int = 1_000_000
    """labelled states kept (the aggregate dataset; oldest out first)"""
    hidden: tuple[int, ...] = (256, 256)
    """widths of the trunk's hidden layers"""
    atoms: int = 51
    """C51 atoms of the dueling head"""
    v_min: float = -10.0
    """lowest value of the C51 support (the teacher's advantages lie in [-8, 0])"""
    v_max: float = 2.0
    """highest value of the C51 support"""
    lr: float = 1e-3
    """Adam learning rate"""
    label_weight: float = 1.0
    """weight of the cross-entropy of the teacher's best action beside the values' Huber error: it keeps the
    rare decisive states (COLLECT on the mine, MIX) from drowning in the many routing ones"""
    grad_clip: float = 10.0
    """gradient-norm clip"""
    batch_size: int = 512
    """labelled states per gradient step"""
    replay_ratio: float = 2.0
    """states replayed per decision collected"""
    learning_starts: int = 20_000
    """decisions before the first update"""
    torch_threads: int = 1
    """torch intra-op threads (1: the batch engine and the learner take turns on one core; two OpenMP threads
    crawl when other processes share the cores)"""
    small_cost: float = TeacherCosts.small_cost
    """teacher: extra cost of entering a small obstacle"""
    near_cost: float = TeacherCosts.near_cost
    """teacher: extra cost of entering a cell beside a large obstacle"""
    teacher: str = "rules"
    """the teacher of 2-rover worlds: rules (the cost-aware rule of policies/planners/teacher.py, as in every
    other world) or joint (the exact joint optimum of Table 4's return, policies/planners/joint.py)"""
    joint_move_extra: int = PRICED.move_extra
    """joint teacher: price per move beside Table 4, in ticks of 1/8 (a move that only saves a wait buys path)"""
    joint_near_extra: int = PRICED.near_extra
    """joint teacher: price per entry of a cell beside a large obstacle, in ticks of 1/8"""
    joint_late: int = PRICED.late
    """joint teacher: price per decision of a rover not yet arrived, in ticks of 1/8 (it goes before it waits)"""
    eval_every: int = 250_000
    """decisions between selection-suite evaluations"""
    eval_maps: int = 200
    """selection maps per evaluation, for each of paper and paper3"""
    stalled_after: int = 0
    """joint teacher: once this many decisions pass without any rover moving (the joint state repeats), the
    actions that leave it unchanged are labelled the worst where the teacher's best moves: a student that
    repeats a state is in a loop, and its wait costs the rest of the episode, not one wait (0: off)"""
    layout: str = "fleet"
    """the student's input: fleet (the egocentric crop of policies/features/ego.py) or fleet-stall (the same
    and two counts of a stand-off that never saturate, so a wait gone on too long reads differently)"""
    init: str = ""
    """start from this checkpoint's weights (a further DAgger round: set --beta0 0 so the student drives from the
    start); empty: fresh weights"""
    td: float = 0.0
    """DAgger + RL: weight of the Q-learning error of the action taken (target: its teacher label + gamma * the
    student's best value at the next decision); 0: DAgger alone"""
    gamma: float = 0.97
    """RL: discount per decision of the fleet"""
    demo_weight_end: float = 0.1
    """RL: the weight of the teacher's labels of the other actions and of its best action's cross-entropy decays
    from 1 to this"""
    demo_decisions: int = 100_000
    """RL: decisions over which that weight decays"""
    epsilon: float = 0.0
    """RL: share of the student's decisions taken at random (exploration)"""
    target_every: int = 250
    """RL: updates between copies of the network into the target network"""

    def __post_init__(self) -> None:
        if not len(self.worlds) == len(self.envs) == len(self.maps):
            raise ValueError("worlds, envs and maps must have one entry per world")
        for name in self.worlds:
            train_world(name)  # an unknown name fails here, naming the presets
        if self.layout not in FLEET_LAYOUTS:
            raise ValueError(f"--layout {self.layout!r}: choose among {', '.join(FLEET_LAYOUTS)}")
        if self.teacher not in TEACHERS:
            raise ValueError(f"--teacher {self.teacher!r}: choose among {', '.join(TEACHERS)}")
        if min(self.envs) < 1 or min(self.maps) < 1 or self.total_decisions < 1 or self.batch_size < 1:
            raise ValueError("envs, maps, total_decisions and batch_size must be >= 1")
        if self.td < 0 or not 0 <= self.gamma <= 1 or not 0 <= self.epsilon <= 1 or self.target_every < 1:
            raise ValueError("td must be >= 0, gamma and epsilon in [0, 1], target_every >= 1")

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    def rainbow_fields(self) -> dict:
        """What `RainbowPolicy` reads of a checkpoint's training config."""
        return {"observation": self.layout, "ego_radius": EGO_RADIUS, "hidden": list(self.hidden), "atoms": self.atoms,
                "v_min": self.v_min, "v_max": self.v_max}


@dataclass
class Kind:
    """One kind of world: its batch, the teacher of its maps, the student's belief tracker."""

    name: str
    world: BatchWorld
    teacher: Teacher | JointTeacher
    tracker: EgoTracker
    beta_end: float


@dataclass
class Run:
    cfg: FleetConfig
    out_dir: Path
    kinds: list[Kind]
    net: RainbowNet
    optim: torch.optim.Optimizer
    support: torch.Tensor
    feats: np.ndarray  # (dataset, obs_size) float16: the aggregate dataset
    values: np.ndarray  # (dataset, 7) float16: the teacher's advantage of each action
    taken: np.ndarray  # (dataset,) int8: the action the driver took there
    next_at: np.ndarray  # (dataset,) int64: where the env's next decision was stored (a count); NEXT_NONE, NEXT_END
    target: RainbowNet  # RL: the target network (the network itself while td is 0)
    rng: np.random.Generator
    log_file: TextIO
    log: Any
    bar: tqdm
    t0: float
    source: dict


NEXT_NONE, NEXT_END = -1, -2  # no next decision stored yet; the episode ended there


@dataclass
class LoopState:
    decisions: int = 0
    stored: int = 0  # labelled states written (the dataset is a ring over them)
    next_eval: int = 0
    updates: int = 0
    update_credit: float = 0.0
    loss: float = float("nan")
    agree: float = float("nan")  # share of the rollouts' student actions that equal the label
    episodes: dict = field(default_factory=dict)  # world name -> [episodes, successes]
    best_key: tuple | None = None
    history: list = field(default_factory=list)
    last_at: dict = field(default_factory=dict)  # world name -> (envs,) where each env's last decision was stored


def setup(cfg: FleetConfig, out_dir: Path, progress: bool) -> tuple[Run, LoopState]:
    """Seed; build every kind of world with its teacher and tracker; the network, the dataset, the log."""
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.torch_threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    kinds, base = [], cfg.train_seed_base
    for k, (name, n_envs, n_maps) in enumerate(zip(cfg.worlds, cfg.envs, cfg.maps)):
        wcfg = train_world(name)
        pool = MapPool.generate(wcfg, range(base + k * 100_000, base + k * 100_000 + n_maps))
        kinds.append(Kind(name, BatchWorld(pool, n_envs, seed=cfg.seed + k), make_teacher(cfg, pool),
                          EgoTracker(wcfg, n_envs, layout=cfg.layout), cfg.beta_end if wcfg.n_rovers <= 3 else cfg.beta_end_many))
    size = ego_size(EGO_RADIUS, cfg.layout)
    net = RainbowNet(size, N_ACTIONS, cfg.hidden, cfg.atoms, sigma0=0.0)
    if cfg.init:
        net.load_state_dict(initial_weights(cfg, size))
    net.eval()
    optim = torch.optim.Adam(net.parameters(), lr=cfg.lr, fused=True)
    log_file = open(out_dir / "train_log.csv", "w", newline="")
    log = csv.writer(log_file)
    log.writerow(["decisions", "wall_s", "beta", "loss", "rollout_agreement", "updates"]
                 + [f"{w}_{m}" for w in SELECTION_WORLDS for m in ("success", "path", "small", "near_large", "waits")])
    bar = tqdm(total=cfg.total_decisions, unit="dec", disable=not progress, smoothing=0.05, dynamic_ncols=True)
    target = copy.deepcopy(net) if cfg.td else net
    run = Run(cfg, out_dir, kinds, net, optim, torch.linspace(cfg.v_min, cfg.v_max, cfg.atoms),
              np.zeros((cfg.dataset, size), np.float16), np.zeros((cfg.dataset, N_ACTIONS), np.float16),
              np.zeros(cfg.dataset, np.int8), np.full(cfg.dataset, NEXT_NONE, np.int64), target, rng, log_file,
              log, bar, time.perf_counter(), source_commit())
    return run, LoopState(next_eval=cfg.eval_every, episodes={k.name: [0, 0] for k in kinds},
                          last_at={k.name: np.full(k.world.n_envs, NEXT_NONE, np.int64) for k in kinds})


def initial_weights(cfg: FleetConfig, size: int) -> dict[str, torch.Tensor]:
    """`--init`'s weights. A `fleet` checkpoint may start a `fleet-stall` run: the added inputs come last,
    so their first-layer weights start at 0 and the network starts as the one it was."""
    ck = checkpoint.load(Path(cfg.init))
    theirs, ours = dict(ck["rainbow_config"]), cfg.rainbow_fields()
    grown = theirs.get("observation") == "fleet" and cfg.layout == "fleet-stall"
    if grown:
        theirs["observation"] = cfg.layout
    if theirs != ours:
        raise ValueError(f"--init {cfg.init}: its network ({ck['rainbow_config']}) is not this run's ({ours})")
    state = {k: torch.as_tensor(v) for k, v in ck["state_dict"].items()}
    w = state["trunk.0.weight"]
    if grown:
        state["trunk.0.weight"] = torch.cat([w, torch.zeros(w.shape[0], size - w.shape[1], dtype=w.dtype)], 1)
    return state


def make_teacher(cfg: FleetConfig, pool: MapPool) -> Teacher | JointTeacher:
    """The teacher of one kind of world: the joint optimum where asked for and the world has 2 rovers."""
    if cfg.teacher == "joint" and pool.cfg.n_rovers == 2:
        return JointTeacher(pool, JointCosts(move_extra=cfg.joint_move_extra, near_extra=cfg.joint_near_extra,
                                             late=cfg.joint_late))
    return Teacher(pool, TeacherCosts(small_cost=cfg.small_cost, near_cost=cfg.near_cost))


def labels_of(cfg: FleetConfig, kind: Kind) -> np.ndarray:
    """The teacher's advantages of every env's state (the tracker's still count, just updated by
    `features`, marks the repeated joint states for the joint teacher)."""
    if cfg.stalled_after and isinstance(kind.teacher, JointTeacher):
        return kind.teacher.values(kind.world, stalled=kind.tracker.still >= cfg.stalled_after)
    return kind.teacher.values(kind.world)


def beta(cfg: FleetConfig, decisions: int, end: float) -> float:
    frac = min(1.0, decisions / cfg.beta_decisions) if cfg.beta_decisions else 1.0
    return cfg.beta0 + frac * (end - cfg.beta0)


@torch.no_grad()
def student_actions(run: Run, feats: np.ndarray) -> np.ndarray:
    return expected_q(run.net(torch.from_numpy(feats)), run.support).argmax(1).numpy()


def collect(run: Run, s: LoopState) -> None:
    """One step of every kind of world: features, the teacher's labels, the driver's actions, the step."""
    agree = []
    for kind in run.kinds:
        w = kind.world
        obs = w.observe()
        feats = kind.tracker.features(obs)
        values = labels_of(run.cfg, kind)
        labels = kind.teacher.actions(w, values)
        student = student_actions(run, feats) if s.updates else labels
        agree.append(student == labels)
        drive = run.rng.random(w.n_envs) < beta(run.cfg, s.decisions, kind.beta_end)
        actions = np.where(drive, labels, explore(run, student))
        kind.tracker.record_actions(obs, actions)
        at = s.stored + np.arange(w.n_envs)
        idx = at % run.cfg.dataset
        run.feats[idx], run.values[idx], run.taken[idx], run.next_at[idx] = feats, values, actions, NEXT_NONE
        last = s.last_at[kind.name]
        linked = last >= 0
        run.next_at[last[linked] % run.cfg.dataset] = at[linked]
        s.stored += w.n_envs
        _, _, _, info = w.step(actions)
        last[:] = at
        if len(info["env_ids"]):
            run.next_at[idx[info["env_ids"]]] = NEXT_END
            last[info["env_ids"]] = NEXT_NONE
            kind.tracker.reset(info["env_ids"])
            s.episodes[kind.name][0] += len(info["env_ids"])
            s.episodes[kind.name][1] += int(info["metrics"]["success"].sum())
        s.decisions += w.n_envs
    if s.updates:
        s.agree = float(np.concatenate(agree).mean())


def explore(run: Run, student: np.ndarray) -> np.ndarray:
    """The student's actions, each replaced by a random one with probability epsilon (RL's exploration)."""
    if not run.cfg.epsilon:
        return student
    rand = run.rng.random(len(student)) < run.cfg.epsilon
    return np.where(rand, run.rng.integers(N_ACTIONS, size=len(student)), student)


def demo_weight(cfg: FleetConfig, decisions: int) -> float:
    """The weight of the teacher's labels: 1 in DAgger; decaying to demo_weight_end over RL's first decisions."""
    if not cfg.td:
        return 1.0
    return 1.0 + min(1.0, decisions / cfg.demo_decisions) * (cfg.demo_weight_end - 1.0)


@torch.no_grad()
def td_targets(run: Run, s: LoopState, idx: np.ndarray, values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """RL: the target of each sampled state's action taken (its teacher label plus gamma times the student's
    value of the fleet's next decision, Double DQN; the label alone where the episode ended there; at most
    0) and whether it has one (its next decision is stored and still in the ring)."""
    cfg = run.cfg
    nxt = run.next_at[idx]
    ended = nxt == NEXT_END
    has = ended | ((nxt >= 0) & (nxt > s.stored - cfg.dataset))
    rows = np.flatnonzero(has & ~ended)
    boot = torch.zeros(len(idx))
    if len(rows):
        x = torch.from_numpy(run.feats[nxt[rows] % cfg.dataset].astype(np.float32))
        best = expected_q(run.net(x), run.support).argmax(1, keepdim=True)
        boot[rows] = expected_q(run.target(x), run.support).gather(1, best).squeeze(1)
    label = values[torch.arange(len(idx)), torch.from_numpy(run.taken[idx].astype(np.int64))]
    # every shaped reward is a teacher advantage, <= 0, so no policy's value is above 0: a target above it is
    # the max over noisy estimates (Q-learning's overestimation), which made waiting in a stand-off look good
    return (label + cfg.gamma * boot).clamp(cfg.v_min, 0.0), torch.from_numpy(has)


def learn(run: Run, s: LoopState, new_decisions: int) -> None:
    """Huber error of the expected action values against the teacher's advantages plus the cross-entropy
    of its best action under their softmax, `replay_ratio` states per decision collected. With `td`, the
    action taken regresses its RL target instead (weight td), and the teacher's terms decay."""
    cfg = run.cfg
    if s.decisions < cfg.learning_starts:
        return
    s.update_credit += new_decisions * cfg.replay_ratio / cfg.batch_size
    size = min(s.stored, cfg.dataset)
    w_demo = demo_weight(cfg, s.decisions)
    while s.update_credit >= 1.0:
        s.update_credit -= 1.0
        idx = run.rng.integers(size, size=cfg.batch_size)
        x = torch.from_numpy(run.feats[idx].astype(np.float32))
        q = expected_q(run.net(x), run.support)
        values = torch.from_numpy(run.values[idx].astype(np.float32))
        target, weight = values, torch.full_like(values, w_demo)
        if cfg.td:
            y, has = td_targets(run, s, idx, values)
            rows, taken = torch.nonzero(has).squeeze(1), torch.from_numpy(run.taken[idx].astype(np.int64))[has]
            target = values.clone()
            target[rows, taken], weight[rows, taken] = y[has], cfg.td
        loss = ((weight * F.smooth_l1_loss(q, target, reduction="none")).mean()
                + w_demo * cfg.label_weight * F.cross_entropy(q, values.argmax(1)))
        run.optim.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(run.net.parameters(), cfg.grad_clip)
        run.optim.step()
        s.updates += 1
        s.loss = float(loss.detach())
        if cfg.td and s.updates % cfg.target_every == 0:
            run.target.load_state_dict(run.net.state_dict())


@torch.no_grad()
def evaluate(run: Run, preset_name: str, seeds: list[int]) -> dict[str, float]:
    """The student alone (greedy, no teacher) on each map of `seeds` once, batched."""
    wcfg = preset(preset_name)
    pool = MapPool.generate(wcfg, seeds)
    world = BatchWorld(pool, len(seeds), schedule=list(range(len(seeds))))
    tracker = EgoTracker(wcfg, len(seeds), layout=run.cfg.layout)
    done: dict[int, Any] = {}
    while len(done) < len(seeds):
        obs = world.observe()
        actions = student_actions(run, tracker.features(obs))
        tracker.record_actions(obs, actions)
        _, _, _, info = world.step(actions)
        for e, m in zip(info["env_ids"], episode_metrics(info["metrics"])):
            done.setdefault(int(e), m)
        tracker.reset(info["env_ids"])
    ok = [m for m in done.values() if m.success]
    mean = lambda k: float(np.mean([getattr(m, k) for m in ok])) if ok else float("nan")
    return {"success": len(ok) / len(seeds), "path": mean("path_length"), "small": mean("small_crossings"),
            "near_large": mean("near_large"), "waits": mean("waits")}


def save(run: Run, s: LoopState, name: str, ev: dict) -> None:
    cfg = run.cfg
    checkpoint.save(run.out_dir / name, {
        "world_config": preset("paper").to_dict(), "rainbow_config": cfg.rainbow_fields(), "fleet_config": cfg.to_dict(),
        "obs_size": ego_size(EGO_RADIUS, cfg.layout), "n_actions": N_ACTIONS, "state_dict": run.net.state_dict(),
        "train": {"method": "dagger+rl" if cfg.td else "dagger", "decisions": s.decisions, "updates": s.updates, "seed": cfg.seed,
                  "command": " ".join(sys.argv), "wall_s": round(time.perf_counter() - run.t0, 1), "selection": ev,
                  **run.source}})


def evaluate_and_checkpoint(run: Run, s: LoopState) -> None:
    cfg = run.cfg
    s.next_eval += cfg.eval_every
    seeds = list(SELECTION_SEEDS)[: cfg.eval_maps]
    ev = {name: evaluate(run, name, seeds) for name in SELECTION_WORLDS}
    b = beta(cfg, s.decisions, cfg.beta_end)
    run.log.writerow([s.decisions, round(time.perf_counter() - run.t0, 1), round(b, 3), s.loss, s.agree, s.updates]
                     + [round(ev[w][m], 4) for w in SELECTION_WORLDS for m in ("success", "path", "small", "near_large", "waits")])
    run.log_file.flush()
    s.history.append({"decisions": s.decisions, **ev})
    key = selection_key(ev)
    if s.best_key is None or key > s.best_key:
        s.best_key = key
        save(run, s, "best.pt", ev)
    save(run, s, "last.pt", ev)
    tqdm.write(f"[{s.decisions:>9,d}] " + "  ".join(
        f"{w}: success {e['success']:.3f} path {e['path']:.2f} small {e['small']:.2f} near {e['near_large']:.2f}"
        for w, e in ev.items()), file=sys.stderr)


def train(cfg: FleetConfig, out_dir: Path, progress: bool = True) -> dict:
    run, s = setup(cfg, out_dir, progress)
    while s.decisions < cfg.total_decisions:
        before = s.decisions
        collect(run, s)
        learn(run, s, s.decisions - before)
        run.bar.update(s.decisions - before)
        if s.decisions >= s.next_eval:
            evaluate_and_checkpoint(run, s)
        if s.updates and s.decisions % 20_000 < s.decisions - before:
            run.bar.set_postfix(loss=f"{s.loss:.3f}", agree=f"{s.agree:.3f}", beta=f"{beta(cfg, s.decisions, 0):.2f}")
    evaluate_and_checkpoint(run, s)
    run.bar.close()
    run.log_file.close()
    return {"decisions": s.decisions, "updates": s.updates, "wall_s": round(time.perf_counter() - run.t0, 1),
            "episodes": s.episodes, "history": s.history}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train-fleet", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("runs/fleet"),
                   help="directory for best.pt, last.pt, train_log.csv, summary.json (default: runs/fleet)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    defaults, meaning = FleetConfig(), field_docs(FleetConfig)
    for f in fields(FleetConfig):
        v = getattr(defaults, f.name)
        shown = " ".join(map(str, v)) if isinstance(v, tuple) else v
        kind = (str if f.name == "worlds" else int) if isinstance(v, tuple) else type(v)
        p.add_argument(f"--{f.name.replace('_', '-')}", type=kind, nargs="+" if isinstance(v, tuple) else None,
                       default=None, help=f"{meaning[f.name]} (default: {shown})")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    changes = {f.name: getattr(args, f.name) for f in fields(FleetConfig) if getattr(args, f.name) is not None}
    try:
        cfg = FleetConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in changes.items()})
    except (ValueError, KeyError) as e:
        print(f"lunarfleet train-fleet: {e}", file=sys.stderr)
        return 2
    summary = train(cfg, args.out, progress=not args.no_progress)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1))
    print(json.dumps({k: v for k, v in summary.items() if k != "history"}, indent=1))
    return 0
