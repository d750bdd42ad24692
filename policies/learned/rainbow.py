"""Rainbow DQN (Hessel et al. 2018) for the centralized cycling controller — one file, top to bottom.

All six parts: double Q-learning, dueling heads, prioritized replay (beta annealed),
n-step returns, C51 distributional values, noisy linear layers (noise resampled every
step, target net too) — or, as the paper trained, epsilon-greedy exploration with the
noisy layers held at their mean. Hyperparameters live in `RainbowConfig`; `PAPER` holds
the paper's Table 3 values, `PAPER_EXPERIMENT` the paper's experiment at this project's
budget, the defaults are the tuned belief-observation ones (docs/results.md compares them).

Speed (benchmarks/bench_training.py): precision follows the CPU (`precision="auto"`): the
trunk's matrix products run in bfloat16 under autocast only where the CPU multiplies bfloat16
natively (AMX or AVX-512 BF16; master weights and Adam stay float32), in float32 elsewhere
(an AVX2-only EPYC emulates bfloat16: measured 7x slower than float32 there); Adam is fused, and
n-step returns are assembled for all envs at once.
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
    """Every setting of a training run; each attribute's docstring is its `lunarfleet train --help` text."""

    # environment
    preset: str = "paper"
    """the world preset trained on (worldsim.config.PRESETS)"""
    shaping: str = "potential"
    """reward shaping: "paper" (the APF heuristic added), "potential" (F = gamma Phi(s') - Phi(s)) or "none" (Table 4 alone)"""
    shaping_gamma: float = 1.0
    """gamma of the potential shaping; below 1 a negative Phi pays (1-gamma)|Phi| per step for standing still
    or oscillating (measured: greedy rovers oscillated), 1.0 adds no such bonus"""
    observation: str = "belief"
    """the policy's input: "paper": Eq. 12 only; "belief": Eq. 12 + policies.features.belief route hints; "ego": policies.features.ego's egocentric
    belief crop (memory, no planning: the end-to-end policy)"""
    engine: str = "scalar"
    """the worlds trained in: "batch": worldsim.batch.BatchWorld (fast, NumPy); "scalar": one engine.World per env"""
    n_envs: int = 64
    """worlds stepped side by side"""
    total_decisions: int = 2_000_000
    """decisions of experience to train on (all envs together)"""
    seed: int = 1
    """seed of the networks, exploration and the maps drawn"""
    train_seed_base: int = 100_000
    """training maps use seeds >= this; never the validation (1000-1199) or selection (2000-2199) suites"""
    n_train_maps: int = 20_000
    """distinct training maps (seeds train_seed_base ...)"""
    # learning
    lr: float = 2.5e-4
    """Adam learning rate"""
    adam_eps: float = 1.5e-4
    """Adam epsilon"""
    gamma: float = 0.97
    """discount factor"""
    batch_size: int = 128
    """replayed transitions per gradient step"""
    hidden: tuple[int, ...] = (512, 256)
    """widths of the trunk's hidden layers"""
    target_update: int = 100
    """gradient steps between target-net copies (1000 learned nothing in 300k decisions)"""
    updates_per_step: int = 1
    """gradient steps per vector step of n_envs decisions (when replay_ratio is 0)"""
    replay_ratio: float = 0.0
    """replayed samples per decision: batch_size * updates / decisions; 0: use updates_per_step"""
    precision: str = "auto"
    """"bf16": learner and acting forward passes under bfloat16 autocast; "fp32"; "auto": bf16 where the CPU
    multiplies bfloat16 natively (amx_bf16 or avx512_bf16 flags), else fp32 (the run prints and records the choice)"""
    torch_threads: int = 2
    """torch intra-op threads"""
    learning_starts: int = 20_000
    """decisions before the first update"""
    reward_scale: float = 0.01
    """rewards are multiplied by this: returns of ~1100 -> ~11 fit the C51 support"""
    grad_clip: float = 10.0
    """gradient-norm clip"""
    # Rainbow parts
    buffer_size: int = 200_000
    """replay capacity, in transitions"""
    n_step: int = 3
    """n of the n-step returns"""
    atoms: int = 201
    """C51 atoms; 201 are 7.5 reward units apart: a blocked move (-8 vs -0.5) is one atom"""
    v_min: float = -3.0
    """lowest value of the C51 support (scaled rewards)"""
    v_max: float = 12.0
    """highest value of the C51 support (scaled rewards)"""
    per_alpha: float = 0.5
    """prioritized replay: priority exponent"""
    per_beta0: float = 0.4
    """prioritized replay: importance-sampling exponent at the start, annealed linearly to 1"""
    per_eps: float = 1e-6
    """prioritized replay: added to every priority"""
    noisy_sigma0: float = 0.1
    """initial noise of the noisy layers (0.5 drowned the small action differences of this task)"""
    exploration: str = "noisy"
    """exploration: "noisy" (Rainbow's noisy nets) or "epsilon" (the paper's epsilon-greedy; the noisy layers stay at
    their mean)"""
    eps_start: float = 0.6
    """epsilon-greedy: epsilon at the start"""
    eps_end: float = 0.05
    """epsilon-greedy: epsilon after eps_decay decisions"""
    eps_decay: int = 2_000_000
    """epsilon-greedy: decisions over which epsilon decays linearly"""
    guide_prob: float = 0.5
    """guided exploration: the probability that a decision takes the belief-greedy action instead of the
    agent's (off-policy, so Q-learning learns from it, and successes enter the replay from the start)"""
    guide_decisions: int = 500_000
    """guided exploration: decisions over which guide_prob anneals linearly to 0"""
    demo_margin: float = 0.1
    """DQfD's large-margin loss (Hester et al. 2018) on guided transitions: the guide's action must beat
    every other by this margin in expected Q"""
    demo_weight: float = 1.0
    """weight of the large-margin loss; 0 turns it off"""
    # bookkeeping
    eval_every: int = 100_000
    """decisions between selection-suite evaluations"""
    eval_maps: int = 200
    """selection maps per evaluation"""
    log_every: int = 10_000
    """decisions between rows of train_log.csv"""

    def to_dict(self) -> dict:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        return d


    def __post_init__(self) -> None:
        for name, allowed in (("engine", ("scalar", "batch")), ("precision", ("auto", "fp32", "bf16")),
                              ("exploration", ("noisy", "epsilon")), ("observation", ("paper", "belief", "ego"))):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name}={getattr(self, name)!r} is invalid: must be one of {allowed}")
        for name in ("n_envs", "batch_size", "total_decisions", "n_train_maps", "buffer_size", "n_step", "atoms"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)!r} is invalid: must be >= 1")
        if self.replay_ratio < 0 or self.torch_threads < 1 or not 0 <= self.eps_end <= self.eps_start <= 1:
            raise ValueError("replay_ratio must be >= 0, torch_threads >= 1 and 0 <= eps_end <= eps_start <= 1")

    def epsilon(self, decisions: int) -> float:
        """The exploration rate after `decisions` (epsilon mode)."""
        frac = min(1.0, decisions / self.eps_decay) if self.eps_decay else 1.0
        return self.eps_start + frac * (self.eps_end - self.eps_start)


# Paper Table 3, as written: epsilon 0.6, buffer 80,000, lr 3e-5, gamma 0.9, batch 64, [512, 256],
# target update 320; the C51 support and atoms are Tianshou's defaults (the paper's framework)
PAPER = RainbowConfig(lr=3e-5, gamma=0.9, batch_size=64, hidden=(512, 256), target_update=320, buffer_size=80_000,
                      atoms=51, v_min=-10.0, v_max=10.0, exploration="epsilon", eps_start=0.6,
                      guide_prob=0.0, demo_weight=0.0)

# The paper's experiment at this project's budget (docs/results.md, "The paper's experiment"): Eq. 12,
# paper shaping, epsilon-greedy, Table 3 with the changes that reach >= 4 replayed samples per decision
# at thousands of decisions/s on CPU cores: batch 512 (8x Table 3's; lr 3e-5 -> 1e-4, between the
# square-root and linear scaling rules), the CPU's native precision, one torch thread (two seeds train side
# by side on this 2-core machine); epsilon decays 0.6 -> 0.05 over the first 2e6 decisions
PAPER_EXPERIMENT = RainbowConfig(**{
    **PAPER.to_dict(), "hidden": PAPER.hidden, "observation": "paper", "shaping": "paper", "engine": "batch",
    "n_envs": 512, "batch_size": 512, "lr": 1e-4, "replay_ratio": 4.0, "precision": "auto", "torch_threads": 1,
    "learning_starts": 20_000, "total_decisions": 5_000_000, "n_train_maps": 2000, "eval_every": 250_000,
    "eps_decay": 2_000_000})


# The end-to-end policy: the egocentric belief crop (memory, no planning), geodesic potential
# shaping (the privileged signal is in the reward only), no guide and no demonstration loss, so every
# decision part is learned. n_step = 4 = two turns of each of the 2 rovers: the bootstrap state is the
# acting rover's own next view, not the other rover's; epsilon-greedy (pilots with noisy nets at sigma 0.1,
# n_step 3 and 4, had no selection success by 400k decisions, epsilon-greedy 3% at 500k); the batch
# engine's speed; [256, 256] keeps NumPy inference at batch 1 inside the 0.1 ms budget
END_TO_END = RainbowConfig(observation="ego", shaping="potential", engine="batch", n_envs=256, batch_size=256,
                           hidden=(256, 256), atoms=101, n_step=4, lr=2.5e-4, replay_ratio=4.0, precision="auto",
                           torch_threads=1, exploration="epsilon", eps_start=0.5, eps_end=0.01, eps_decay=1_000_000,
                           guide_prob=0.0, demo_weight=0.0, total_decisions=8_000_000, n_train_maps=4000,
                           eval_every=250_000, learning_starts=20_000)


def native_bf16_flags() -> list[str]:
    """The CPU flags that say it multiplies bfloat16 matrices in hardware (amx_bf16, avx512_bf16);
    without them oneDNN emulates bfloat16 in float32 arithmetic, slower than float32 itself."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = next(line.split(":", 1)[1].split() for line in f if line.startswith("flags"))
    except (OSError, StopIteration):  # not Linux: none known, so float32
        return []
    return [f for f in ("amx_bf16", "avx512_bf16") if f in flags]


def resolve_precision(precision: str) -> tuple[str, str]:
    """The precision a run computes in and why: "auto" is "bf16" only on a CPU with native bfloat16."""
    if precision != "auto":
        return precision, "set explicitly"
    flags = native_bf16_flags()
    if flags:
        return "bf16", f"auto: the CPU multiplies bfloat16 natively ({', '.join(flags)})"
    return "fp32", "auto: no amx_bf16 or avx512_bf16 on this CPU, where bfloat16 would be emulated"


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
        """Log-probabilities over atoms, (B, A, atoms).

        The heads always run in float32, also under a bfloat16 autocast of the trunk: the
        advantages between actions are ~0.5% of the values here, bfloat16's own resolution."""
        z = self.trunk(x)
        with torch.autocast("cpu", enabled=False):
            z = z.float()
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
    """Turns 1-step transitions of B envs into n-step ones: R = sum_k gamma^k r_k, discount gamma^n.

    All envs step together, so one ring of the last n steps (n, B, ...) serves them all; an
    env's pending steps are the last `count[e]` slots. Vectorised over envs: the loops run
    over n (3), never over B.
    """

    def __init__(self, n_envs: int, n: int, gamma: float):
        self.n, self.gamma, self.n_envs = n, gamma, n_envs
        self.count = np.zeros(n_envs, dtype=np.int64)
        self.t = 0
        self.obs: np.ndarray | None = None
        self.actions = np.zeros((n, n_envs), dtype=np.int64)
        self.rewards = np.zeros((n, n_envs), dtype=np.float64)
        self.demo = np.zeros((n, n_envs), dtype=bool)

    def _returns(self, envs: np.ndarray, start: np.ndarray, length: np.ndarray) -> np.ndarray:
        ret = np.zeros(len(envs))
        for k in range(self.n):
            live = k < length
            ret += np.where(live, self.gamma ** k * self.rewards[(start + k) % self.n, envs], 0.0)
        return ret

    def push(self, obs, actions, rewards, next_obs, terminated, done, demo=None):
        """Feed one vector step; returns the completed n-step transitions
        (obs, a, R, next_obs, discount, demo), or None."""
        n, t = self.n, self.t
        if self.obs is None:
            self.obs = np.zeros((n, self.n_envs) + obs.shape[1:], dtype=np.float32)
        slot = t % n
        self.obs[slot], self.actions[slot], self.rewards[slot] = obs, actions, rewards
        self.demo[slot] = False if demo is None else demo
        self.count += 1
        done = np.asarray(done, dtype=bool)
        full = np.flatnonzero((self.count == n) & ~done)  # a whole window, bootstrapped
        envs_out, start_out, len_out = [full], [np.full(len(full), t - n + 1)], [np.full(len(full), n)]
        ended = np.flatnonzero(done)  # flush every pending step, oldest first
        for j in range(n):
            e = ended[self.count[ended] > j]
            c = self.count[e]
            envs_out.append(e)
            start_out.append(t - c + 1 + j)
            len_out.append(c - j)
        self.count[full] = n - 1
        self.count[ended] = 0
        self.t += 1
        envs, start, length = np.concatenate(envs_out), np.concatenate(start_out), np.concatenate(len_out)
        if not len(envs):
            return None
        slots = start % n
        disc = np.where(np.asarray(terminated, dtype=bool)[envs], 0.0, self.gamma ** length)
        return (self.obs[slots, envs], self.actions[slots, envs], self._returns(envs, start, length).astype(np.float32),
                np.asarray(next_obs)[envs], disc.astype(np.float32), self.demo[slots, envs])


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
        self.optim = torch.optim.Adam(self.online.parameters(), lr=c.lr, eps=c.adam_eps, fused=True)
        self.noisy = c.exploration == "noisy"  # else the noisy layers stay at their mean (epsilon-greedy)
        if not self.noisy:
            for net in (self.online, self.target):
                net.value.eps_in.zero_(), net.value.eps_out.zero_()
                net.advantage.eps_in.zero_(), net.advantage.eps_out.zero_()
        self.updates = 0
        self.precision, self.precision_reason = resolve_precision(c.precision)

    def _autocast(self):
        return torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.precision == "bf16")

    @torch.no_grad()
    def act(self, obs: np.ndarray, explore: bool = True) -> np.ndarray:
        """Greedy on the expected Q; with noisy exploration the noisy layers are resampled each step
        (epsilon-greedy draws its random actions in the trainer)."""
        explore = explore and self.noisy
        self.online.train(explore)
        if explore:
            self.online.reset_noise()
        with self._autocast():
            log_p = self.online(torch.from_numpy(obs))
        return expected_q(log_p.float(), self.support).argmax(dim=1).numpy()

    def learn(self, buf: PrioritizedReplay, beta: float) -> dict[str, float]:
        c = self.cfg
        idx, weights = buf.sample(c.batch_size, beta)
        obs = torch.from_numpy(buf.obs[idx])
        next_obs = torch.from_numpy(buf.next_obs[idx])
        actions = torch.from_numpy(buf.actions[idx])
        returns = torch.from_numpy(buf.returns[idx]) * c.reward_scale
        discounts = torch.from_numpy(buf.discounts[idx])
        self.online.train(self.noisy)
        self.target.train(self.noisy)
        if self.noisy:
            self.online.reset_noise()
            self.target.reset_noise()
        rows = torch.arange(len(idx))
        with torch.no_grad():
            with self._autocast():
                online_next, target_next = self.online(next_obs), self.target(next_obs)
            next_a = expected_q(online_next.float(), self.support).argmax(dim=1)  # double Q: online picks
            next_probs = target_next.float().exp()[rows, next_a]  # target evaluates
            target_probs = project_distribution(next_probs, returns, discounts, self.support)
        with self._autocast():
            log_p_all = self.online(obs)
        log_p_all = log_p_all.float()
        log_p = log_p_all[rows, actions]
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
