"""Rainbow DQN (Hessel et al. 2018) for the centralized cycling controller — one file, top to bottom.

All six parts: double Q-learning, dueling heads, prioritized replay (beta annealed),
n-step returns, C51 distributional values, noisy linear layers (noise resampled every
step, target net too). Hyperparameters live in `RainbowConfig`; `PAPER` holds the
paper's Table 3 values, the defaults are the tuned ones (docs/results.md compares them).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass
class RainbowConfig:
    # environment
    preset: str = "paper"
    shaping: str = "potential"
    shaping_gamma: float = 1.0  # F = Phi(s') - Phi(s): with gamma < 1 a negative Phi pays (1-gamma)|Phi| per
    # step for standing still or oscillating (measured: greedy rovers oscillated); 1.0 keeps the
    # shaping potential-based for the undiscounted task and adds no such bonus
    observation: str = "belief"  # "paper": Eq. 12 only; "belief": Eq. 12 + policies.belief features
    n_envs: int = 64
    total_decisions: int = 2_000_000
    seed: int = 1
    train_seed_base: int = 100_000  # training maps use seeds >= this; never 1000-1199 or 2000-2199
    n_train_maps: int = 20_000
    # learning
    lr: float = 2.5e-4
    adam_eps: float = 1.5e-4
    gamma: float = 0.97
    batch_size: int = 128
    hidden: tuple[int, ...] = (512, 256)
    target_update: int = 100  # gradient steps between target-net copies (1000 learned nothing in 300k decisions)
    updates_per_step: int = 1  # gradient steps per vector step of n_envs decisions
    learning_starts: int = 20_000  # decisions before the first update
    reward_scale: float = 0.01  # returns of ~1100 -> ~11 fit the C51 support
    grad_clip: float = 10.0
    # Rainbow parts
    buffer_size: int = 200_000
    n_step: int = 3
    atoms: int = 201  # 7.5 reward units apart: a blocked move (-8 vs -0.5) is one atom
    v_min: float = -3.0
    v_max: float = 12.0
    per_alpha: float = 0.5
    per_beta0: float = 0.4  # annealed linearly to 1 over training
    per_eps: float = 1e-6
    noisy_sigma0: float = 0.1  # 0.5 drowned the small action differences of this task
    # guided exploration: with probability guide_prob (annealed linearly to 0 over guide_decisions)
    # a decision takes the belief-greedy action instead of the agent's; off-policy, so Q-learning
    # learns from it, and successes (the +800) enter the replay from the start
    guide_prob: float = 0.5
    guide_decisions: int = 500_000
    # DQfD's large-margin loss (Hester et al. 2018) on guided transitions: the guide's action must
    # beat every other by `demo_margin` in expected Q; weight 0 turns it off
    demo_margin: float = 0.1
    demo_weight: float = 1.0
    # bookkeeping
    eval_every: int = 100_000  # decisions between selection-suite evaluations
    eval_maps: int = 200
    log_every: int = 10_000

    def to_dict(self) -> dict:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        return d


# Paper Table 3 (epsilon 0.6 is replaced by noisy nets, as in Rainbow)
PAPER = RainbowConfig(lr=3e-5, gamma=0.9, batch_size=64, hidden=(512, 256), target_update=320, buffer_size=80_000,
                      atoms=51, v_min=-10.0, v_max=10.0, noisy_sigma0=0.5,
                      guide_prob=0.0, demo_weight=0.0)


# ---------------------------------------------------------------------------------------------
# Noisy linear layer (Fortunato et al. 2018), factorised Gaussian noise
# ---------------------------------------------------------------------------------------------
class NoisyLinear(nn.Module):
    def __init__(self, n_in: int, n_out: int, sigma0: float = 0.5):
        super().__init__()
        self.n_in, self.n_out = n_in, n_out
        bound = 1.0 / math.sqrt(n_in)
        self.weight_mu = nn.Parameter(torch.empty(n_out, n_in).uniform_(-bound, bound))
        self.weight_sigma = nn.Parameter(torch.full((n_out, n_in), sigma0 / math.sqrt(n_in)))
        self.bias_mu = nn.Parameter(torch.empty(n_out).uniform_(-bound, bound))
        self.bias_sigma = nn.Parameter(torch.full((n_out,), sigma0 / math.sqrt(n_in)))
        self.register_buffer("eps_in", torch.zeros(n_in))
        self.register_buffer("eps_out", torch.zeros(n_out))
        self.reset_noise()

    @staticmethod
    def _f(x: torch.Tensor) -> torch.Tensor:
        return x.sign() * x.abs().sqrt()

    def reset_noise(self) -> None:
        self.eps_in.copy_(self._f(torch.randn(self.n_in)))
        self.eps_out.copy_(self._f(torch.randn(self.n_out)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training:  # evaluation: the mean weights, deterministic
            return F.linear(x, self.weight_mu, self.bias_mu)
        w = self.weight_mu + self.weight_sigma * torch.outer(self.eps_out, self.eps_in)
        b = self.bias_mu + self.bias_sigma * self.eps_out
        return F.linear(x, w, b)


# ---------------------------------------------------------------------------------------------
# Dueling C51 network
# ---------------------------------------------------------------------------------------------
class RainbowNet(nn.Module):
    def __init__(self, obs_size: int, n_actions: int, hidden: tuple[int, ...], atoms: int, sigma0: float):
        super().__init__()
        layers: list[nn.Module] = []
        last = obs_size
        for h in hidden:
            layers += [nn.Linear(last, h), nn.ReLU()]
            last = h
        self.trunk = nn.Sequential(*layers)
        self.value = NoisyLinear(last, atoms, sigma0)
        self.advantage = NoisyLinear(last, n_actions * atoms, sigma0)
        self.n_actions, self.atoms = n_actions, atoms

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Log-probabilities over atoms, (B, A, atoms)."""
        z = self.trunk(x)
        v = self.value(z).view(-1, 1, self.atoms)
        a = self.advantage(z).view(-1, self.n_actions, self.atoms)
        return F.log_softmax(v + a - a.mean(dim=1, keepdim=True), dim=2)

    def reset_noise(self) -> None:
        self.value.reset_noise()
        self.advantage.reset_noise()


def expected_q(log_probs: torch.Tensor, support: torch.Tensor) -> torch.Tensor:
    return (log_probs.exp() * support).sum(dim=2)


# ---------------------------------------------------------------------------------------------
# C51 projection (Bellemare et al. 2017) — keeps all mass when l == u
# ---------------------------------------------------------------------------------------------
def project_distribution(next_probs: torch.Tensor, rewards: torch.Tensor, discounts: torch.Tensor,
                         support: torch.Tensor) -> torch.Tensor:
    """Project r + discount * z onto the fixed support. discounts = gamma^n * (1 - terminal)."""
    v_min, v_max = float(support[0]), float(support[-1])
    atoms = support.numel()
    dz = (v_max - v_min) / (atoms - 1)
    tz = (rewards[:, None] + discounts[:, None] * support[None, :]).clamp(v_min, v_max)
    b = (tz - v_min) / dz
    lo, hi = b.floor().long(), b.ceil().long()
    # where b is an integer lo == hi: give the whole mass to that atom
    lo_w = torch.where(lo == hi, torch.ones_like(b), hi.float() - b)
    hi_w = torch.where(lo == hi, torch.zeros_like(b), b - lo.float())
    out = torch.zeros_like(next_probs)
    out.scatter_add_(1, lo, next_probs * lo_w)
    out.scatter_add_(1, hi, next_probs * hi_w)
    return out


# ---------------------------------------------------------------------------------------------
# Prioritized replay (Schaul et al. 2016), proportional, sum tree
# ---------------------------------------------------------------------------------------------
class SumTree:
    def __init__(self, capacity: int):
        self.capacity = 1 << (capacity - 1).bit_length()
        self.tree = np.zeros(2 * self.capacity, dtype=np.float64)

    def update(self, idx: np.ndarray, values: np.ndarray) -> None:
        pos = idx + self.capacity
        self.tree[pos] = values
        pos = np.unique(pos // 2)
        while pos[0] >= 1:
            self.tree[pos] = self.tree[2 * pos] + self.tree[2 * pos + 1]
            if pos[0] == 1:
                break
            pos = np.unique(pos // 2)

    @property
    def total(self) -> float:
        return float(self.tree[1])

    def find(self, mass: np.ndarray) -> np.ndarray:
        """Leaf index whose cumulative range holds each mass value (vectorised descent)."""
        pos = np.ones(len(mass), dtype=np.int64)
        mass = mass.copy()
        while pos[0] < self.capacity:
            left = 2 * pos
            go_right = mass >= self.tree[left]
            mass = np.where(go_right, mass - self.tree[left], mass)
            pos = np.where(go_right, left + 1, left)
        return pos - self.capacity


class PrioritizedReplay:
    def __init__(self, capacity: int, obs_size: int, alpha: float, eps: float, rng: np.random.Generator):
        self.capacity, self.alpha, self.eps, self.rng = capacity, alpha, eps, rng
        self.obs = np.zeros((capacity, obs_size), dtype=np.float32)
        self.next_obs = np.zeros((capacity, obs_size), dtype=np.float32)
        self.actions = np.zeros(capacity, dtype=np.int64)
        self.returns = np.zeros(capacity, dtype=np.float32)
        self.discounts = np.zeros(capacity, dtype=np.float32)  # gamma^k, 0 after a terminal state
        self.demo = np.zeros(capacity, dtype=bool)  # the first action came from the guide
        self.tree = SumTree(capacity)
        self.max_priority = 1.0
        self.size = self.pos = 0

    def add(self, obs, actions, returns, next_obs, discounts, demo=None) -> None:
        k = len(actions)
        idx = (self.pos + np.arange(k)) % self.capacity
        self.obs[idx], self.next_obs[idx], self.actions[idx] = obs, next_obs, actions
        self.returns[idx], self.discounts[idx] = returns, discounts
        self.demo[idx] = False if demo is None else demo
        self.tree.update(idx, np.full(k, self.max_priority ** self.alpha))
        self.pos = (self.pos + k) % self.capacity
        self.size = min(self.size + k, self.capacity)

    def sample(self, batch: int, beta: float) -> tuple[np.ndarray, np.ndarray]:
        """Indices drawn with probability p_i^alpha / sum, and normalised importance weights."""
        total = self.tree.total
        bounds = np.linspace(0.0, total, batch + 1)
        mass = self.rng.uniform(bounds[:-1], bounds[1:])  # stratified
        idx = np.minimum(self.tree.find(mass), self.size - 1)
        probs = self.tree.tree[idx + self.tree.capacity] / total
        weights = (self.size * probs) ** (-beta)
        return idx, (weights / weights.max()).astype(np.float32)

    def update_priorities(self, idx: np.ndarray, priorities: np.ndarray) -> None:
        priorities = np.abs(priorities) + self.eps
        self.max_priority = max(self.max_priority, float(priorities.max()))
        self.tree.update(idx, priorities ** self.alpha)


# ---------------------------------------------------------------------------------------------
# n-step returns, per environment
# ---------------------------------------------------------------------------------------------
class NStepAccumulator:
    """Turns 1-step transitions of B envs into n-step ones: R = sum_k gamma^k r_k, discount gamma^n."""

    def __init__(self, n_envs: int, n: int, gamma: float):
        self.n, self.gamma = n, gamma
        self.pending: list[list[tuple[np.ndarray, int, float, bool]]] = [[] for _ in range(n_envs)]

    def push(self, obs, actions, rewards, next_obs, terminated, done, demo=None):
        """Feed one vector step; returns the completed n-step transitions
        (obs, a, R, next_obs, discount, demo)."""
        out_o, out_a, out_r, out_n, out_d, out_x = [], [], [], [], [], []
        for e in range(len(actions)):
            q = self.pending[e]
            q.append((obs[e], int(actions[e]), float(rewards[e]), bool(demo[e]) if demo is not None else False))
            flush = done[e]
            while q and (len(q) == self.n or flush):
                ret = sum(self.gamma ** k * x[2] for k, x in enumerate(q))
                out_o.append(q[0][0]); out_a.append(q[0][1]); out_r.append(ret); out_n.append(next_obs[e])
                out_d.append(0.0 if terminated[e] else self.gamma ** len(q)); out_x.append(q[0][3])
                q.pop(0)
                if not flush:
                    break
        if not out_a:
            return None
        return (np.stack(out_o), np.array(out_a), np.array(out_r, dtype=np.float32), np.stack(out_n),
                np.array(out_d, dtype=np.float32), np.array(out_x, dtype=bool))


# ---------------------------------------------------------------------------------------------
# The agent: acting and learning
# ---------------------------------------------------------------------------------------------
@dataclass
class Agent:
    cfg: RainbowConfig
    obs_size: int
    n_actions: int = 7
    online: RainbowNet = field(init=False)
    target: RainbowNet = field(init=False)

    def __post_init__(self):
        c = self.cfg
        self.support = torch.linspace(c.v_min, c.v_max, c.atoms)
        make = lambda: RainbowNet(self.obs_size, self.n_actions, tuple(c.hidden), c.atoms, c.noisy_sigma0)
        self.online, self.target = make(), make()
        self.target.load_state_dict(self.online.state_dict())
        self.optim = torch.optim.Adam(self.online.parameters(), lr=c.lr, eps=c.adam_eps)
        self.updates = 0

    @torch.no_grad()
    def act(self, obs: np.ndarray, explore: bool = True) -> np.ndarray:
        """Greedy on the expected Q; exploration comes from the noisy layers (resampled each step)."""
        self.online.train(explore)
        if explore:
            self.online.reset_noise()
        q = expected_q(self.online(torch.from_numpy(obs)), self.support)
        return q.argmax(dim=1).numpy()

    def learn(self, buf: PrioritizedReplay, beta: float) -> dict[str, float]:
        c = self.cfg
        idx, weights = buf.sample(c.batch_size, beta)
        obs = torch.from_numpy(buf.obs[idx])
        next_obs = torch.from_numpy(buf.next_obs[idx])
        actions = torch.from_numpy(buf.actions[idx])
        returns = torch.from_numpy(buf.returns[idx]) * c.reward_scale
        discounts = torch.from_numpy(buf.discounts[idx])
        self.online.train()
        self.target.train()
        self.online.reset_noise()
        self.target.reset_noise()
        with torch.no_grad():
            next_a = expected_q(self.online(next_obs), self.support).argmax(dim=1)  # double Q: online picks
            next_probs = self.target(next_obs).exp()[torch.arange(len(idx)), next_a]  # target evaluates
            target_probs = project_distribution(next_probs, returns, discounts, self.support)
        log_p_all = self.online(obs)
        log_p = log_p_all[torch.arange(len(idx)), actions]
        loss_each = -(target_probs * log_p).sum(dim=1)
        loss = (torch.from_numpy(weights) * loss_each).mean()
        demo = torch.from_numpy(buf.demo[idx])
        if c.demo_weight > 0 and bool(demo.any()):
            q = expected_q(log_p_all[demo], self.support)
            a_e = actions[demo]
            margins = torch.full_like(q, c.demo_margin).scatter(1, a_e[:, None], 0.0)
            loss = loss + c.demo_weight * ((q + margins).max(dim=1).values - q.gather(1, a_e[:, None]).squeeze(1)).mean()
        self.optim.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(self.online.parameters(), c.grad_clip)
        self.optim.step()
        buf.update_priorities(idx, loss_each.detach().numpy())
        self.updates += 1
        if self.updates % c.target_update == 0:
            self.target.load_state_dict(self.online.state_dict())
        q_mean = float(expected_q(log_p.detach().unsqueeze(1), self.support).mean())
        return {"loss": float(loss.detach()), "q": q_mean}
