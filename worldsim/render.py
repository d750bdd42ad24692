"""Pictures of a map and the rovers' paths (paper Fig. 17 style) and a terminal view.

Figures are built on matplotlib's Agg canvas directly (no pyplot), so drawing
needs no screen, keeps no global figure state and is safe in worker processes.
Coordinates are (row, col) with row 0 at the top, as everywhere in worldsim.
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import ListedColormap, to_hex, to_rgba
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Rectangle

from .maps import LARGE, SMALL, Map

TERRAIN_COLOURS = ("#ffffff", "#cfcfcf", "#4a4a4a")  # free, small obstacle (light), large obstacle (dark)
ZONE_COLOUR = "#ffd84d"
# Distinct from the terrain greys; more rovers than this take evenly spaced hues.
ROVER_COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf", "#e377c2", "#bcbd22")
MAX_LEGEND_ROVERS = 10  # beyond this a legend line per rover is noise
TRIANGLE = {(-1, 0): "^", (1, 0): "v", (0, -1): "<", (0, 1): ">"}  # screen direction of a move (row 0 on top)

Trajectory = Sequence[np.ndarray]  # one (N, 2) array of positions per decision, plus the start


def rover_colours(n: int) -> list[str]:
    """One colour per rover, the same in every picture of a fleet."""
    if n <= len(ROVER_COLOURS):
        return list(ROVER_COLOURS[:n])
    from matplotlib import colormaps

    hsv = colormaps["hsv"]
    return [to_hex(hsv(i / n)) for i in range(n)]


def _rover_path(trajectory: Trajectory, i: int) -> np.ndarray:
    """Rover i's cells in order, with repeats (its waits and the others' turns) dropped."""
    p = np.asarray([t[i] for t in trajectory], dtype=np.float64).reshape(-1, 2)
    keep = np.ones(len(p), dtype=bool)
    keep[1:] = np.any(p[1:] != p[:-1], axis=1)
    return p[keep]


def _draw_paths(ax, trajectory: Trajectory, colours: list[str], offsets: np.ndarray, dashed: bool,
                arrow_every: int, k: float) -> None:
    linestyle, end_marker = ("--", "D") if dashed else ("-", "o")
    for i, colour in enumerate(colours):
        path = _rover_path(trajectory, i)
        xy = path[:, ::-1] + offsets[i]  # (row, col) -> (x, y) = (col, row), shifted so shared cells stay visible
        ax.plot(xy[:, 0], xy[:, 1], linestyle, color=colour, lw=2.0 * k, alpha=0.9, zorder=4, solid_capstyle="round")
        steps = np.diff(path, axis=0)
        for j in range(0, len(steps), arrow_every):
            d = np.zeros(2, dtype=int)
            axis = int(np.argmax(np.abs(steps[j])))
            d[axis] = int(np.sign(steps[j][axis]))
            mx, my = (xy[j] + xy[j + 1]) / 2
            ax.plot(mx, my, TRIANGLE[(d[0], d[1])], ms=6 * k, color=colour, mec="black" if not dashed else colour,
                    mew=0.5, mfc=colour if not dashed else "white", zorder=5)
        if not dashed:
            ax.plot(*path[0, ::-1], "o", ms=11 * k, color=colour, mec="black", mew=1.0, zorder=6)
        ax.plot(*xy[-1], end_marker, ms=12 * k, mfc="none", mec=colour, mew=2.2 * k, zorder=6)


def figure(world_map: Map, trajectory: Trajectory | None = None, title: str = "", *,
           compare: Trajectory | None = None, label: str = "", compare_label: str = "compare",
           arrow_every: int = 2, cell_inches: float = 0.32, dpi: int = 120) -> Figure:
    """The map, and each rover's path if given: solid `trajectory`, dashed `compare` (e.g. RL vs A*).

    Starts are filled circles, final positions hollow circles (diamonds for `compare`),
    triangles every `arrow_every` moves show the direction of travel; with `compare`, the
    legend names the two sets `label` and `compare_label`. Each rover's line is shifted
    a little so paths that share cells stay visible.
    """
    if arrow_every < 1:
        raise ValueError(f"arrow_every={arrow_every!r} is invalid: must be an integer >= 1")
    colours = rover_colours(world_map.n_rovers)
    fig, ax, k = _canvas(world_map.shape, cell_inches, dpi)
    _draw_terrain(ax, world_map)
    _draw_sites(ax, world_map, colours, k)
    drawn = _draw_trajectories(ax, world_map, trajectory, compare, colours, arrow_every, k)
    fig.legend(handles=_legend(colours, drawn, compare is not None, label, compare_label), loc="outside right upper",
               fontsize=8, frameon=False)
    ax.set_title(title or world_map.name or (f"seed {world_map.seed}" if world_map.seed is not None else ""))
    return fig


def _canvas(shape: tuple[int, int], cell_inches: float, dpi: int) -> tuple[Figure, Axes, float]:
    """A figure sized to the map (room on the right for the legend), its axes, and the marker scale."""
    h, w = shape
    side = float(np.clip(cell_inches * max(h, w), 5.0, 12.0))
    fig = Figure(figsize=(side * w / max(h, w) + 2.1, side * h / max(h, w) + 0.5), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    k = min(1.0, side * 72 / max(h, w) / 23)  # marker scale: 1 at the paper's 20x20, smaller on finer grids
    return fig, fig.add_subplot(), k


def _draw_terrain(ax: Axes, world_map: Map) -> None:
    """The terrain classes, cell lines and (row, col) axes."""
    h, w = world_map.shape
    ax.imshow(world_map.grid, cmap=ListedColormap(TERRAIN_COLOURS), vmin=0, vmax=2, interpolation="nearest",
              zorder=0)
    if max(h, w) <= 64:  # cell lines; on bigger grids they would hide the terrain
        ax.set_xticks(np.arange(-0.5, w, 1.0), minor=True)
        ax.set_yticks(np.arange(-0.5, h, 1.0), minor=True)
        ax.grid(which="minor", color="#9a9a9a", lw=0.4, zorder=1)
        ax.tick_params(which="minor", length=0)
    step = max(1, 5 * round(max(h, w) / 20))
    ax.set_xticks(range(0, w, step))
    ax.set_yticks(range(0, h, step))
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_xlabel("col")
    ax.set_ylabel("row")


def _draw_sites(ax: Axes, world_map: Map, colours: list[str], k: float) -> None:
    """The mixing zone, the blender and each rover's mine."""
    h, w = world_map.shape
    zr = world_map.zone_radius
    br, bc = (int(x) for x in world_map.blender)
    tint = np.zeros((h, w, 4))
    tint[world_map.zone_mask() & (world_map.grid != LARGE)] = to_rgba(ZONE_COLOUR, 0.4)  # large cells stay dark
    ax.imshow(tint, interpolation="nearest", zorder=2)
    ax.add_patch(Rectangle((bc - zr - 0.5, br - zr - 0.5), 2 * zr + 1, 2 * zr + 1, fill=False, edgecolor="black",
                           lw=2.0, ls="--", zorder=3))
    ax.plot(bc, br, "*", ms=18 * k, color="black", mec="white", mew=0.8, zorder=7)
    label_size = max(4.0, 8 * k)
    for i, (mr, mc) in enumerate(world_map.mines):
        ax.plot(mc, mr, "s", ms=12 * k, color=colours[i], mec="black", mew=1.2, zorder=7)
        ax.annotate(f"M{i}", (mc, mr), xytext=(0, 7 * k), textcoords="offset points", ha="center", va="bottom",
                    fontsize=label_size, fontweight="bold", color=colours[i], zorder=8,
                    bbox=dict(boxstyle="round,pad=0.1", fc="white", ec="none", alpha=0.8))


def _draw_trajectories(ax: Axes, world_map: Map, trajectory: Trajectory | None, compare: Trajectory | None,
                       colours: list[str], arrow_every: int, k: float) -> bool:
    """`compare` dashed, then `trajectory` solid, or the starts alone; whether `trajectory` was drawn."""
    n = world_map.n_rovers
    spread = min(0.3, 0.08 * n)
    offsets = np.zeros((n, 2)) if n == 1 else np.repeat(np.linspace(-spread / 2, spread / 2, n)[:, None], 2, axis=1)
    if compare is not None and len(compare):
        _draw_paths(ax, compare, colours, offsets * np.array([1.0, -1.0]) + np.array([0.1, -0.1]), True, arrow_every, k)
    drawn = trajectory is not None and len(trajectory) > 0
    if drawn:
        _draw_paths(ax, trajectory, colours, offsets, False, arrow_every, k)
    else:  # the map alone (e.g. `lunarfleet dem --png`): still every rover's start, as the legend says
        for i, (sr, sc) in enumerate(world_map.starts):
            ax.plot(sc, sr, "o", ms=9 * k, color=colours[i], mec="black", mew=1.0, zorder=7)
    return drawn


def _legend(colours: list[str], drawn: bool, compared: bool, label: str, compare_label: str) -> list:
    """The legend's entries: a line per rover (up to MAX_LEGEND_ROVERS), the two path sets, the markers drawn."""
    handles: list = []
    if len(colours) <= MAX_LEGEND_ROVERS:
        handles += [Line2D([], [], color=c, lw=2.5, label=f"rover {i}") for i, c in enumerate(colours)]
    if compared:
        handles += [Line2D([], [], color="black", lw=2, ls="-", label=label or "trajectory"),
                    Line2D([], [], color="black", lw=2, ls="--", label=compare_label)]
    handles.append(Line2D([], [], ls="", marker="o", ms=9, color="#888888", mec="black", label="start"))
    if drawn:
        handles.append(Line2D([], [], ls="", marker="o", ms=9, mfc="none", mec="#444444", mew=2, label="final position"))
    if compared:
        handles.append(Line2D([], [], ls="", marker="D", ms=8, mfc="none", mec="#444444", mew=2,
                              label=f"final ({compare_label})"))
    if drawn:
        handles.append(Line2D([], [], ls="", marker=">", ms=7, color="#888888", mec="black", mew=0.5, label="direction"))
    return handles + [
        Line2D([], [], ls="", marker="s", ms=9, color="#888888", mec="black", label="mine (of rover i)"),
        Line2D([], [], ls="", marker="*", ms=13, color="black", label="blender"),
        Patch(facecolor=ZONE_COLOUR, alpha=0.6, edgecolor="black", ls="--", label="mixing zone"),
        Patch(facecolor=TERRAIN_COLOURS[SMALL], edgecolor="#9a9a9a", label="small obstacle"),
        Patch(facecolor=TERRAIN_COLOURS[LARGE], edgecolor="#9a9a9a", label="large obstacle"),
    ]


def save_png(world_map: Map, trajectory: Trajectory | None, path: str | Path, title: str = "", **kwargs) -> Path:
    """Write `figure(world_map, trajectory, title, **kwargs)` as a PNG; returns the path."""
    path = Path(path)
    figure(world_map, trajectory, title, **kwargs).savefig(path, format="png")
    return path


def rgb_array(world_map: Map, trajectory: Trajectory | None = None, title: str = "", **kwargs) -> np.ndarray:
    """The same picture as an (H, W, 3) uint8 array (Gymnasium/PettingZoo `rgb_array` rendering)."""
    fig = figure(world_map, trajectory, title, **kwargs)
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()


FREE_CHAR, SMALL_CHAR, LARGE_CHAR = ".", "s", "#"
ZONE_FREE_CHAR, ZONE_SMALL_CHAR, BLENDER_CHAR = "+", "S", "B"
ROVER_CHARS = "0123456789"  # rover 10 and up: '@'
MINE_CHARS = "abcdefghijklmnopqrstuvwxyz"  # mine 26 and up: '*'


def ascii(world_map: Map, positions: np.ndarray, carrying: np.ndarray | None = None) -> str:
    """A terminal view: one row per map row, cells separated by spaces, then a key and each rover's state.

    '.' free, 's' small, '#' large; in the mixing zone '+' free and 'S' small; 'B' the
    blender; 'a', 'b', .. the mine of rover 0, 1, ..; '0', '1', .. the rovers (on top).
    """
    grid = world_map.grid
    cells = np.full(grid.shape, FREE_CHAR, dtype="<U1")
    cells[grid == SMALL] = SMALL_CHAR
    zone = world_map.zone_mask()
    cells[zone & (grid != SMALL)] = ZONE_FREE_CHAR
    cells[zone & (grid == SMALL)] = ZONE_SMALL_CHAR
    cells[grid == LARGE] = LARGE_CHAR
    cells[tuple(world_map.blender)] = BLENDER_CHAR
    for i, (r, c) in enumerate(world_map.mines):
        cells[r, c] = MINE_CHARS[i] if i < len(MINE_CHARS) else "*"
    positions = np.asarray(positions).reshape(-1, 2)
    for i, (r, c) in enumerate(positions):
        cells[r, c] = ROVER_CHARS[i] if i < len(ROVER_CHARS) else "@"
    lines = [" ".join(row) for row in cells]
    lines.append(f"key: {FREE_CHAR} free  {SMALL_CHAR} small  {LARGE_CHAR} large  {ZONE_FREE_CHAR}/{ZONE_SMALL_CHAR} "
                 f"mixing zone free/small  {BLENDER_CHAR} blender  a,b.. mines  0,1.. rovers")
    for i, (r, c) in enumerate(positions):
        state = "" if carrying is None else ("  carrying" if carrying[i] else "  empty")
        lines.append(f"rover {i}: ({int(r)}, {int(c)}){state}")
    return "\n".join(lines)
