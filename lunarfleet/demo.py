"""`lunarfleet world-demo`: one map, the built-in full-map controller, a PNG and the metrics."""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from radio.cli_types import non_negative_int
from worldsim.config import PRESETS, preset
from worldsim.engine import World


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("world-demo", help="generate a map, drive it with the built-in BFS controller, "
                                          "write a PNG of the paths and print the metrics",
                       description=__doc__)
    p.add_argument("--preset", default="paper", choices=sorted(PRESETS), help="the world (worldsim/config.py)")
    p.add_argument("--seed", type=non_negative_int, default=1000, help="map seed (default 1000: the first validation map)")
    p.add_argument("--png", type=Path, default=Path("out/world_demo.png"), help="where to write the picture")
    p.add_argument("--ascii", action="store_true", help="also print the final state as ASCII art")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON only")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from policies.planners.bfs import GreedyBFSPolicy
    from worldsim import render  # here, not at the top: every lunarfleet command imports this module

    cfg = preset(args.preset)
    world = World.from_seed(cfg, args.seed)
    policy = GreedyBFSPolicy()
    policy.reset(cfg, world.map, args.seed)
    t0 = time.perf_counter()
    while not world.done:
        world.step(policy.act(world.observe()))
    wall_ms = (time.perf_counter() - t0) * 1e3
    out = {"preset": args.preset, "seed": args.seed, "map_hash": world.map.hash(), "wall_ms": round(wall_ms, 2),
           **world.metrics.to_dict()}
    args.png.parent.mkdir(parents=True, exist_ok=True)
    render.save_png(world.map, world.trajectory, args.png, title=f"{args.preset} seed {args.seed}")
    out["png"] = str(args.png)
    if args.ascii and not args.json:
        print(render.ascii(world.map, world.positions))
    print(json.dumps(out) if args.json else "\n".join(f"{k:>16}: {v}" for k, v in out.items()))
    return 0
