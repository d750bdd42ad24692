"""The privileged teacher alone (policies/planners/teacher.py, full map) on a map suite, JSON out: how its step
costs were chosen, on the selection suite only (seeds 2000-2199).

    .venv/bin/python scripts/teacher_suite.py --preset paper --small-cost 0.5 --near-cost 0.35
"""
from __future__ import annotations

import argparse
import json

import numpy as np

from policies.planners.teacher import Teacher, TeacherCosts
from worldsim.batch import BatchWorld, MapPool, episode_metrics
from worldsim.config import SELECTION_SEEDS, preset


def play(preset_name: str, seeds: list[int], costs: TeacherCosts) -> dict:
    """Every map once, batched; means over the successful episodes."""
    pool = MapPool.generate(preset(preset_name), seeds)
    teacher, world = Teacher(pool, costs), BatchWorld(pool, len(seeds), schedule=list(range(len(seeds))))
    done: dict = {}
    while len(done) < len(seeds):
        _, _, _, info = world.step(teacher.actions(world))
        for e, m in zip(info["env_ids"], episode_metrics(info["metrics"])):
            done.setdefault(int(e), m)
    ok = [m for m in done.values() if m.success]
    mean = lambda k: float(np.mean([getattr(m, k) for m in ok])) if ok else float("nan")
    return {"preset": preset_name, "maps": len(seeds), "costs": vars(costs), "success": len(ok) / len(seeds),
            **{k: mean(k) for k in ("path_length", "small_crossings", "near_large", "waits")}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--maps", type=int, default=200, help="selection maps (from seed 2000)")
    ap.add_argument("--small-cost", type=float, default=TeacherCosts.small_cost)
    ap.add_argument("--near-cost", type=float, default=TeacherCosts.near_cost)
    a = ap.parse_args()
    seeds = list(SELECTION_SEEDS)[: a.maps]
    print(json.dumps(play(a.preset, seeds, TeacherCosts(small_cost=a.small_cost, near_cost=a.near_cost)), indent=1))


if __name__ == "__main__":
    main()
