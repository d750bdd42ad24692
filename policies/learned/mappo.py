"""MAPPO (Yu et al. 2022), the paper's other baseline, for the cycling world — one file.

Decentralized actors: one actor network shared by all rovers, fed only what the acting
rover itself knows (its own vision, its route hints on the fleet's belief map, its own
position, mine, carrying flag, the blender). Centralized critic: the full belief
observation. Same worlds, same shaping, same decision budget as Rainbow. Decisions are
a single stream (AEC), so GAE runs over the decision sequence with the team reward.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import torch
import torch.nn as nn
from tqdm import tqdm

from worldsim.config import SELECTION_SEEDS, WorldConfig, preset
from worldsim.engine import N_ACTIONS

from policies import checkpoint
from policies.features.belief import BeliefTracker
from policies.learned.mappo_policy import actor_input, actor_slices
from policies.learned.vec import ScalarVecWorlds


@dataclass
class MappoConfig:
    algo: str = "mappo"
    preset: str = "paper"
    shaping: str = "potential"
    shaping_gamma: float = 1.0  # as RainbowConfig.shaping_gamma
    observation: str = "belief"
    n_envs: int = 64
    rollout: int = 128  # decisions per env per update
    total_decisions: int = 2_000_000
    seed: int = 1
    train_seed_base: int = 100_000
    n_train_maps: int = 20_000
    lr: float = 3e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    epochs: int = 4
    minibatch: int = 2048
    entropy: float = 0.01
    value_coef: float = 0.5
    max_grad_norm: float = 0.5
    reward_scale: float = 0.01
    hidden: tuple[int, ...] = (256, 256)
    eval_every: int = 200_000
    eval_maps: int = 200

    def to_dict(self) -> dict:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        return d


def mlp(n_in: int, hidden, n_out: int, out_gain: float) -> nn.Sequential:
    layers, last = [], n_in
    for h in hidden:
        lin = nn.Linear(last, h)
        nn.init.orthogonal_(lin.weight, np.sqrt(2))
        nn.init.zeros_(lin.bias)
        layers += [lin, nn.Tanh()]
        last = h
    out = nn.Linear(last, n_out)
    nn.init.orthogonal_(out.weight, out_gain)
    nn.init.zeros_(out.bias)
    return nn.Sequential(*layers, out)


class ActorCritic(nn.Module):
    def __init__(self, actor_in: int, critic_in: int, hidden, n_actions: int = N_ACTIONS):
        super().__init__()
        self.actor = mlp(actor_in, hidden, n_actions, 0.01)
        self.critic = mlp(critic_in, hidden, 1, 1.0)


@dataclass
class Run:
    """The parts of one MAPPO run that stay fixed while it loops, built by `setup`."""

    cfg: MappoConfig
    out_dir: Path
    command: str
    wcfg: WorldConfig
    vec: ScalarVecWorlds
    tracker: BeliefTracker
    keep: np.ndarray  # the belief observation's slots an actor sees
    net: ActorCritic
    optim: torch.optim.Optimizer
    log_file: TextIO
    log: Any  # a csv writer
    bar: tqdm
    t0: float


@dataclass
class LoopState:
    """What the loop carries from one rollout to the next."""

    obs: np.ndarray
    feats: np.ndarray  # the critic's input
    a_in: np.ndarray  # the actor's input
    next_eval: int
    decisions: int = 0
    episodes: int = 0
    recent: list[tuple[float, bool]] = field(default_factory=list)  # (return, success) of the last 200 episodes
    best: float = -1.0


@dataclass
class Rollout:
    """`rollout` decisions of every env: (T, B) arrays, values (T + 1, B) with the last state's."""

    critic_in: np.ndarray
    actor_in: np.ndarray
    actions: np.ndarray
    logp: np.ndarray
    rewards: np.ndarray
    done: np.ndarray
    values: np.ndarray
    boot: np.ndarray  # value of the final state of truncated episodes

    @classmethod
    def empty(cls, t: int, b: int, critic_size: int, actor_size: int) -> "Rollout":
        return cls(np.zeros((t, b, critic_size), dtype=np.float32), np.zeros((t, b, actor_size), dtype=np.float32),
                   np.zeros((t, b), dtype=np.int64), np.zeros((t, b), dtype=np.float32), np.zeros((t, b), np.float32),
                   np.zeros((t, b), np.float32), np.zeros((t + 1, b), np.float32), np.zeros((t, b), np.float32))


def setup(cfg: MappoConfig, out_dir: Path, progress: bool, command: str) -> tuple[Run, LoopState]:
    """Seed, build the worlds, the belief tracker, the networks and the CSV log."""
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    wcfg = preset(cfg.preset, shaping=cfg.shaping, shaping_gamma=cfg.shaping_gamma)
    vec = ScalarVecWorlds(wcfg, range(cfg.train_seed_base, cfg.train_seed_base + cfg.n_train_maps), cfg.n_envs, rng)
    tracker = BeliefTracker(wcfg, cfg.n_envs)
    keep = actor_slices(wcfg)
    obs = vec.observe()
    feats = tracker.features(obs)
    a_in = actor_input(feats, wcfg, keep)
    net = ActorCritic(a_in.shape[1], feats.shape[1], cfg.hidden)
    optim = torch.optim.Adam(net.parameters(), lr=cfg.lr, eps=1e-5)
    t0 = time.perf_counter()
    log_file = open(out_dir / "train_log.csv", "w", newline="")
    log = csv.writer(log_file)
    log.writerow(["decisions", "wall_s", "episodes", "train_success", "mean_reward", "eval_success", "eval_path_length"])
    bar = tqdm(total=cfg.total_decisions, unit="dec", disable=not progress, dynamic_ncols=True)
    run = Run(cfg, out_dir, command, wcfg, vec, tracker, keep, net, optim, log_file, log, bar, t0)
    return run, LoopState(obs, feats, a_in, cfg.eval_every)


def collect(run: Run, s: LoopState) -> Rollout:
    """`rollout` decisions of every env with the sampling actors; the critic's values on the way."""
    cfg, net, tracker = run.cfg, run.net, run.tracker
    ro = Rollout.empty(cfg.rollout, cfg.n_envs, s.feats.shape[1], s.a_in.shape[1])
    for t in range(cfg.rollout):
        with torch.no_grad():
            logits = net.actor(torch.from_numpy(s.a_in))
            dist = torch.distributions.Categorical(logits=logits)
            act = dist.sample()
            ro.logp[t] = dist.log_prob(act).numpy()
            ro.values[t] = net.critic(torch.from_numpy(s.feats)).squeeze(1).numpy()
        ro.critic_in[t], ro.actor_in[t], ro.actions[t] = s.feats, s.a_in, act.numpy()
        tracker.record_actions(s.obs, ro.actions[t])
        st = run.vec.step(ro.actions[t])
        done = st.terminated | st.truncated
        next_feats = tracker.features(st.final_obs)
        if st.truncated.any():
            with torch.no_grad():
                v_final = net.critic(torch.from_numpy(next_feats)).squeeze(1).numpy()
            ro.boot[t] = np.where(st.truncated, v_final, 0.0)
        if done.any():
            ids = np.flatnonzero(done)
            tracker.reset(ids)
            next_feats[ids] = tracker.features(st.obs[ids], ids)
            for _, _, m in st.finished:
                s.recent = (s.recent + [(m.total_reward, m.success)])[-200:]
                s.episodes += 1
        ro.rewards[t], ro.done[t] = st.rewards * cfg.reward_scale, done
        s.obs, s.feats = st.obs, next_feats
        s.a_in = actor_input(s.feats, run.wcfg, run.keep)
    with torch.no_grad():
        ro.values[cfg.rollout] = net.critic(torch.from_numpy(s.feats)).squeeze(1).numpy()
    s.decisions += cfg.rollout * cfg.n_envs
    run.bar.update(cfg.rollout * cfg.n_envs)
    return ro


def advantages(cfg: MappoConfig, ro: Rollout) -> tuple[np.ndarray, np.ndarray]:
    """GAE over the decision stream, and the returns the critic regresses on."""
    t_len, b = ro.rewards.shape
    adv = np.zeros((t_len, b), np.float32)
    last = np.zeros(b, np.float32)
    for t in reversed(range(t_len)):
        nonterm = 1.0 - ro.done[t]
        next_v = ro.values[t + 1] * nonterm + ro.boot[t]  # truncated: bootstrap from the final state
        delta = ro.rewards[t] + cfg.gamma * next_v - ro.values[t]
        last = delta + cfg.gamma * cfg.gae_lambda * nonterm * last
        adv[t] = last
    return adv, adv + ro.values[:t_len]


def learn(run: Run, ro: Rollout) -> None:
    """PPO's clipped objective, `epochs` passes of shuffled minibatches over the rollout."""
    cfg, net = run.cfg, run.net
    adv, ret = advantages(cfg, ro)
    n = adv.size
    flat = lambda x: torch.from_numpy(x.reshape(n, *x.shape[2:]))
    c_in, ai, acts, old_logp, advs, rets = map(flat, (ro.critic_in, ro.actor_in, ro.actions, ro.logp, adv, ret))
    for _ in range(cfg.epochs):
        perm = torch.randperm(n)
        for k in range(0, n, cfg.minibatch):
            mb = perm[k: k + cfg.minibatch]
            dist = torch.distributions.Categorical(logits=net.actor(ai[mb]))
            ratio = (dist.log_prob(acts[mb]) - old_logp[mb]).exp()
            a = advs[mb]
            a = (a - a.mean()) / (a.std() + 1e-8)
            pg = -torch.min(ratio * a, ratio.clamp(1 - cfg.clip, 1 + cfg.clip) * a).mean()
            v_loss = ((net.critic(c_in[mb]).squeeze(1) - rets[mb]) ** 2).mean()
            loss = pg + cfg.value_coef * v_loss - cfg.entropy * dist.entropy().mean()
            run.optim.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(net.parameters(), cfg.max_grad_norm)
            run.optim.step()


def evaluate_and_checkpoint(run: Run, s: LoopState) -> None:
    """Greedy actors on the selection suite, a CSV row, last.pt, and best.pt when success improves."""
    cfg = run.cfg
    s.next_eval += cfg.eval_every
    ev = evaluate_net(run.net, run.wcfg, run.keep, list(SELECTION_SEEDS)[: cfg.eval_maps])
    r = np.array(s.recent) if s.recent else np.full((1, 2), np.nan)
    run.log.writerow([s.decisions, round(time.perf_counter() - run.t0, 1), s.episodes, r[:, 1].mean(), r[:, 0].mean(),
                      ev["success"], ev["path_length"]])
    run.log_file.flush()
    payload = {"world_config": run.wcfg.to_dict(), "rainbow_config": cfg.to_dict(), "obs_size": int(s.feats.shape[1]),
               "actor_in": int(s.a_in.shape[1]), "state_dict": run.net.state_dict(),
               "train": {"decisions": s.decisions, "seed": cfg.seed, "command": run.command, "selection": ev}}
    checkpoint.save(run.out_dir / "last.pt", payload)
    if ev["success"] > s.best:
        s.best = ev["success"]
        checkpoint.save(run.out_dir / "best.pt", payload)
    tqdm.write(f"[{s.decisions:>9,d}] MAPPO selection success {ev['success']:.3f}", file=sys.stderr)


def train(cfg: MappoConfig, out_dir: Path, progress: bool = True, command: str = "") -> dict:
    """Train until `cfg.total_decisions`: collect a rollout, learn from it, and every `eval_every`
    decisions (and at the end) evaluate on the selection suite and checkpoint."""
    run, s = setup(cfg, out_dir, progress, command)
    while s.decisions < cfg.total_decisions:
        learn(run, collect(run, s))
        if s.recent:
            r = np.array(s.recent)
            run.bar.set_postfix(rew=f"{r[:, 0].mean():.0f}", succ=f"{r[:, 1].mean():.2f}")
        if s.decisions >= s.next_eval or s.decisions >= cfg.total_decisions:
            evaluate_and_checkpoint(run, s)
    run.bar.close()
    run.log_file.close()
    summary = {"decisions": s.decisions, "wall_s": round(time.perf_counter() - run.t0, 1), "best_selection_success": s.best}
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def evaluate_net(net: ActorCritic, wcfg: WorldConfig, keep: np.ndarray, seeds: list[int]) -> dict:
    """Greedy (argmax) actors on the given maps."""
    vec = ScalarVecWorlds(wcfg, seeds, len(seeds), rng=None, auto_reset=False)
    tracker = BeliefTracker(wcfg, len(seeds))
    obs, results = vec.observe(), {}
    while vec.active.any():
        feats = tracker.features(obs)
        with torch.no_grad():
            act = net.actor(torch.from_numpy(actor_input(feats, wcfg, keep))).argmax(dim=1).numpy()
        tracker.record_actions(obs, act)
        st = vec.step(act)
        for _, seed, m in st.finished:
            results[seed] = m
        obs = st.obs
    ok = [results[s] for s in seeds if results[s].success]
    return {"success": len(ok) / len(seeds), "path_length": float(np.mean([m.path_length for m in ok])) if ok else float("nan")}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train-mappo", description=__doc__)
    p.add_argument("--out", type=Path, default=Path("runs/mappo"),
                   help="directory for best.pt, last.pt and train_log.csv")
    p.add_argument("--total-decisions", type=int, default=MappoConfig.total_decisions,
                   help="decisions of experience to train on (all rovers together)")
    p.add_argument("--seed", type=int, default=MappoConfig.seed, help="seed of the networks, the maps drawn and sampling")
    p.add_argument("--shaping", default=MappoConfig.shaping, choices=("paper", "potential", "none"),
                   help="reward shaping: the paper's APF heuristic, potential-based, or Table 4 alone")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    cfg = MappoConfig(total_decisions=args.total_decisions, seed=args.seed, shaping=args.shaping)
    print(json.dumps(train(cfg, args.out, progress=not args.no_progress, command=" ".join(sys.argv)), indent=2))
    return 0
