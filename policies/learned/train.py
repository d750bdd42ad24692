"""Training Rainbow on the vectorised world: `lunarfleet train`.

Reads top to bottom: build envs and agent, loop (act, step, store n-step transitions,
learn), evaluate on the selection suite (seeds 2000-2199, never the validation suite),
log CSV, checkpoint the best and the last. `--base paper-experiment` is the paper's own
experiment (Eq. 12, paper shaping, epsilon-greedy, Table 3 as the start) on the batch engine.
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
from dataclasses import fields
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from worldsim.config import SELECTION_SEEDS, preset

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


def train(cfg: RainbowConfig, out_dir: Path, resume: Path | None = None, progress: bool = True,
          command: str = "") -> dict:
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
    agent = Agent(cfg, feats.shape[1])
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

    log_path = out_dir / "train_log.csv"
    log_file = open(log_path, "a" if resume else "w", newline="")
    log = csv.writer(log_file)
    if not resume:
        log.writerow(["decisions", "wall_s", "episodes", "mean_reward", "train_success", "mean_length", "loss", "q",
                      "eval_success", "eval_path_length", "eval_small", "eval_near_large", "eval_return", "epsilon", "updates"])
    recent = deque(maxlen=200)
    episodes, stats = 0, {"loss": float("nan"), "q": float("nan")}
    best, best_key = (-1.0, float("inf")), None
    first_95 = None
    t0 = time.perf_counter()
    eval_s, learn_t0, learn_d0, learn_u0 = 0.0, None, 0, 0  # speed is measured while learning, evaluations excluded
    next_eval, next_log = decisions + cfg.eval_every, decisions + cfg.log_every
    bar = tqdm(total=cfg.total_decisions, initial=decisions, unit="dec", disable=not progress, smoothing=0.05,
               dynamic_ncols=True)

    def save(name: str, extra: dict) -> None:
        checkpoint.save(out_dir / name, {
            "world_config": wcfg.to_dict(), "rainbow_config": cfg.to_dict(), "obs_size": int(feats.shape[1]),
            "n_actions": 7, "state_dict": agent.online.state_dict(), "target_state_dict": agent.target.state_dict(),
            "optimizer": agent.optim.state_dict(),
            "train": {"decisions": decisions, "updates": agent.updates, "seed": cfg.seed, "command": command,
                      "wall_s": time.perf_counter() - t0, **source, **extra}})

    source = source_commit()
    slots = slot_starts(wcfg)
    update_credit = 0.0
    eps = 0.0  # logged; stays 0 with noisy exploration
    while decisions < cfg.total_decisions:
        actions = agent.act(feats)
        if cfg.exploration == "epsilon":
            eps = cfg.epsilon(decisions)
            rand = rng.random(cfg.n_envs) < eps
            actions = np.where(rand, rng.integers(7, size=cfg.n_envs), actions)
        p_guide = cfg.guide_prob * max(0.0, 1.0 - decisions / cfg.guide_decisions) if cfg.guide_decisions else 0.0
        guided = np.zeros(cfg.n_envs, dtype=bool)
        if p_guide > 0 and cfg.observation == "belief":
            guided = rng.random(cfg.n_envs) < p_guide
            actions = np.where(guided, greedy_actions(feats, slots), actions)
        enc.record(obs, actions)
        st = vec.step(actions)
        done = st.terminated | st.truncated
        next_feats = enc(st.final_obs)
        out = nstep.push(feats, actions, st.rewards, next_feats, st.terminated, done, guided)
        if out is not None:
            buf.add(*out)
        if done.any():
            ids = np.flatnonzero(done)
            enc.reset(ids)
            next_feats[ids] = enc(st.obs[ids], ids)
            for _, _, m in st.finished:
                recent.append((m.total_reward, m.success, m.decisions))
                episodes += 1
        obs, feats = st.obs, next_feats
        decisions += cfg.n_envs
        bar.update(cfg.n_envs)

        if buf.size >= cfg.learning_starts:  # also after a resume, whose replay starts empty
            if learn_t0 is None:
                learn_t0, learn_d0, learn_u0 = time.perf_counter(), decisions, agent.updates
            beta = cfg.per_beta0 + (1.0 - cfg.per_beta0) * min(1.0, decisions / cfg.total_decisions)
            update_credit += (cfg.replay_ratio * cfg.n_envs / cfg.batch_size) if cfg.replay_ratio else cfg.updates_per_step
            while update_credit >= 1.0:
                update_credit -= 1.0
                stats = agent.learn(buf, beta)

        if recent and decisions >= next_log:
            next_log += cfg.log_every
            r = np.array(recent)
            bar.set_postfix(rew=f"{r[:, 0].mean():.0f}", succ=f"{r[:, 1].mean():.2f}", loss=f"{stats['loss']:.3f}",
                            len=f"{r[:, 2].mean():.0f}")
        if decisions >= next_eval or decisions >= cfg.total_decisions:
            next_eval += cfg.eval_every
            t_eval = time.perf_counter()
            ev = evaluate_agent(agent, cfg, list(SELECTION_SEEDS)[: cfg.eval_maps])
            eval_s += time.perf_counter() - t_eval
            r = np.array(recent) if recent else np.full((1, 3), np.nan)
            log.writerow([decisions, round(time.perf_counter() - t0, 1), episodes, r[:, 0].mean(), r[:, 1].mean(),
                          r[:, 2].mean(), stats["loss"], stats["q"], ev["success"], ev["path_length"],
                          ev["small_crossings"], ev["near_large"], ev["return"], round(eps, 4),
                          agent.updates])
            log_file.flush()
            if first_95 is None and ev["success"] >= 0.95:
                first_95 = {"decisions": decisions, "wall_s": round(time.perf_counter() - t0, 1)}
            key = selection_key(ev)
            if best_key is None or key > best_key:
                best, best_key = (ev["success"], ev["path_length"]), key
                save("best.pt", {"selection": ev, "first_95": first_95})
            save("last.pt", {"selection": ev, "first_95": first_95})
            tqdm.write(f"[{decisions:>9,d}] selection success {ev['success']:.3f} path {ev['path_length']:.1f} "
                       f"small {ev['small_crossings']:.2f} near-large {ev['near_large']:.1f}", file=sys.stderr)
    bar.close()
    log_file.close()
    speed = {}
    if learn_t0 is not None:
        learn_s = time.perf_counter() - learn_t0 - eval_s
        d, u = decisions - learn_d0, agent.updates - learn_u0
        speed = {"decisions_per_s": round(d / learn_s, 1), "updates_per_s": round(u / learn_s, 2),
                 "replayed_samples_per_decision": round(u * cfg.batch_size / d, 3)}
    summary = {"decisions": decisions, "wall_s": round(time.perf_counter() - t0, 1), **speed, "best_selection": best,
               "first_95_selection": first_95, "out_dir": str(out_dir)}
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def field_docs(cls: type) -> dict[str, str]:
    """Each dataclass field's attribute docstring (the string right under it): the one place the
    settings are explained, so `train --help` cannot drift from them."""
    body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0].body
    return {a.target.id: " ".join(b.value.value.split()) for a, b in zip(body, body[1:])
            if isinstance(a, ast.AnnAssign) and isinstance(a.target, ast.Name)
            and isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant) and isinstance(b.value.value, str)}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train Rainbow DQN (+APF shaping) with a progress bar, CSV logs and checkpoints",
                       description=__doc__)
    p.add_argument("--out", type=Path, default=Path("runs/rainbow"),
                   help="directory for best.pt, last.pt, train_log.csv (default: runs/rainbow)")
    p.add_argument("--base", choices=sorted(BASES), default="tuned",
                   help="the settings every option below changes: 'tuned' (belief observation, guided; the "
                        "shipped policy), 'paper' (Table 3 as written), 'paper-experiment' (the paper's experiment "
                        "on the batch engine at >= 5,000 decisions/s), 'end-to-end' (the egocentric belief crop, "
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
    p = sub.add_parser("export-policy", help="slim a training checkpoint (weights + how it was trained) for shipping",
                       description="Drops the optimizer state and the target net. OUT ending in .npz is the shipped "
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
