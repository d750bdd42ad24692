"""Training Rainbow on the vectorised world: `lunarfleet train`.

Reads top to bottom: `setup` builds envs and agent, then the loop's phases: `collect` (act,
step, store n-step transitions), `learn`, `evaluate_and_checkpoint` (the selection suite, seeds
2000-2199, never the validation suite; a CSV row; the best and the last checkpoint).
`--base paper-experiment` is the paper's own experiment (Eq. 12, paper shaping, epsilon-greedy,
Table 3 as the start) on the batch engine.
"""
from __future__ import annotations

import argparse
import ast
import inspect
import textwrap
import csv
import json
import shlex
import subprocess
import sys
import time
from collections import deque
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import torch
from tqdm import tqdm

from worldsim.config import SELECTION_SEEDS, WorldConfig, preset
from worldsim.engine import N_ACTIONS

from policies import checkpoint
from policies.features.belief import BeliefTracker
from policies.planners.belief_greedy import greedy_actions, slot_starts
from policies.features.ego import EgoTracker
from policies.learned.rainbow import END_TO_END, PAPER, PAPER_EXPERIMENT, Agent, NStepAccumulator, PrioritizedReplay, RainbowConfig
from policies.learned.vec import BatchVecWorlds, ScalarVecWorlds, check_pool

BASES = {"tuned": RainbowConfig(), "paper": PAPER, "paper-experiment": PAPER_EXPERIMENT, "end-to-end": END_TO_END}


class Encoder:
    """Observation encoder of a training run: Eq. 12 as is, with the belief's route hints, or the
    egocentric belief crop (no planning)."""

    def __init__(self, world_cfg, mode: str, n_envs: int):
        trackers = {"belief": BeliefTracker, "ego": EgoTracker}
        self.tracker = trackers[mode](world_cfg, n_envs) if mode in trackers else None

    def __call__(self, obs: np.ndarray, env_ids: np.ndarray | None = None) -> np.ndarray:
        return self.tracker.features(obs, env_ids) if self.tracker else obs.astype(np.float32, copy=False)

    def record(self, obs: np.ndarray, actions: np.ndarray) -> None:
        if self.tracker:
            self.tracker.record_actions(obs, actions)

    def reset(self, env_ids: np.ndarray) -> None:
        if self.tracker:
            self.tracker.reset(env_ids)


def world_config(cfg: RainbowConfig):
    return preset(cfg.preset, shaping=cfg.shaping, shaping_gamma=cfg.shaping_gamma)


def make_vec(cfg: RainbowConfig, wcfg, seeds, n_envs: int, rng: np.random.Generator | None, auto_reset: bool = True):
    if cfg.engine == "batch":
        return BatchVecWorlds(wcfg, list(seeds), n_envs, None if rng is None else cfg.seed, auto_reset)
    return ScalarVecWorlds(wcfg, list(seeds), n_envs, rng, auto_reset)


def source_commit() -> dict:
    """The commit the code runs at and whether the tree had changes: recorded in every checkpoint."""
    root = Path(__file__).resolve().parents[2]
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root, capture_output=True,
                               text=True, timeout=10).stdout.strip() != ""
    except (OSError, subprocess.SubprocessError):
        return {"commit": "unknown", "dirty": None}
    return {"commit": commit or "unknown", "dirty": dirty}


def evaluate_agent(agent: Agent, cfg: RainbowConfig, seeds) -> dict:
    """Greedy (noise off) episodes on the given map seeds, batched; the world computes the metrics."""
    wcfg = world_config(cfg)
    seeds = list(seeds)
    vec = make_vec(cfg, wcfg, seeds, len(seeds), rng=None, auto_reset=False)
    enc = Encoder(wcfg, cfg.observation, len(seeds))
    obs = vec.observe()
    results = {}
    while vec.active.any():
        feats = enc(obs)
        actions = agent.act(feats, explore=False)
        enc.record(obs, actions)
        st = vec.step(actions)
        for _, seed, m in st.finished:
            results[seed] = m
        obs = st.obs
    ms = [results[s] for s in seeds]
    ok = [m for m in ms if m.success]
    return {"success": len(ok) / len(ms), "path_length": float(np.mean([m.path_length for m in ok])) if ok else float("nan"),
            "small_crossings": float(np.mean([m.small_crossings for m in ok])) if ok else float("nan"),
            "near_large": float(np.mean([m.near_large for m in ok])) if ok else float("nan"),
            "return": float(np.mean([m.total_reward for m in ms]))}


def selection_key(ev: dict) -> tuple[float, float]:
    """Which selection evaluation is best: success first, then the shorter path, or, while nothing
    succeeds, the higher mean return (so a run that never succeeds keeps its most trained-looking
    checkpoint, not its first)."""
    return ev["success"], (-ev["path_length"] if ev["success"] > 0 else ev["return"])


@dataclass
class Run:
    """The parts of one training run that stay fixed while it loops, built by `setup`."""

    cfg: RainbowConfig
    out_dir: Path
    command: str
    rng: np.random.Generator
    wcfg: WorldConfig
    vec: BatchVecWorlds | ScalarVecWorlds
    enc: Encoder
    agent: Agent
    buf: PrioritizedReplay
    nstep: NStepAccumulator
    slots: dict[str, int]  # where belief-greedy reads the belief observation, for the guided actions
    log_file: TextIO
    log: Any  # a csv writer
    bar: tqdm
    t0: float
    source: dict  # the commit and whether the tree had changes (source_commit)


@dataclass
class LoopState:
    """What the loop carries from one vector step to the next."""

    obs: np.ndarray
    feats: np.ndarray
    decisions: int
    next_eval: int
    next_log: int
    episodes: int = 0
    # the last 200 episodes' (return, success, length), for the progress bar and the log
    recent: deque[tuple[float, bool, int]] = field(default_factory=lambda: deque(maxlen=200))
    stats: dict = field(default_factory=lambda: {"loss": float("nan"), "q": float("nan")})
    eps: float = 0.0  # logged; stays 0 with noisy exploration
    update_credit: float = 0.0
    best: tuple[float, float] = (-1.0, float("inf"))
    best_key: tuple[float, float] | None = None
    first_95: dict | None = None
    eval_s: float = 0.0  # speed is measured while learning, evaluations excluded
    learn_t0: float | None = None
    learn_d0: int = 0
    learn_u0: int = 0


def open_log(out_dir: Path, resume: bool) -> tuple[TextIO, Any]:
    """train_log.csv, appended to on a resume into the same folder, else new with its header (a resume
    into a fresh folder starts one too, so its log reads on its own)."""
    path = out_dir / "train_log.csv"
    fresh = not resume or not path.exists() or path.stat().st_size == 0
    log_file = open(path, "w" if fresh else "a", newline="")
    log = csv.writer(log_file)
    if fresh:
        log.writerow(["decisions", "wall_s", "episodes", "mean_reward", "train_success", "mean_length", "loss", "q",
                      "eval_success", "eval_path_length", "eval_small", "eval_near_large", "eval_return", "epsilon", "updates"])
    return log_file, log


def setup(cfg: RainbowConfig, out_dir: Path, resume: Path | None, progress: bool,
          command: str) -> tuple[Run, LoopState]:
    """Seed, build the worlds, the encoder, the agent (from `resume`'s weights if given) and the replay."""
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.torch_threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    wcfg = world_config(cfg)
    train_seeds = range(cfg.train_seed_base, cfg.train_seed_base + cfg.n_train_maps)
    assert not set(train_seeds) & (set(range(1000, 1200)) | set(SELECTION_SEEDS)), "training maps overlap a suite"
    vec = make_vec(cfg, wcfg, train_seeds, cfg.n_envs, rng)
    enc = Encoder(wcfg, cfg.observation, cfg.n_envs)
    obs = vec.observe()
    feats = enc(obs)
    agent = Agent(cfg, feats.shape[1], N_ACTIONS)
    print(f"lunarfleet train: precision {agent.precision} ({agent.precision_reason})", file=sys.stderr)
    decisions = 0
    if resume is not None:
        ck = checkpoint.load(resume)
        agent.online.load_state_dict(ck["state_dict"])
        agent.target.load_state_dict(ck["target_state_dict"])
        agent.optim.load_state_dict(ck["optimizer"])
        decisions = int(ck["train"]["decisions"])
        agent.updates = int(ck["train"]["updates"])
    buf = PrioritizedReplay(cfg.buffer_size, feats.shape[1], cfg.per_alpha, cfg.per_eps, rng)
    nstep = NStepAccumulator(cfg.n_envs, cfg.n_step, cfg.gamma)
    log_file, log = open_log(out_dir, resume is not None)
    t0 = time.perf_counter()
    bar = tqdm(total=cfg.total_decisions, initial=decisions, unit="dec", disable=not progress, smoothing=0.05,
               dynamic_ncols=True)
    run = Run(cfg, out_dir, command, rng, wcfg, vec, enc, agent, buf, nstep, slot_starts(wcfg), log_file, log, bar,
              t0, source_commit())
    return run, LoopState(obs, feats, decisions, decisions + cfg.eval_every, decisions + cfg.log_every)


def collect(run: Run, s: LoopState) -> None:
    """One vector step: act (noisy nets or epsilon, some envs guided by belief-greedy early on), step
    the worlds, store the n-step transitions, reset the encoder of finished episodes."""
    cfg, rng, enc = run.cfg, run.rng, run.enc
    actions = run.agent.act(s.feats)
    if cfg.exploration == "epsilon":
        s.eps = cfg.epsilon(s.decisions)
        rand = rng.random(cfg.n_envs) < s.eps
        actions = np.where(rand, rng.integers(N_ACTIONS, size=cfg.n_envs), actions)
    p_guide = cfg.guide_prob * max(0.0, 1.0 - s.decisions / cfg.guide_decisions) if cfg.guide_decisions else 0.0
    guided = np.zeros(cfg.n_envs, dtype=bool)
    if p_guide > 0 and cfg.observation == "belief":
        guided = rng.random(cfg.n_envs) < p_guide
        actions = np.where(guided, greedy_actions(s.feats, run.slots), actions)
    enc.record(s.obs, actions)
    st = run.vec.step(actions)
    done = st.terminated | st.truncated
    next_feats = enc(st.final_obs)
    out = run.nstep.push(s.feats, actions, st.rewards, next_feats, st.terminated, done, guided)
    if out is not None:
        run.buf.add(*out)
    if done.any():
        ids = np.flatnonzero(done)
        enc.reset(ids)
        next_feats[ids] = enc(st.obs[ids], ids)
        for _, _, m in st.finished:
            s.recent.append((m.total_reward, m.success, m.decisions))
            s.episodes += 1
    s.obs, s.feats = st.obs, next_feats
    s.decisions += cfg.n_envs
    run.bar.update(cfg.n_envs)


def learn(run: Run, s: LoopState) -> None:
    """The updates this step's experience earns (replay ratio or updates per step), once the replay
    holds `learning_starts` transitions (also after a resume, whose replay starts empty)."""
    cfg = run.cfg
    if run.buf.size < cfg.learning_starts:
        return
    if s.learn_t0 is None:
        s.learn_t0, s.learn_d0, s.learn_u0 = time.perf_counter(), s.decisions, run.agent.updates
    beta = cfg.per_beta0 + (1.0 - cfg.per_beta0) * min(1.0, s.decisions / cfg.total_decisions)
    s.update_credit += (cfg.replay_ratio * cfg.n_envs / cfg.batch_size) if cfg.replay_ratio else cfg.updates_per_step
    while s.update_credit >= 1.0:
        s.update_credit -= 1.0
        s.stats = run.agent.learn(run.buf, beta)


def show_progress(run: Run, s: LoopState) -> None:
    """The progress bar's running figures, every `log_every` decisions."""
    if s.recent and s.decisions >= s.next_log:
        s.next_log += run.cfg.log_every
        r = np.array(s.recent)
        run.bar.set_postfix(rew=f"{r[:, 0].mean():.0f}", succ=f"{r[:, 1].mean():.2f}", loss=f"{s.stats['loss']:.3f}",
                            len=f"{r[:, 2].mean():.0f}")


def precision_of(agent: Agent) -> dict[str, str]:
    """The precision the run resolved to and why (`precision="auto"` depends on the CPU)."""
    return {"precision": agent.precision, "precision_reason": agent.precision_reason}


def save_checkpoint(run: Run, s: LoopState, name: str, extra: dict) -> None:
    """What a resume needs (weights, target, optimizer, counts) and how the run got here."""
    checkpoint.save(run.out_dir / name, {
        "world_config": run.wcfg.to_dict(), "rainbow_config": run.cfg.to_dict(), "obs_size": int(s.feats.shape[1]),
        "n_actions": N_ACTIONS, "state_dict": run.agent.online.state_dict(),
        "target_state_dict": run.agent.target.state_dict(), "optimizer": run.agent.optim.state_dict(),
        "train": {"decisions": s.decisions, "updates": run.agent.updates, "seed": run.cfg.seed, "command": run.command,
                  "wall_s": time.perf_counter() - run.t0, **run.source, **precision_of(run.agent), **extra}})


def evaluate_and_checkpoint(run: Run, s: LoopState) -> None:
    """Greedy episodes on the selection suite, a CSV row, best.pt when the selection key improves, last.pt."""
    cfg, agent = run.cfg, run.agent
    s.next_eval += cfg.eval_every
    t_eval = time.perf_counter()
    ev = evaluate_agent(agent, cfg, list(SELECTION_SEEDS)[: cfg.eval_maps])
    s.eval_s += time.perf_counter() - t_eval
    r = np.array(s.recent) if s.recent else np.full((1, 3), np.nan)
    run.log.writerow([s.decisions, round(time.perf_counter() - run.t0, 1), s.episodes, r[:, 0].mean(), r[:, 1].mean(),
                      r[:, 2].mean(), s.stats["loss"], s.stats["q"], ev["success"], ev["path_length"],
                      ev["small_crossings"], ev["near_large"], ev["return"], round(s.eps, 4), agent.updates])
    run.log_file.flush()
    if s.first_95 is None and ev["success"] >= 0.95:
        s.first_95 = {"decisions": s.decisions, "wall_s": round(time.perf_counter() - run.t0, 1)}
    key = selection_key(ev)
    if s.best_key is None or key > s.best_key:
        s.best, s.best_key = (ev["success"], ev["path_length"]), key
        save_checkpoint(run, s, "best.pt", {"selection": ev, "first_95": s.first_95})
    save_checkpoint(run, s, "last.pt", {"selection": ev, "first_95": s.first_95})
    tqdm.write(f"[{s.decisions:>9,d}] selection success {ev['success']:.3f} path {ev['path_length']:.1f} "
               f"small {ev['small_crossings']:.2f} near-large {ev['near_large']:.1f}", file=sys.stderr)


def summarise(run: Run, s: LoopState) -> dict:
    """Close the log, write summary.json: the budget spent, the learning speed, the best selection."""
    run.bar.close()
    run.log_file.close()
    speed = {}
    if s.learn_t0 is not None:
        learn_s = time.perf_counter() - s.learn_t0 - s.eval_s
        d, u = s.decisions - s.learn_d0, run.agent.updates - s.learn_u0
        speed = {"decisions_per_s": round(d / learn_s, 1), "updates_per_s": round(u / learn_s, 2),
                 "replayed_samples_per_decision": round(u * run.cfg.batch_size / d, 3)}
    summary = {"decisions": s.decisions, "wall_s": round(time.perf_counter() - run.t0, 1), **speed,
               **precision_of(run.agent),
               "best_selection": s.best, "first_95_selection": s.first_95, "out_dir": str(run.out_dir)}
    (run.out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def train(cfg: RainbowConfig, out_dir: Path, resume: Path | None = None, progress: bool = True,
          command: str = "") -> dict:
    """Train until `cfg.total_decisions`: collect, learn, and every `eval_every` decisions (and at the
    end) evaluate on the selection suite and checkpoint."""
    run, s = setup(cfg, out_dir, resume, progress, command)
    while s.decisions < cfg.total_decisions:
        collect(run, s)
        learn(run, s)
        show_progress(run, s)
        if s.decisions >= s.next_eval or s.decisions >= cfg.total_decisions:
            evaluate_and_checkpoint(run, s)
    return summarise(run, s)


def field_docs(cls: type) -> dict[str, str]:
    """Each dataclass field's attribute docstring (the string right under it): the one place the
    settings are explained, so `train --help` cannot drift from them."""
    body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0].body
    return {a.target.id: " ".join(b.value.value.split()) for a, b in zip(body, body[1:])
            if isinstance(a, ast.AnnAssign) and isinstance(a.target, ast.Name)
            and isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant) and isinstance(b.value.value, str)}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", description=__doc__)
    p.add_argument("--out", type=Path, default=Path("runs/rainbow"),
                   help="directory for best.pt, last.pt, train_log.csv (default: runs/rainbow)")
    p.add_argument("--base", choices=sorted(BASES), default="tuned",
                   help="the settings every option below changes: 'tuned' (belief observation, guided; the "
                        "shipped policy), 'paper' (Table 3 as written), 'paper-experiment' (the paper's experiment "
                        "on the batch engine, in the CPU's native precision), 'end-to-end' (the egocentric belief crop, "
                        "no guide: rainbow-e2e) (default: tuned)")
    p.add_argument("--resume", type=Path, help="continue from a checkpoint (its weights and optimizer; fresh replay)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    defaults, meaning = RainbowConfig(), field_docs(RainbowConfig)
    for f in fields(RainbowConfig):
        v = getattr(defaults, f.name)
        flag = f"--{f.name.replace('_', '-')}"
        shown = " ".join(map(str, v)) if isinstance(v, tuple) else v
        text = f"{meaning[f.name]} (default: from --base; tuned: {shown})"
        if isinstance(v, tuple):
            p.add_argument(flag, type=int, nargs="+", default=None, help=text)
        else:
            p.add_argument(flag, type=type(v), default=None, help=text)
    p.set_defaults(func=run)
    register_export(sub)


def register_export(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export-policy", description="Drops the optimizer state and the target net. OUT ending in .npz is the shipped "
                                   "format: NumPy arrays and JSON metadata, read with allow_pickle=False and run "
                                   "without torch; .pt keeps a torch checkpoint (torch.load(weights_only=True)).")
    p.add_argument("checkpoint", type=Path, help="a training checkpoint, e.g. runs/rainbow/best.pt")
    p.add_argument("out", type=Path, help="where to write it, e.g. policies/shipped/rainbow_paper.npz")
    p.set_defaults(func=lambda a: (checkpoint.export(a.checkpoint, a.out), print(f"wrote {a.out}"), 0)[-1])


def run(args: argparse.Namespace) -> int:
    base = BASES[args.base]
    changes = {f.name: getattr(args, f.name) for f in fields(RainbowConfig) if getattr(args, f.name) is not None}
    if "hidden" in changes:
        changes["hidden"] = tuple(changes["hidden"])
    try:
        cfg = RainbowConfig(**{**base.to_dict(), "hidden": tuple(base.hidden), **changes})
        wcfg = world_config(cfg)
        if cfg.engine == "batch":
            check_pool(wcfg, cfg.n_train_maps)
    except ValueError as e:
        print(f"lunarfleet train: {e}", file=sys.stderr)
        return 2
    command = " ".join(["lunarfleet"] + [shlex.quote(a) for a in sys.argv[1:]])
    summary = train(cfg, args.out, args.resume, progress=not args.no_progress, command=command)
    print(json.dumps(summary, indent=2))
    return 0
