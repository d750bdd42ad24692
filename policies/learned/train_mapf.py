"""Train learned-mapf (policies/learned/mapf_policy.py): behaviour cloning of our refined LaCAM, then DAgger.

One stage per command, each skipped when its output exists (so a run resumes where it stopped), all in
Config.out (runs/mapf/ by default); scripts/mapf.sh runs them in order:

  instances   POGEMA's generator (GridConfig(height, width, density, num_agents, seed)): random maps over the
              benchmark's range (17-21 cells a side, density 0.1-0.3), 8-64 agents, seeds from Config.seed;
              never the benchmark's maps or seeds. Needs pogema (.venv-pogema).  -> instances.npz
  teacher     LaCAM refined for teacher_refine_s CPU s on each train instance; every step of its plan is a
              state, every agent's next move its label.                     -> data_0.npz
  train K     an MLP on data_0..K (cross-entropy, Adam), torch on 1 thread  -> net_K.pt, net_K.npz
  dagger K    net_{K-1}.npz + the CS-PIBT shield play the dagger instances; every dagger_every steps LaCAM is
              solved again from the configuration they reached and labels every agent's next move.
                                                                            -> data_K.npz
  ship        the last round's net_K.npz -> policies/shipped/learned_mapf.npz

A state is stored as the instance's index and every agent's flat cell; the features are made from it when
training (policies/learned/mapf_features.py), so the data files stay small. The refinement's budget is CPU time,
so on a slower or busier machine the labels can differ; the instances do not.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass
from multiprocessing import Pool
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from policies import checkpoint  # noqa: E402
from policies.learned.mapf_features import N_FEATURES, RADIUS, MapfFeatures  # noqa: E402
from policies.learned.mapf_policy import MOVES, SHIPPED, LearnedMapfPolicy  # noqa: E402
from policies.planners.lacam import Lacam, LacamBudgetError, LacamParams  # noqa: E402
from policies.planners.lacam_refine import RefineParams, refine  # noqa: E402


@dataclass
class Config:
    out: str = "runs/mapf"
    seed: int = 7  # every instance's map and POGEMA seed derive from it (the benchmark's seed is 0: never used)
    train_instances: int = 320
    dagger_instances: int = 64  # instances of their own, played by the student
    agents: tuple[int, ...] = (8, 16, 24, 32, 40, 48, 56, 64)  # drawn uniformly per instance
    side: tuple[int, int] = (17, 21)  # height and width drawn in this range (inclusive)
    density: tuple[float, float] = (0.1, 0.3)
    max_steps: int = 128  # POGEMA's episode length on the benchmark
    teacher_refine_s: float = 0.5  # CPU s of LaCAM refinement per teacher plan
    dagger_refine_s: float = 0.2  # per re-solve from a student's configuration
    dagger_every: int = 8  # steps between re-solved states along a student's episode
    dagger_rounds: int = 3
    dagger_weight: int = 4  # each DAgger sample counts this many times in training (they are ~10% of the states)
    lacam_time_s: float = 10.0
    hidden: tuple[int, ...] = (256, 128)
    epochs: int = 6
    batch: int = 1024
    lr: float = 1e-3
    weight_decay: float = 1e-5
    workers: int = 2  # processes labelling instances
    torch_seed: int = 0


# ---- instances (POGEMA's generator) -------------------------------------------------------------------------------
def make_instances(cfg: Config, split: int, count: int) -> list[dict]:
    from pogema import GridConfig, pogema_v0
    from worldsim.pogema_adapter import from_env
    out = []
    for i in range(count):
        rng = np.random.default_rng([cfg.seed, split, i])
        h, w = (int(x) for x in rng.integers(cfg.side[0], cfg.side[1] + 1, 2))
        n = int(rng.choice(cfg.agents))
        gc = GridConfig(height=h, width=w, density=float(rng.uniform(*cfg.density)), num_agents=n,
                        seed=1_000_000 * cfg.seed + 100_000 * split + i + 1, obs_radius=5,
                        max_episode_steps=cfg.max_steps, on_target="nothing", collision_system="soft",
                        observation_type="MAPF")
        env = pogema_v0(gc)
        env.reset()
        inst = from_env(env)
        out.append({"obstacles": inst.obstacles, "starts": inst.starts, "targets": inst.targets})
    return out


def save_instances(path: Path, splits: dict[str, list[dict]]) -> None:
    arrays = {f"{s}_{k}_{i}": v for s, insts in splits.items() for i, inst in enumerate(insts) for k, v in inst.items()}
    np.savez_compressed(path, **arrays, counts=json.dumps({s: len(v) for s, v in splits.items()}))


def load_instances(path: Path) -> dict[str, list[dict]]:
    with np.load(path) as z:
        counts = json.loads(str(z["counts"]))
        return {s: [{k: z[f"{s}_{k}_{i}"] for k in ("obstacles", "starts", "targets")} for i in range(c)]
                for s, c in counts.items()}


# ---- the teacher --------------------------------------------------------------------------------------------------
def solve(inst: dict, starts: np.ndarray, cfg: Config, refine_s: float) -> list[tuple[int, ...]] | None:
    """LaCAM's refined plan from `starts` (row, col) to the instance's targets; None when the search gives up."""
    try:
        lacam = Lacam(inst["obstacles"], starts, inst["targets"], LacamParams(time_limit_s=cfg.lacam_time_s))
        plan = lacam.solve().configs
    except LacamBudgetError:
        return None
    if plan and refine_s > 0:
        plan = refine(inst["obstacles"], plan, lacam.goals, lacam.pibt.dist, RefineParams(time_limit_s=refine_s)).configs
    return plan


def labels(a: np.ndarray, b: np.ndarray, w: int) -> np.ndarray:
    """The move index (POGEMA's order) of every agent from flat cells a to b."""
    d = np.column_stack(np.divmod(b, w)) - np.column_stack(np.divmod(a, w))
    return np.argmax((d[:, None, :] == MOVES[None]).all(axis=2), axis=1)


def teacher_states(job: tuple[int, dict, Config]) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """(instance, cells, labels) for every step of the teacher's plan of one instance."""
    i, inst, cfg = job
    plan = solve(inst, inst["starts"], cfg, cfg.teacher_refine_s)
    w = inst["obstacles"].shape[1]
    if not plan:
        return []
    cells = np.asarray(plan, dtype=np.int64)
    return [(i, cells[t], labels(cells[t], cells[t + 1], w)) for t in range(len(cells) - 1)]


def dagger_states(job: tuple[int, dict, Config, str]) -> tuple[list[tuple[int, np.ndarray, np.ndarray]], bool]:
    """The student (with its shield) plays one instance; states every dagger_every steps, labelled by LaCAM
    solved again from them; and whether the student solved the instance."""
    from worldsim.pogema_adapter import PogemaInstance, to_map
    i, inst, cfg, student = job
    m = to_map(PogemaInstance(inst["obstacles"], inst["starts"], inst["targets"]))
    policy = LearnedMapfPolicy(student)
    policy.reset(None, m, cfg.seed + i)  # the config is unused by the policy
    h, w = inst["obstacles"].shape
    goal = inst["targets"][:, 0] * w + inst["targets"][:, 1]
    cur = inst["starts"][:, 0] * w + inst["starts"][:, 1]
    out = []
    for t in range(cfg.max_steps):
        if np.array_equal(cur, goal):
            return out, True
        if t % cfg.dagger_every == 0:
            plan = solve(inst, np.column_stack(np.divmod(cur, w)), cfg, cfg.dagger_refine_s)
            if plan and len(plan) > 1:
                out.append((i, cur.copy(), labels(np.asarray(plan[0]), np.asarray(plan[1]), w)))
        cur = np.asarray(policy.joint_step(cur.tolist()), dtype=np.int64)
    return out, bool(np.array_equal(cur, goal))


def save_states(path: Path, states: list[tuple[int, np.ndarray, np.ndarray]], **meta) -> None:
    np.savez_compressed(path, inst=np.asarray([s[0] for s in states], dtype=np.int64),
                        n=np.asarray([len(s[1]) for s in states], dtype=np.int64),
                        cells=np.concatenate([s[1] for s in states]), labels=np.concatenate([s[2] for s in states]),
                        meta=json.dumps(meta))


def features_of(path: Path, insts: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """(X, y) of a data file: every stored state's features and labels."""
    with np.load(path) as z:
        inst, n, cells, y = z["inst"], z["n"], z["cells"], z["labels"]
    start = np.concatenate([[0], np.cumsum(n)])
    x = np.empty((len(cells), N_FEATURES), dtype=np.float16)
    made: dict[int, MapfFeatures] = {}
    for k, i in enumerate(inst):
        i = int(i)
        if i not in made:
            made = {i: MapfFeatures(insts[i]["obstacles"], insts[i]["targets"])}  # states come grouped by instance
        w = insts[i]["obstacles"].shape[1]
        c = cells[start[k]:start[k + 1]]
        x[start[k]:start[k + 1]] = made[i](np.column_stack(np.divmod(c, w)))
    return x, y.astype(np.int64)


# ---- training ------------------------------------------------------------------------------------------------------
def build_net(cfg: Config):
    import torch.nn as nn
    sizes = [N_FEATURES, *cfg.hidden, len(MOVES)]
    layers: list = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(a, b), nn.ReLU()]
    return nn.Sequential(*layers[:-1])


def export(net, path: Path, cfg: Config) -> None:
    """The Linear layers as w0, b0, w1, ... (w as inputs x outputs), rounded to float16 (the network plays
    the same on any machine that rounds alike), in the project's checkpoint container."""
    import torch.nn as nn
    lin = [m for m in net if isinstance(m, nn.Linear)]
    save_net(path, [m.weight.detach().numpy().T for m in lin], [m.bias.detach().numpy() for m in lin], cfg)


def save_net(path: Path, weights: list[np.ndarray], biases: list[np.ndarray], cfg: Config) -> None:
    """A learned-mapf checkpoint: its layers, the task it plays and how it was trained; the family
    table (policies/learned/families.py) knows it by its algo."""
    round16 = lambda a: np.asarray(a, np.float16).astype(np.float32)  # noqa: E731
    checkpoint.save_npz(path, {
        "world_config": {"task": "pogema-mapf", "observation_radius": RADIUS, "max_steps": cfg.max_steps},
        "rainbow_config": {"algo": "mapf-dagger", "hidden": list(cfg.hidden)}, "obs_size": N_FEATURES,
        "state_dict": {**{f"w{i}": round16(w) for i, w in enumerate(weights)},
                       **{f"b{i}": round16(b) for i, b in enumerate(biases)}},
        "train": {"config": asdict(cfg), "command": "scripts/mapf.sh"}})


def train(cfg: Config, out: Path, k: int, insts: list[dict]) -> None:
    import torch
    torch.set_num_threads(1)
    torch.manual_seed(cfg.torch_seed + k)
    parts = [features_of(out / f"data_{j}.npz", insts) for j in range(k + 1)]
    reps = [1] + [cfg.dagger_weight] * k
    x = torch.from_numpy(np.concatenate([p[0] for p, r in zip(parts, reps) for _ in range(r)]).astype(np.float32))
    y = torch.from_numpy(np.concatenate([p[1] for p, r in zip(parts, reps) for _ in range(r)]))
    net = build_net(cfg)
    if k > 0:  # DAgger rounds go on from the last round's net
        net.load_state_dict(torch.load(out / f"net_{k - 1}.pt"))
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps = cfg.epochs * ((len(y) + cfg.batch - 1) // cfg.batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=steps)
    gen = torch.Generator().manual_seed(cfg.torch_seed + k)
    t0 = time.time()
    for epoch in range(cfg.epochs):
        perm = torch.randperm(len(y), generator=gen)
        total, right = 0.0, 0
        for s in range(0, len(y), cfg.batch):
            idx = perm[s:s + cfg.batch]
            logits = net(x[idx])
            loss = torch.nn.functional.cross_entropy(logits, y[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            total += loss.item() * len(idx)
            right += int((logits.argmax(1) == y[idx]).sum())
        print(f"train {k}: epoch {epoch}: loss {total / len(y):.4f} acc {right / len(y):.4f} "
              f"({len(y)} samples, {time.time() - t0:.0f} s)", flush=True)
    torch.save(net.state_dict(), out / f"net_{k}.pt")
    export(net, out / f"net_{k}.npz", cfg)


# ---- stages -------------------------------------------------------------------------------------------------------
def run_stage(cfg: Config, stage: str, k: int) -> None:
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    target = {"instances": out / "instances.npz", "teacher": out / "data_0.npz", "train": out / f"net_{k}.npz",
              "dagger": out / f"data_{k}.npz", "ship": SHIPPED}[stage]
    if target.exists() and stage != "ship":
        print(f"{stage} {k}: {target} exists, skipped", flush=True)
        return
    t0 = time.time()
    if stage == "instances":
        save_instances(target, {"train": make_instances(cfg, 0, cfg.train_instances),
                                "dagger": make_instances(cfg, 1, cfg.dagger_instances)})
    elif stage == "teacher":
        insts = load_instances(out / "instances.npz")["train"]
        with Pool(cfg.workers) as pool:
            states = [s for r in pool.imap(teacher_states, [(i, x, cfg) for i, x in enumerate(insts)]) for s in r]
        save_states(target, states, solved=len({s[0] for s in states}), of=len(insts))
    elif stage == "train":
        insts = load_instances(out / "instances.npz")
        train(cfg, out, k, insts["train"] if k == 0 else insts["train"] + insts["dagger"])
    elif stage == "dagger":
        insts = load_instances(out / "instances.npz")
        n_train = len(insts["train"])
        jobs = [(i, x, cfg, str(out / f"net_{k - 1}.npz")) for i, x in enumerate(insts["dagger"])]
        with Pool(cfg.workers) as pool:
            results = list(pool.imap(dagger_states, jobs))
        states = [(i + n_train, c, y) for r, _ in results for i, c, y in r]
        solved = sum(ok for _, ok in results)
        save_states(target, states, student_solved=solved, of=len(results))
        print(f"dagger {k}: net_{k - 1} solved {solved}/{len(results)} dagger instances; {len(states)} states",
              flush=True)
    else:
        last = max(int(p.stem.split("_")[1]) for p in out.glob("net_*.npz"))
        shutil.copyfile(out / f"net_{last}.npz", target)
        print(f"ship: {out / f'net_{last}.npz'} -> {target}", flush=True)
    print(f"{stage} {k}: done in {time.time() - t0:.0f} s", flush=True)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("stage", choices=("instances", "teacher", "train", "dagger", "ship"))
    ap.add_argument("k", type=int, nargs="?", default=0, help="the round (train K, dagger K >= 1)")
    ap.add_argument("--out", default=Config.out)
    args = ap.parse_args(argv)
    if args.stage == "dagger" and args.k < 1:
        ap.error("dagger K needs K >= 1 (it plays net_{K-1})")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    cfg = Config(out=args.out)
    print(json.dumps(asdict(cfg)), flush=True)
    run_stage(cfg, args.stage, args.k)


if __name__ == "__main__":
    main()
