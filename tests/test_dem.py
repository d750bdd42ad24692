"""DEM worlds (SPEC §2, paper §4.4) on the real LOLA files of data/dem and on small synthetic heightmaps."""
import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pytest

from lunarfleet.cli import main as cli_main
from worldsim import dem
from worldsim.dem import DemError, Heightmap, SlopeThresholds, Window
from worldsim.maps import FREE, LARGE, SMALL, MapError

DATA = Path(__file__).parent / "data" / "dem"  # copies of the real LOLA files (../shared/data/dem)
JSON = DATA / "shackleton_rim_lola_5m_129.json"
TIF = DATA / "shackleton_rim_lola_5m_129.tif"
LBL = DATA / "LDEM_4.LBL"
SHA256 = {  # from data/dem/README.md
    "LDEM_4.IMG": "972d66d7f330abca62abc21aae270661516c00dd1a881ec102b94df9563656b5",
    "LDEM_4.LBL": "b5a197b4d417e3b5e0e84f8fe15f9a1d2203b8eb5d7213236c0ffbc86e940cc6",
    "shackleton_rim_lola_5m_129.json": "e8cf66cb3a11fcf724f9a7dac8f79229dd34dcdb2fb796ebfa9d405a6392f813",
    "shackleton_rim_lola_5m_129.tif": "47b65c54eed0170f0ec8d90b6446ba094cc116f293c99a25a5ba959d06c84a73",
}
SOUTH_POLE = Window((660, 700), (0, 80))  # LDEM_4 rows for 75.1..84.9 deg S, longitudes 0..20 deg E


@pytest.fixture(scope="module")
def ldem_lbl() -> Path:
    """The real LDEM_4 product: the copy in tests/data (2 MB, so CI needs nothing beside the repo)."""
    return DATA / "LDEM_4.LBL"


@pytest.fixture(scope="module")
def shackleton() -> Heightmap:
    return dem.read_dem(JSON)


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.mark.parametrize("name", sorted(n for n in SHA256 if n != "LDEM_4.IMG"))
def test_copied_files_match_readme_sha256(name):
    assert sha256(DATA / name) == SHA256[name]


def test_ldem_image_matches_readme_sha256(ldem_lbl):
    assert sha256(ldem_lbl.parent / "LDEM_4.IMG") == SHA256["LDEM_4.IMG"]


# ---------------------------------------------------------------- readers

def test_geotiff_and_json_agree(shackleton):
    tif = dem.read_dem(TIF)
    assert tif.shape == shackleton.shape == (129, 129)
    assert tif.cell_size_m == shackleton.cell_size_m == 5.0  # ModelPixelScale vs grid.cell_size_m
    assert tif.col_spacing_m is None
    np.testing.assert_allclose(tif.elevation, shackleton.elevation, atol=1e-4)  # float32 vs 3 decimals
    assert (shackleton.elevation.min(), shackleton.elevation.max()) == (201.106, 735.944)
    assert shackleton.metadata["source"]["product_id"] == "LDEM_875S_5M"
    assert "LDEM_875S_5M" in tif.metadata["description"]


def test_pds3_label_fields_parsed():
    label = dem.parse_pds3_label(LBL.read_text())
    image = label["UNCOMPRESSED_FILE"][0]["IMAGE"][0]
    assert (image["LINES"], image["LINE_SAMPLES"], image["SAMPLE_TYPE"]) == ("720", "1440", "LSB_INTEGER")
    assert image["SCALING_FACTOR"] == "0.5" and label["UNCOMPRESSED_FILE"][0]["^IMAGE"] == '"LDEM_4.IMG"'
    assert label["IMAGE_MAP_PROJECTION"][0]["MAP_SCALE"] == "7580.84 <m/pix>"
    assert label["MISSION_PHASE_NAME"].startswith("{")  # multi-line set value kept whole


def test_pds3_label_without_its_image_says_which_file(tmp_path):
    (tmp_path / "LDEM_4.LBL").write_bytes(LBL.read_bytes())  # the label alone
    with pytest.raises(DemError, match=r"'LDEM_4.IMG' named by \^IMAGE not found"):
        dem.read_dem(tmp_path / "LDEM_4.LBL")


def test_ldem4_reads_heights_scale_and_latitudes(ldem_lbl):
    hm = dem.read_dem(ldem_lbl)
    assert hm.shape == (720, 1440) and hm.cell_size_m == 7580.84
    assert (hm.elevation.min(), hm.elevation.max()) == (-8878.5, 10504.0)  # DN x 0.5, OFFSET not added
    assert hm.metadata["offset"] == 1737400.0 and hm.metadata["row_latitude_deg"] == [89.875, -89.875]
    lat = np.radians(89.875 - np.arange(720) / 4)
    np.testing.assert_allclose(hm.col_spacing_m, 7580.84 * np.cos(lat))
    via_img = dem.read_dem(ldem_lbl.parent / "LDEM_4.IMG")  # finds the detached label beside it
    np.testing.assert_array_equal(via_img.elevation, hm.elevation)


def _label_copy(tmp_path: Path, ldem_lbl: Path, edit, image_bytes: int | None = None) -> Path:
    """The real label, edited, beside (a prefix of) the real image."""
    img = (ldem_lbl.parent / "LDEM_4.IMG").read_bytes()
    (tmp_path / "LDEM_4.IMG").write_bytes(img if image_bytes is None else img[:image_bytes])
    lbl = tmp_path / "LDEM_4.LBL"
    lbl.write_text(edit(ldem_lbl.read_text()))
    return lbl


@pytest.mark.parametrize("edit, message", [
    (lambda t: t.replace("    LINES                 = 720\n", ""), "missing required field LINES"),
    (lambda t: t.replace("SAMPLE_TYPE           = LSB_INTEGER", "SAMPLE_TYPE = VAX_REAL"), "VAX_REAL is not supported"),
    (lambda t: t.replace("LINES                 = 720", "LINES = 721"), r"size mismatch.*2076480 bytes.*2073600"),
    (lambda t: t.replace("FILE_RECORDS              = 720", "FILE_RECORDS = 700"), r"size mismatch.*FILE_RECORDS"),
    (lambda t: t.replace(" MAP_SCALE                    = 7580.84 <m/pix>\n", ""), "no MAP_SCALE"),
])
def test_pds3_label_errors(tmp_path, ldem_lbl, edit, message):
    with pytest.raises(DemError, match=message):
        dem.read_dem(_label_copy(tmp_path, ldem_lbl, edit))


def test_pds3_truncated_image_is_a_size_mismatch(tmp_path, ldem_lbl):
    with pytest.raises(DemError, match=r"size mismatch.*file has 1000000"):
        dem.read_dem(_label_copy(tmp_path, ldem_lbl, lambda t: t, image_bytes=1_000_000))


def test_pds3_km_scale_missing_constant_and_msb(tmp_path):
    dn = np.array([[100, 102, 104], [100, -32768, 104], [100, 102, 104]], dtype=">i2")
    (tmp_path / "t.img").write_bytes(dn.tobytes())
    (tmp_path / "t.lbl").write_text(
        'PDS_VERSION_ID = PDS3\nRECORD_BYTES = 6\n^IMAGE = ("T.IMG", 1)\n/* a comment */\n'
        "OBJECT = IMAGE\n LINES = 3\n LINE_SAMPLES = 3\n SAMPLE_TYPE = MSB_INTEGER\n SAMPLE_BITS = 16\n"
        " SCALING_FACTOR = 2.0\n MISSING_CONSTANT = -32768\nEND_OBJECT = IMAGE\n"
        "OBJECT = IMAGE_MAP_PROJECTION\n MAP_SCALE = 0.02 <KM/PIXEL>\nEND_OBJECT = IMAGE_MAP_PROJECTION\nEND\n")
    hm = dem.read_dem(tmp_path / "t.lbl")
    assert hm.cell_size_m == 20.0 and hm.col_spacing_m is None
    assert hm.elevation[0].tolist() == [200.0, 204.0, 208.0] and math.isnan(hm.elevation[1, 1])
    with pytest.raises(DemError, match=r"1 NaN \(no-data\) cells of 9.*rows 1..1, cols 1..1"):
        dem.dem_world(hm, None, 1)


def test_npy_with_cell_size_gives_the_plane_slope(tmp_path):
    cell = 2.0
    plane = np.tan(np.radians(15.0)) * cell * np.arange(30)[None, :] * np.ones((30, 1))
    np.save(tmp_path / "plane.npy", plane)
    hm = dem.read_dem(tmp_path / "plane.npy", cell_size_m=cell)
    np.testing.assert_allclose(dem.slope_degrees(hm), 15.0)  # edges too (one-sided differences)
    grid, _ = dem.planning_grid(hm, (10, 10))
    assert (grid == SMALL).all()  # 10 < 15 <= 20
    coarse = dem.read_dem(tmp_path / "plane.npy", cell_size_m=cell * 3)  # same heights, wider cells: gentler
    assert (dem.planning_grid(coarse, (10, 10))[0] == FREE).all()
    with pytest.raises(DemError, match="carries no cell size"):
        dem.read_dem(tmp_path / "plane.npy")


def test_slope_uses_per_row_column_spacing():
    z = np.arange(4.0)[None, :] * np.ones((3, 1))  # 1 m per column
    hm = Heightmap(z, 100.0, "t", col_spacing_m=np.array([1.0, 2.0, 4.0]))
    np.testing.assert_allclose(dem.slope_degrees(hm)[:, 1], np.degrees(np.arctan([1.0, 0.5, 0.25])))


@pytest.mark.parametrize("name, content, message", [
    ("absent.tif", None, "no such file"),
    ("broken.tif", b"this is not a tiff at all", "unreadable GeoTIFF"),
    ("broken.npy", b"\x93NUMPY garbage", "unreadable .npy"),
    ("broken.json", b"{not json", "unreadable JSON"),
    ("nolist.json", b'{"grid": {"cell_size_m": 5}}', "needs an 'elevations_m'"),
    ("noscale.img", b"\x00" * 64, "not a PDS3 label"),
    ("dem.xyz", b"1 2 3", "unknown DEM format '.xyz'"),
])
def test_unreadable_files_raise_dem_error(tmp_path, name, content, message):
    path = tmp_path / name
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(DemError, match=message):
        dem.read_dem(path, cell_size_m=1.0 if name.endswith(".npy") else None)


def test_json_declared_size_mismatch(tmp_path):
    (tmp_path / "t.json").write_text(json.dumps({"grid": {"rows": 3, "cols": 3, "cell_size_m": 5},
                                                 "elevations_m": [[0, 0, 0], [0, 0, 0]]}))
    with pytest.raises(DemError, match="grid says 3x3 but elevations_m is 2x3"):
        dem.read_dem(tmp_path / "t.json")


# ---------------------------------------------------------------- holes, windows, thresholds

def _holey(tmp_path: Path) -> Path:
    z = np.zeros((12, 12))
    z[3:5, 6:9] = np.nan
    np.save(tmp_path / "holey.npy", z)
    return tmp_path / "holey.npy"


def test_nan_holes_refused_by_default_with_count_and_place(tmp_path):
    with pytest.raises(DemError, match=r"6 NaN \(no-data\) cells of 144 \(4.2%\) in rows 3..4, cols 6..8; "
                                       r"first at \(3, 6\).*fill='nearest'"):
        dem.dem_world(_holey(tmp_path), (6, 6), cell_size_m=1.0)


@pytest.mark.parametrize("fill", ["nearest", "mean"])
def test_nan_holes_filled_on_request(tmp_path, fill):
    hm = dem.fill_holes(dem.read_dem(_holey(tmp_path), cell_size_m=1.0), fill)
    assert np.array_equal(hm.elevation, np.zeros((12, 12))) and hm.metadata["filled_holes"]["cells"] == 6
    assert dem.dem_world(_holey(tmp_path), (6, 6), cell_size_m=1.0, fill=fill).unreachable() == []


def test_nearest_fill_grows_from_the_edge():
    z = np.array([[0.0, np.nan, np.nan, np.nan, 8.0]] * 3)
    filled = dem.fill_holes(Heightmap(z, 1.0, "t"), "nearest").elevation
    assert filled[1, 1] == 0.0 and filled[1, 3] == 8.0 and 0.0 < filled[1, 2] < 8.0


def test_window_in_cells_and_fractions(shackleton):
    a = Window((10, 50), (20, 30)).apply(shackleton)
    b = Window((0.5, 1.0), (0.0, 0.25), fraction=True).apply(shackleton)
    assert a.shape == (40, 10) and a.metadata["window"] == {"rows": [10, 50], "cols": [20, 30]}
    np.testing.assert_array_equal(a.elevation, shackleton.elevation[10:50, 20:30])
    assert b.metadata["window"] == {"rows": [64, 129], "cols": [0, 33]}  # floor start, ceil stop
    nested = Window((0, 5), (1, 4)).apply(a)
    assert nested.metadata["window"] == {"rows": [10, 15], "cols": [21, 24]}
    with pytest.raises(DemError, match="0 <= start < stop <= 129"):
        Window((100, 200), (0, 10)).apply(shackleton)


@pytest.mark.parametrize("small, large", [(20, 20), (25, 20), (0, 20), (10, 90), (-5, 10), (10, float("nan"))])
def test_bad_thresholds_refused(small, large):
    with pytest.raises(DemError, match="_deg"):
        SlopeThresholds(small, large)


def test_classes_at_the_thresholds():
    th = SlopeThresholds(10, 20)
    assert th.classify(np.array([0.0, 10.0, 10.5, 20.0, 20.5])).tolist() == [FREE, FREE, SMALL, SMALL, LARGE]


def test_max_pool_is_conservative_and_works_both_ways():
    a = np.zeros((9, 9))
    a[4, 4] = 30.0  # one steep native cell
    pooled = dem.max_pool(a, (3, 3))
    assert pooled[1, 1] == 30.0 and (np.delete(pooled.ravel(), 4) == 0).all()
    uneven = dem.max_pool(a, (4, 4))  # 9/4 cells per block: the centre cell touches four blocks
    assert (uneven[1:3, 1:3] == 30.0).all() and uneven.sum() == 120.0
    up = dem.max_pool(np.arange(4.0).reshape(2, 2), (4, 6))
    assert up.shape == (4, 6) and up[0, 0] == 0.0 and up[3, 5] == 3.0


# ---------------------------------------------------------------- Shackleton: the done-when criteria

def test_shackleton_mostly_impassable_in_small_pockets(shackleton):
    grid, slope = dem.planning_grid(shackleton, None)  # native 5 m cells
    assert 32.0 < slope.mean() < 34.0 and 0.88 < (slope > 25).mean() < 0.90  # README: ~33 deg, 89% above 25
    passable = grid != LARGE
    assert 0.035 < passable.mean() < 0.045  # measured 3.91%: 650 of 16641 cells at or under 20 deg
    _, sizes = dem.traversable_regions(grid)
    assert sizes.sum() == passable.sum() == 650
    assert sizes.max() == 34 and len(sizes) == 176  # measured: 176 pockets, the biggest 34 cells


def test_shackleton_at_planning_scale_says_no_route(shackleton):
    with pytest.raises(DemError, match=r"no traversable ground: all 400 planning cells are large obstacles"):
        dem.dem_world(shackleton, (20, 20))


def test_mine_and_blender_in_different_pockets_is_unreachable(shackleton):
    grid, _ = dem.planning_grid(shackleton, None)
    regions, sizes = dem.traversable_regions(grid)
    first, second = np.argsort(sizes)[::-1][:2]
    blender = tuple(int(v) for v in np.argwhere(regions == first)[0])
    mine = tuple(int(v) for v in np.argwhere(regions == second)[0])
    with pytest.raises(MapError) as err:
        dem.dem_world(shackleton, None, 1, blender=blender, mines=[mine])
    msg = str(err.value)
    assert f"cannot reach its mine at {mine}" in msg
    assert f"blender {blender} is in a traversable region of 34 cells" in msg
    assert f"mine 0 {mine} is in another region of {sizes[second]} cells" in msg


def test_cell_on_steep_ground_is_refused_with_its_slope(shackleton):
    with pytest.raises(MapError, match=r"blender at \(0, 0\) is on a large obstacle \(worst slope \d+\.\d deg\)"):
        dem.dem_world(shackleton, (20, 20), thresholds=SlopeThresholds(large_deg=35), blender=(0, 0))


def test_shackleton_relaxed_to_35_deg_is_solvable_and_deterministic(shackleton):
    relaxed = SlopeThresholds(large_deg=35)
    m = dem.dem_world(shackleton, (20, 20), 2, relaxed, seed=3)
    assert m.unreachable() == [] and m.shape == (20, 20)
    assert 0.05 < (m.grid != LARGE).mean() < 0.08  # measured 6.25%: conservative pooling keeps little
    assert m.hash() == dem.dem_world(dem.read_dem(TIF), (20, 20), 2, relaxed, seed=3).hash()  # tif == json
    finer = dem.dem_world(shackleton, (43, 43), 2, relaxed, seed=3)  # 15 m cells: 3x3 native per cell
    assert finer.unreachable() == [] and 0.30 < (finer.grid != LARGE).mean() < 0.34  # measured 32.0%


def test_ldem4_south_pole_window_gives_a_solvable_world(ldem_lbl):
    m = dem.dem_world(ldem_lbl, (20, 20), 2, window=SOUTH_POLE, seed=1)
    assert m.unreachable() == [] and m.name == "dem:LDEM_4.LBL"
    frac = np.bincount(m.grid.ravel(), minlength=3) / m.grid.size
    assert frac.tolist() == [0.425, 0.4, 0.175]  # measured: 7.6 km cells understate rover-scale slopes
    assert m.hash() == dem.dem_world(ldem_lbl, (20, 20), 2, window=SOUTH_POLE, seed=1).hash()
    assert m.hash() != dem.dem_world(ldem_lbl, (20, 20), 2, window=SOUTH_POLE, seed=2).hash()
    assert dem.dem_world(ldem_lbl, (20, 20), 2, window=Window((0.9, 1.0), (0.0, 0.25), True)).unreachable() == []


# ---------------------------------------------------------------- placement

def _plateau() -> Heightmap:
    """A flat disc of radius 3 around (15, 5) in a 24x24 funnel whose walls slope 16.7 deg (SMALL)."""
    rr, cc = np.mgrid[0:24, 0:24]
    return Heightmap(0.3 * np.maximum(0.0, np.hypot(rr - 15, cc - 5) - 3.0), 1.0, "plateau")


def test_auto_blender_on_the_flattest_zone():
    grid, worst = dem.planning_grid(_plateau(), None)
    m = dem.place_world(grid, worst, 2, seed=0)
    r, c = m.blender
    assert abs(r - 15) <= 1 and abs(c - 5) <= 1  # a zone wholly on the flat disc
    assert worst[r - 1: r + 2, c - 1: c + 2].max() == 0.0
    cells = np.concatenate([m.starts, m.mines])
    assert len({tuple(p) for p in cells}) == 4 and all(m.grid[tuple(p)] == FREE for p in cells)


def test_given_cells_are_kept_and_the_rest_placed():
    hm = _plateau()
    m = dem.dem_world(hm, None, 2, blender=(15, 5), mines=[(0, 0), (23, 23)], seed=4)
    assert tuple(m.blender) == (15, 5) and m.mines.tolist() == [[0, 0], [23, 23]]
    assert m.unreachable() == []
    with pytest.raises(DemError, match="mines: got 1 cells for n_rovers=2"):
        dem.dem_world(hm, None, 2, mines=[(0, 0)])
    with pytest.raises(MapError, match=r"start 0 at \(30, 0\) is off the 24x24 planning grid"):
        dem.dem_world(hm, None, 2, starts=[(30, 0), (0, 0)])


def test_no_place_for_the_blender():
    grid = np.full((10, 10), LARGE, dtype=np.int8)
    grid[2, 2:4] = FREE  # a pocket of two cells: too small for a blender, 2 mines and 2 starts
    with pytest.raises(DemError, match="no place for the blender.*largest traversable region has 2 cells"):
        dem.place_world(grid, np.zeros((10, 10)), 2)


# ---------------------------------------------------------------- CLI

def test_cli_prints_fractions_and_the_map_hash(capsys, shackleton):
    assert cli_main(["dem", str(JSON), "--grid", "20x20", "--large-deg", "35", "--seed", "3", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["fraction_free"] + out["fraction_small"] + out["fraction_large"] == pytest.approx(1.0)
    assert out["fraction_large"] == 0.9375
    want = dem.dem_world(shackleton, (20, 20), 2, SlopeThresholds(large_deg=35), seed=3)
    assert out["map_hash"] == want.hash()
    assert cli_main(["dem", str(JSON)]) == 1
    assert "no traversable ground" in capsys.readouterr().out


def test_cli_draws_the_world(tmp_path, capsys):
    pytest.importorskip("worldsim.render", reason="worldsim.render (pictures) not available")
    png = tmp_path / "dem.png"
    assert cli_main(["dem", str(TIF), "--large-deg", "35", "--png", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f"png: {png}" in capsys.readouterr().out
