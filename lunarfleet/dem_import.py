"""`lunarfleet dem`: import a DEM, classify its slopes on the planning grid, place a world and
print the class fractions and the map hash (or why no world can be built)."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from radio.cli_types import non_negative_int, positive_float, positive_int
from worldsim import dem
from worldsim.maps import FREE, LARGE, SMALL, MapError


def _shape(text: str) -> tuple[int, int] | None:
    if text == "native":
        return None
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not HxW (e.g. 20x20) or 'native'") from None
    return h, w


def _window(text: str) -> dem.Window:
    try:
        rows, cols = (tuple(float(v) for v in part.split(":")) for part in text.split(","))
        fraction = "." in text
        if not fraction:
            rows, cols = tuple(int(v) for v in rows), tuple(int(v) for v in cols)
        return dem.Window(rows, cols, fraction)  # type: ignore[arg-type]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not R0:R1,C0:C1 (cells) or fractions like 0.9:1.0,0:0.25") from None


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("dem", help="import a DEM (GeoTIFF, PDS3 IMG/LBL, .npy, JSON), classify slopes, "
                                   "place a world and print class fractions and the map hash",
                       description=__doc__)
    p.add_argument("file", type=Path, help="the DEM file (.tif, .lbl/.img, .npy, .json)")
    p.add_argument("--grid", type=_shape, default=(20, 20), help="planning grid HxW (default 20x20), or 'native'")
    p.add_argument("--small-deg", type=positive_float, default=10.0, help="slope above this is a small obstacle (default 10)")
    p.add_argument("--large-deg", type=positive_float, default=20.0, help="slope above this is impassable (default 20)")
    p.add_argument("--rovers", type=positive_int, default=2, help="number of rovers (default 2)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="seed for placing mines and starts (default 0)")
    p.add_argument("--cell-size", type=positive_float, help="metres per cell: required for .npy, overrides the file otherwise")
    p.add_argument("--crop", type=_window, help="window R0:R1,C0:C1 in cells, or fractions such as 0.9:1.0,0:0.25")
    p.add_argument("--fill", choices=dem.FILL_METHODS, help="fill NaN holes instead of refusing them")
    p.add_argument("--png", type=Path, help="also draw the world to this PNG")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    out: dict = {"file": str(args.file)}
    try:
        hm = dem.read_dem(args.file, cell_size_m=args.cell_size)
        out.update(native_shape=list(hm.shape), cell_size_m=hm.cell_size_m)
        if args.crop is not None:
            hm = args.crop.apply(hm)
            out["window"] = hm.metadata["window"]
        hm = dem.fill_holes(hm, args.fill)
        th = dem.SlopeThresholds(args.small_deg, args.large_deg)
        grid, worst = dem.planning_grid(hm, args.grid, th)
        _, sizes = dem.traversable_regions(grid)
        out.update(grid=list(grid.shape), small_deg=th.small_deg, large_deg=th.large_deg,
                   **{f"fraction_{k}": round(float((grid == v).mean()), 4)
                      for k, v in (("free", FREE), ("small", SMALL), ("large", LARGE))},
                   largest_region_cells=int(sizes.max()) if len(sizes) else 0)
        m = dem.place_world(grid, worst, args.rovers, seed=args.seed, name=f"dem:{args.file.name}")
        out.update(map_hash=m.hash(), blender=m.blender.tolist(), mines=m.mines.tolist(), starts=m.starts.tolist())
        if args.png is not None:
            from worldsim import render  # matplotlib only when a picture is asked for

            args.png.parent.mkdir(parents=True, exist_ok=True)
            title = f"{args.file.name} {grid.shape[0]}x{grid.shape[1]}, large > {th.large_deg:g} deg"
            out["png"] = str(render.save_png(m, None, args.png, title=title))
        code = 0
    except (dem.DemError, MapError) as e:
        out["error"] = str(e)
        code = 1
    print(json.dumps(out) if args.json else "\n".join(f"{k:>22}: {v}" for k, v in out.items()))
    return code
