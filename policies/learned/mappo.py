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
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
from tqdm import tqdm

from worldsim.config import SELECTION_SEEDS, WorldConfig, preset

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
    def __init__(self, actor_in: int, critic_in: int, hidden, n_actions: int = 7):
        super().__init__()
        self.actor = mlp(actor_in, hidden, n_actions, 0.01)
        self.critic = mlp(critic_in, hidden, 1, 1.0)


def train(cfg: MappoConfig, out_dir: Path, progress: bool = True, command: str = "") -> dict:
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
    t0, decisions, best = time.perf_counter(), 0, -1.0
    log_file = open(out_dir / "train_log.csv", "w", newline="")
    log = csv.writer(log_file)
    log.writerow(["decisions", "wall_s", "episodes", "train_success", "mean_reward", "eval_success", "eval_path_length"])
    recent: list[tuple[float, bool]] = []
    episodes, next_eval = 0, cfg.eval_every
    bar = tqdm(total=cfg.total_decisions, unit="dec", disable=not progress, dynamic_ncols=True)
    T, B = cfg.rollout, cfg.n_envs
    while decisions < cfg.total_decisions:
        buf_c = np.zeros((T, B, feats.shape[1]), dtype=np.float32)
        buf_a_in = np.zeros((T, B, a_in.shape[1]), dtype=np.float32)
        buf_act, buf_logp = np.zeros((T, B), dtype=np.int64), np.zeros((T, B), dtype=np.float32)
        buf_r, buf_done, buf_v = np.zeros((T, B), np.float32), np.zeros((T, B), np.float32), np.zeros((T + 1, B), np.float32)
        buf_boot = np.zeros((T, B), np.float32)  # value of the final state of truncated episodes
        for t in range(T):
            with torch.no_grad():
                logits = net.actor(torch.from_numpy(a_in))
                dist = torch.distributions.Categorical(logits=logits)
                act = dist.sample()
                buf_logp[t] = dist.log_prob(act).numpy()
                buf_v[t] = net.critic(torch.from_numpy(feats)).squeeze(1).numpy()
            buf_c[t], buf_a_in[t], buf_act[t] = feats, a_in, act.numpy()
            tracker.record_actions(obs, buf_act[t])
            st = vec.step(buf_act[t])
            done = st.terminated | st.truncated
            next_feats = tracker.features(st.final_obs)
            if st.truncated.any():
                with torch.no_grad():
                    v_final = net.critic(torch.from_numpy(next_feats)).squeeze(1).numpy()
                buf_boot[t] = np.where(st.truncated, v_final, 0.0)
            if done.any():
                ids = np.flatnonzero(done)
                tracker.reset(ids)
                next_feats[ids] = tracker.features(st.obs[ids], ids)
                for _, _, m in st.finished:
                    recent = (recent + [(m.total_reward, m.success)])[-200:]
                    episodes += 1
            buf_r[t], buf_done[t] = st.rewards * cfg.reward_scale, done
            obs, feats = st.obs, next_feats
            a_in = actor_input(feats, wcfg, keep)
        with torch.no_grad():
            buf_v[T] = net.critic(torch.from_numpy(feats)).squeeze(1).numpy()
        adv = np.zeros((T, B), np.float32)
        last = np.zeros(B, np.float32)
        for t in reversed(range(T)):
            nonterm = 1.0 - buf_done[t]
            next_v = buf_v[t + 1] * nonterm + buf_boot[t]  # truncated: bootstrap from the final state
            delta = buf_r[t] + cfg.gamma * next_v - buf_v[t]
            last = delta + cfg.gamma * cfg.gae_lambda * nonterm * last
            adv[t] = last
        ret = adv + buf_v[:T]
        flat = lambda x: torch.from_numpy(x.reshape(T * B, *x.shape[2:]))
        c_in, ai, acts, old_logp, advs, rets = map(flat, (buf_c, buf_a_in, buf_act, buf_logp, adv, ret))
        for _ in range(cfg.epochs):
            perm = torch.randperm(T * B)
            for k in range(0, T * B, cfg.minibatch):
                mb = perm[k: k + cfg.minibatch]
                dist = torch.distributions.Categorical(logits=net.actor(ai[mb]))
                ratio = (dist.log_prob(acts[mb]) - old_logp[mb]).exp()
                a = advs[mb]
                a = (a - a.mean()) / (a.std() + 1e-8)
                pg = -torch.min(ratio * a, ratio.clamp(1 - cfg.clip, 1 + cfg.clip) * a).mean()
                v_loss = ((net.critic(c_in[mb]).squeeze(1) - rets[mb]) ** 2).mean()
                loss = pg + cfg.value_coef * v_loss - cfg.entropy * dist.entropy().mean()
                optim.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(net.parameters(), cfg.max_grad_norm)
                optim.step()
        decisions += T * B
        bar.update(T * B)
        if recent:
            r = np.array(recent)
            bar.set_postfix(rew=f"{r[:, 0].mean():.0f}", succ=f"{r[:, 1].mean():.2f}")
        if decisions >= next_eval or decisions >= cfg.total_decisions:
            next_eval += cfg.eval_every
            ev = evaluate_net(net, wcfg, keep, list(SELECTION_SEEDS)[: cfg.eval_maps])
            r = np.array(recent) if recent else np.full((1, 2), np.nan)
            log.writerow([decisions, round(time.perf_counter() - t0, 1), episodes, r[:, 1].mean(), r[:, 0].mean(),
                          ev["success"], ev["path_length"]])
            log_file.flush()
            payload = {"world_config": wcfg.to_dict(), "rainbow_config": cfg.to_dict(), "obs_size": int(feats.shape[1]),
                       "actor_in": int(a_in.shape[1]), "state_dict": net.state_dict(),
                       "train": {"decisions": decisions, "seed": cfg.seed, "command": command, "selection": ev}}
            checkpoint.save(out_dir / "last.pt", payload)
            if ev["success"] > best:
                best = ev["success"]
                checkpoint.save(out_dir / "best.pt", payload)
            tqdm.write(f"[{decisions:>9,d}] MAPPO selection success {ev['success']:.3f}", file=sys.stderr)
    bar.close()
    log_file.close()
    summary = {"decisions": decisions, "wall_s": round(time.perf_counter() - t0, 1), "best_selection_success": best}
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
    p = sub.add_parser("train-mappo", help="train the MAPPO baseline (decentralized actors, centralized critic)",
                       description=__doc__)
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
