"""Pictures and the terminal view: the PNG is a real picture, the ASCII view puts each symbol on its cell."""
from __future__ import annotations

import struct

import numpy as np
import pytest
from matplotlib.image import imread

from worldsim import World, preset, render
from worldsim.maps import from_arrays
from policies.planners.bfs import GreedyBFSPolicy

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

# 5 x 6; blender (2, 2), zone rows 1-3 x cols 1-3, holding a large (1, 1), (3, 3) and a small (1, 3)
GRID = [[0, 0, 1, 0, 0, 0],
        [0, 2, 0, 1, 1, 0],
        [0, 0, 0, 0, 0, 0],
        [1, 0, 0, 2, 0, 0],
        [0, 0, 0, 0, 0, 0]]
STARTS, MINES, BLENDER = [(0, 0), (4, 5)], [(0, 4), (4, 0)], (2, 2)
EXPECTED = ["0 . s . a .",
            ". # + S s .",
            ". + B + . .",
            "s + + # . .",
            "b . . . . 1"]


@pytest.fixture
def hand_map():
    return from_arrays(np.array(GRID), STARTS, MINES, BLENDER, name="hand-made")


def png_size(path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE and data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def test_ascii_symbols_on_their_cells(hand_map):
    lines = render.ascii(hand_map, hand_map.starts).splitlines()
    assert lines[:5] == EXPECTED
    assert lines[-2:] == ["rover 0: (0, 0)", "rover 1: (4, 5)"]


def test_ascii_rover_on_top_and_carrying(hand_map):
    lines = render.ascii(hand_map, np.array([(0, 4), (2, 1)]), carrying=np.array([True, False])).splitlines()
    assert lines[0] == ". . s . 0 ."  # rover 0 stands on its mine
    assert lines[2] == ". 1 B + . ."  # rover 1 in the zone
    assert lines[-2:] == ["rover 0: (0, 4)  carrying", "rover 1: (2, 1)  empty"]


def test_png_of_an_episode(tmp_path):
    cfg = preset("paper")
    world = World.from_seed(cfg, 1000)
    policy = GreedyBFSPolicy()
    policy.reset(cfg, world.map, 0)
    while not world.done:
        world.step(policy.act(world.observe()))
    out = render.save_png(world.map, world.trajectory, tmp_path / "episode.png", title="seed 1000")
    w, h = png_size(out)
    assert 600 <= w <= 3000 and 400 <= h <= 3000
    assert out.stat().st_size > 20_000  # a drawn map, not an empty canvas
    pixels = imread(out)
    assert pixels.shape[:2] == (h, w)
    assert len(np.unique(pixels.reshape(-1, pixels.shape[-1]), axis=0)) > 50  # terrain, paths, legend


def test_png_with_comparison_and_rgb_array(tmp_path, hand_map):
    solid = [np.array(STARTS), np.array([(0, 1), (4, 5)]), np.array([(0, 1), (3, 5)])]
    dashed = [np.array(STARTS), np.array([(1, 0), (4, 5)]), np.array([(1, 0), (4, 4)])]
    out = render.save_png(hand_map, solid, tmp_path / "cmp.png", compare=dashed, label="RL", compare_label="A*")
    w, h = png_size(out)
    assert w > h > 200
    rgb = render.rgb_array(hand_map, solid, compare=dashed)
    assert rgb.dtype == np.uint8 and rgb.ndim == 3 and rgb.shape[2] == 3


def test_map_only_and_bad_arrow_spacing(tmp_path, hand_map):
    assert png_size(render.save_png(hand_map, None, tmp_path / "map.png"))[0] > 200
    with pytest.raises(ValueError, match="arrow_every"):
        render.figure(hand_map, None, arrow_every=0)


def test_map_only_picture_draws_what_its_legend_lists(hand_map):
    """`dem --png` draws a map without a trajectory: the starts it lists are there, at their cells, and the
    legend names nothing that is not drawn (no final positions, no direction marks)."""
    fig = render.figure(hand_map, None)
    ax = fig.axes[0]
    circles = {(float(ln.get_ydata()[0]), float(ln.get_xdata()[0])) for ln in ax.lines if ln.get_marker() == "o"}
    assert circles == {(float(r), float(c)) for r, c in STARTS}
    labels = {t.get_text() for t in fig.legends[0].get_texts()}
    assert "start" in labels and "final position" not in labels and "direction" not in labels
    with_path = render.figure(hand_map, [np.array(STARTS), np.array([(0, 1), (4, 5)])])
    assert "final position" in {t.get_text() for t in with_path.legends[0].get_texts()}
