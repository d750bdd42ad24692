"""DEM worlds (SPEC §2, paper §4.4): real elevation models turned into planning maps.

Pipeline: read a heightmap (GeoTIFF, PDS3 IMG+LBL, .npy with a stated cell size, or the
JSON window format of data/dem), optionally crop it, refuse or fill NaN holes, compute the
slope of every native cell, pool to the planning grid and classify, then place the blender,
mines and rover starts and build a `Map` through `maps.from_arrays`, which checks solvability.

Resampling is conservative: a planning cell takes the *worst* (maximum) slope of every native
cell it overlaps, so a planning cell is as bad as its worst part. Because the classes are
monotone in slope this is the same as classifying the native cells and max-pooling the classes.
"""
from __future__ import annotations

import json
import math
import numbers
import re
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from .maps import FREE, LARGE, SMALL, Map, MapError, from_arrays

Cell = tuple[int, int]
FORMATS = ("geotiff", "pds3", "npy", "json")
_EXTENSIONS = {".tif": "geotiff", ".tiff": "geotiff", ".img": "pds3", ".lbl": "pds3", ".npy": "npy", ".json": "json"}
FILL_METHODS = ("nearest", "mean")


class DemError(ValueError):
    """A DEM cannot be read or turned into a world; the message says what and where."""


@dataclass(frozen=True, eq=False)
class Heightmap:
    """Elevations in metres on a regular grid; row 0 is the top (north in map products)."""

    elevation: np.ndarray  # (H, W) float64 m; NaN where the product has no data
    cell_size_m: float  # spacing between rows (and columns unless col_spacing_m says otherwise)
    source: str = ""
    metadata: dict[str, Any] = field(default_factory=dict)
    col_spacing_m: np.ndarray | None = None  # (H,) ground spacing between columns of each row, if not square

    def __post_init__(self) -> None:
        z = np.asarray(self.elevation, dtype=np.float64)
        if z.ndim != 2 or min(z.shape) < 2:
            raise DemError(f"{self.source or 'heightmap'}: elevation must be 2-D and at least 2x2, got shape {z.shape}")
        object.__setattr__(self, "elevation", z)
        _check_cell_size(self.cell_size_m, self.source)
        if self.col_spacing_m is not None:
            dx = np.asarray(self.col_spacing_m, dtype=np.float64)
            if dx.shape != (z.shape[0],) or not (np.isfinite(dx) & (dx > 0)).all():
                raise DemError(f"{self.source}: col_spacing_m must hold one positive spacing per row ({z.shape[0]})")
            object.__setattr__(self, "col_spacing_m", dx)

    @property
    def shape(self) -> tuple[int, int]:
        return self.elevation.shape  # type: ignore[return-value]


def _check_cell_size(cell_size_m: Any, source: str) -> None:
    if isinstance(cell_size_m, bool) or not isinstance(cell_size_m, numbers.Real) \
            or not math.isfinite(cell_size_m) or cell_size_m <= 0:
        raise DemError(f"{source or 'heightmap'}: cell_size_m={cell_size_m!r} is invalid: must be a positive number of metres")


# ---------------------------------------------------------------- reading

def read_dem(path: str | Path, *, cell_size_m: float | None = None, fmt: str | None = None) -> Heightmap:
    """Read any supported DEM; the format comes from the extension unless `fmt` names it.

    `cell_size_m` is required for .npy and overrides the file's own cell size elsewhere.
    """
    path = Path(path)
    if fmt is None:
        fmt = _EXTENSIONS.get(path.suffix.lower())
        if fmt is None:
            raise DemError(f"{path}: unknown DEM format {path.suffix!r}: known extensions are {sorted(_EXTENSIONS)}")
    if fmt not in FORMATS:
        raise DemError(f"unknown DEM format {fmt!r}: known formats are {FORMATS}")
    if not path.is_file():
        raise DemError(f"{path}: no such file")
    reader = {"geotiff": read_geotiff, "pds3": read_pds3, "npy": read_npy, "json": read_json}[fmt]
    return reader(path, cell_size_m=cell_size_m)


def read_npy(path: str | Path, *, cell_size_m: float | None = None) -> Heightmap:
    """A bare heightmap in metres: the file carries no cell size, so the caller must state it."""
    path = Path(path)
    if cell_size_m is None:
        raise DemError(f"{path}: a .npy heightmap carries no cell size: pass cell_size_m (metres per cell)")
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise DemError(f"{path}: unreadable .npy file: {e}") from e
    if not np.issubdtype(z.dtype, np.number):
        raise DemError(f"{path}: .npy heightmap must be numeric, got dtype {z.dtype}")
    return Heightmap(z, float(cell_size_m), str(path), {"format": "npy"})


def read_json(path: str | Path, *, cell_size_m: float | None = None) -> Heightmap:
    """The data/dem window format: {"elevations_m": [[...]], "grid": {"cell_size_m", "rows", "cols"}, ...}."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
        z = np.array(doc["elevations_m"], dtype=np.float64)  # null -> NaN
    except (OSError, ValueError, UnicodeDecodeError) as e:
        raise DemError(f"{path}: unreadable JSON heightmap: {e}") from e
    except (KeyError, TypeError) as e:
        raise DemError(f"{path}: JSON heightmap needs an 'elevations_m' list of rows") from e
    grid = doc.get("grid", {})
    declared = (grid.get("rows"), grid.get("cols"))
    if None not in declared and tuple(declared) != z.shape:
        raise DemError(f"{path}: grid says {declared[0]}x{declared[1]} but elevations_m is {z.shape[0]}x{z.shape[1]}")
    size = cell_size_m if cell_size_m is not None else grid.get("cell_size_m", doc.get("cell_size_m"))
    if size is None:
        raise DemError(f"{path}: JSON heightmap has no grid.cell_size_m: pass cell_size_m")
    meta = {"format": "json", **{k: v for k, v in doc.items() if k != "elevations_m"}}
    return Heightmap(z, float(size), str(path), meta)


_GEOKEY_MODEL_TYPE, _GEOKEY_LINEAR_UNITS = 1024, 3076
_LINEAR_UNIT_M = {9001: 1.0, 9036: 1000.0}  # EPSG metre, kilometre


def read_geotiff(path: str | Path, *, cell_size_m: float | None = None) -> Heightmap:
    """Single-band GeoTIFF; cell size from ModelPixelScale (tag 33550) in the model's linear unit."""
    import tifffile

    path = Path(path)
    try:
        with tifffile.TiffFile(path) as tif:
            page = tif.pages[0]
            z = page.asarray()
            tags = {t.code: t.value for t in page.tags.values()}
            description = page.description
    except Exception as e:  # tifffile raises assorted types for damaged files
        raise DemError(f"{path}: unreadable GeoTIFF: {e}") from e
    z = np.squeeze(z)
    if z.ndim != 2:
        raise DemError(f"{path}: GeoTIFF must hold one band, got array shape {z.shape}")
    z = z.astype(np.float64)
    if 42113 in tags:  # GDAL_NODATA
        z[z == float(str(tags[42113]).strip("\x00 "))] = np.nan
    meta: dict[str, Any] = {"format": "geotiff"}
    if description:
        meta["description"] = description
    if 33922 in tags:
        meta["tiepoint"] = list(tags[33922])
    col_spacing = None
    if cell_size_m is None:
        if 33550 not in tags:
            raise DemError(f"{path}: GeoTIFF has no ModelPixelScale tag (33550): pass cell_size_m")
        unit = _geotiff_unit_m(path, tags.get(34735))
        sx, sy = (float(v) * unit for v in tags[33550][:2])
        cell_size_m = sy
        if not math.isclose(sx, sy, rel_tol=1e-9):
            col_spacing = np.full(z.shape[0], sx)
        meta["pixel_scale_m"] = [sx, sy]
    return Heightmap(z, float(cell_size_m), str(path), meta, col_spacing)


def _geotiff_unit_m(path: Path, geokeys: Sequence[int] | None) -> float:
    """Metres per model unit; refuses geographic (degree) models, whose pixel scale is not a length."""
    if geokeys is None:
        return 1.0
    keys = {geokeys[i]: geokeys[i + 3] for i in range(4, len(geokeys) - 3, 4) if geokeys[i + 1] == 0}
    if keys.get(_GEOKEY_MODEL_TYPE) == 2:
        raise DemError(f"{path}: GeoTIFF is in a geographic (degree) model, its pixel scale is not metres: "
                       "pass cell_size_m")
    unit = keys.get(_GEOKEY_LINEAR_UNITS, 9001)
    if unit not in _LINEAR_UNIT_M:
        raise DemError(f"{path}: GeoTIFF linear unit EPSG:{unit} is not supported (metre 9001 or kilometre 9036): "
                       "pass cell_size_m")
    return _LINEAR_UNIT_M[unit]


# ---------------------------------------------------------------- PDS3

_COMMENT = re.compile(r"/\*.*?\*/", re.S)
_STATEMENT = re.compile(r"""\s*(?P<key>\^?[A-Za-z][\w:]*)\s*=\s*
    (?P<value>"[^"]*"|'[^']*'|\{[^}]*\}|\([^)]*\)|[^\r\n]*)""", re.X)
_END = re.compile(r"\s*(END\s*(\Z|[\r\n])|\Z)")  # END statement or end of text
_QUANTITY = re.compile(r"^\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*(?:<\s*([^>]*?)\s*>)?\s*$")
_BASED = re.compile(r"^\s*(\d+)#([0-9A-Fa-f]+)#\s*$")

_SAMPLE_TYPES = {  # PDS3 SAMPLE_TYPE -> numpy byte order + kind
    **dict.fromkeys(("LSB_INTEGER", "PC_INTEGER", "VAX_INTEGER"), "<i"),
    **dict.fromkeys(("MSB_INTEGER", "INTEGER", "SUN_INTEGER", "MAC_INTEGER"), ">i"),
    **dict.fromkeys(("LSB_UNSIGNED_INTEGER", "PC_UNSIGNED_INTEGER", "VAX_UNSIGNED_INTEGER"), "<u"),
    **dict.fromkeys(("MSB_UNSIGNED_INTEGER", "UNSIGNED_INTEGER", "SUN_UNSIGNED_INTEGER", "MAC_UNSIGNED_INTEGER"), ">u"),
    "PC_REAL": "<f",
    **dict.fromkeys(("IEEE_REAL", "REAL", "FLOAT", "SUN_REAL", "MAC_REAL"), ">f"),
}
_CYLINDRICAL = ("SIMPLE CYLINDRICAL", "SIMPLE_CYLINDRICAL", "EQUIRECTANGULAR")


def parse_pds3_label(text: str, source: str = "label") -> dict[str, Any]:
    """PDS3 ODL as nested dicts: `KEY -> raw value text`; each OBJECT block is appended to a list
    under its name. Comments are dropped; parsing stops at END."""
    text = _COMMENT.sub("", text)
    root: dict[str, Any] = {}
    stack = [root]
    pos = 0
    while not _END.match(text, pos):
        m = _STATEMENT.match(text, pos)
        if not m:
            line = text.count("\n", 0, pos) + 1
            raise DemError(f"{source}: cannot parse PDS3 label near line {line}: {text[pos:pos + 40].strip()!r}")
        key, value = m["key"].upper(), m["value"].strip()
        if key == "OBJECT":
            child: dict[str, Any] = {}
            stack[-1].setdefault(value.strip('"').upper(), []).append(child)
            stack.append(child)
        elif key == "END_OBJECT":
            if len(stack) == 1:
                raise DemError(f"{source}: END_OBJECT = {value} without a matching OBJECT")
            stack.pop()
        else:
            stack[-1][key] = value
        pos = m.end()
    return root


def _find_object(node: dict[str, Any], name: str) -> list[dict[str, Any]] | None:
    """The chain of nested objects from `node` down to the first OBJECT called `name`."""
    for key, value in node.items():
        if isinstance(value, list):
            for child in value:
                if key == name:
                    return [node, child]
                sub = _find_object(child, name)
                if sub:
                    return [node, *sub]
    return None


def _lookup(chain: list[dict[str, Any]], key: str) -> str | None:
    """A keyword from the innermost object that defines it (PDS3 pointers live in the file object)."""
    for obj in reversed(chain):
        if key in obj:
            return obj[key]
    return None


def _quantity(raw: str, key: str, source: str) -> tuple[float, str | None]:
    based = _BASED.match(raw)
    if based:
        return float(int(based[2], int(based[1]))), "based"
    m = _QUANTITY.match(raw.strip('"'))
    if not m:
        raise DemError(f"{source}: label field {key} = {raw!r} is not a number")
    return float(m[1]), m[2]


def _required(chain: list[dict[str, Any]], key: str, source: str) -> str:
    raw = _lookup(chain, key)
    if raw is None:
        raise DemError(f"{source}: PDS3 label is missing required field {key}")
    return raw


def read_pds3(path: str | Path, *, cell_size_m: float | None = None) -> Heightmap:
    """PDS3 IMAGE (detached .LBL, or a label attached to the .IMG). Height = DN x SCALING_FACTOR;
    the label's OFFSET is kept in metadata, not added (for LOLA it is the 1737.4 km reference
    radius, and a constant changes no slope). MISSING_CONSTANT samples become NaN."""
    path = Path(path)
    label_path = path if path.suffix.lower() == ".lbl" else _sibling(path, ".lbl")
    if label_path is None:
        label_path = path  # attached label
    try:
        with open(label_path, "rb") as f:
            head = f.read(1 << 20)  # a detached label, or the head of an attached one
    except OSError as e:
        raise DemError(f"{label_path}: unreadable PDS3 label: {e}") from e
    text = head.decode("latin-1")
    if "PDS_VERSION_ID" not in text[:4096]:
        beside = "" if label_path.suffix.lower() == ".lbl" else " and there is no detached .LBL beside it"
        raise DemError(f"{label_path}: not a PDS3 label (no PDS_VERSION_ID){beside}")
    label = parse_pds3_label(text, str(label_path))
    chain = _find_object(label, "IMAGE")
    if chain is None:
        raise DemError(f"{label_path}: PDS3 label has no IMAGE object")
    data_path, offset = _image_pointer(chain, label_path)
    z, raw_info = _read_image(chain, data_path, offset, str(label_path))
    meta: dict[str, Any] = {"format": "pds3", "label": str(label_path), "data": str(data_path), **raw_info}
    for key in ("PRODUCT_ID", "DATA_SET_ID", "TARGET_NAME"):
        if key in label:
            meta[key.lower()] = label[key].strip('"')
    col_spacing = None
    if cell_size_m is None:
        cell_size_m, col_spacing, proj = _map_scale(label, z.shape[0], str(label_path))
        meta.update(proj)
    return Heightmap(z, float(cell_size_m), str(label_path), meta, col_spacing)


def _sibling(path: Path, suffix: str) -> Path | None:
    """`path` with another suffix, matching case-insensitively (PDS archives mix IMG/img)."""
    want = (path.stem + suffix).lower()
    if not path.parent.is_dir():
        return None
    return next((p for p in sorted(path.parent.iterdir()) if p.name.lower() == want), None)


def _image_pointer(chain: list[dict[str, Any]], label_path: Path) -> tuple[Path, int]:
    """(data file, byte offset) from ^IMAGE: "F", ("F", rec), ("F", n <BYTES>), rec or n <BYTES>."""
    src = str(label_path)
    raw = _required(chain, "^IMAGE", src)
    parts = [p.strip() for p in raw.strip("()").split(",")]
    name = parts[0].strip('"\'') if parts[0].startswith(('"', "'")) else None
    where = parts[1] if name is not None and len(parts) > 1 else (parts[0] if name is None else None)
    offset = 0
    if where is not None:
        value, unit = _quantity(where, "^IMAGE", src)
        if unit and unit.upper() == "BYTES":
            offset = int(value) - 1
        else:
            offset = (int(value) - 1) * int(_quantity(_required(chain, "RECORD_BYTES", src), "RECORD_BYTES", src)[0])
    if name is None:
        return label_path, offset
    data = label_path.parent / name
    if not data.is_file():
        data = _sibling(label_path.parent / name, Path(name).suffix) or data
    if not data.is_file():
        raise DemError(f"{label_path}: image file {name!r} named by ^IMAGE not found in {label_path.parent}")
    return data, offset


def _read_image(chain: list[dict[str, Any]], data_path: Path, offset: int, src: str) -> tuple[np.ndarray, dict]:
    image = chain[-1]
    lines = int(_quantity(_required([image], "LINES", src), "LINES", src)[0])
    samples = int(_quantity(_required([image], "LINE_SAMPLES", src), "LINE_SAMPLES", src)[0])
    bits = int(_quantity(_required([image], "SAMPLE_BITS", src), "SAMPLE_BITS", src)[0])
    stype = _required([image], "SAMPLE_TYPE", src).strip('"').upper().replace(" ", "_")
    if stype not in _SAMPLE_TYPES:
        raise DemError(f"{src}: SAMPLE_TYPE {stype} is not supported; known: {sorted(_SAMPLE_TYPES)}")
    kind = _SAMPLE_TYPES[stype]
    if bits not in (8, 16, 32, 64) or (kind[1] == "f" and bits not in (32, 64)):
        raise DemError(f"{src}: SAMPLE_BITS = {bits} is not supported for {stype}")
    bands = int(_quantity(image.get("BANDS", "1"), "BANDS", src)[0])
    if bands != 1:
        raise DemError(f"{src}: IMAGE has BANDS = {bands}; a DEM must have one band")
    prefix, suffix = (int(_quantity(image.get(k, "0"), k, src)[0]) for k in ("LINE_PREFIX_BYTES", "LINE_SUFFIX_BYTES"))
    dtype = np.dtype(f"{kind}{bits // 8}")
    row_bytes = prefix + samples * dtype.itemsize + suffix
    need = offset + lines * row_bytes
    size = data_path.stat().st_size
    if size < need:
        raise DemError(f"{data_path}: size mismatch: label {src} says {lines} LINES x {samples} LINE_SAMPLES x "
                       f"{dtype.itemsize} bytes from byte {offset} = {need} bytes, but the file has {size}")
    records, rec_bytes = _lookup(chain[:-1], "FILE_RECORDS"), _lookup(chain[:-1], "RECORD_BYTES")
    if records and rec_bytes:
        declared = int(_quantity(records, "FILE_RECORDS", src)[0]) * int(_quantity(rec_bytes, "RECORD_BYTES", src)[0])
        if declared != size:
            raise DemError(f"{data_path}: size mismatch: label {src} says FILE_RECORDS x RECORD_BYTES = {declared} "
                           f"bytes, but the file has {size}")
    raw = np.fromfile(data_path, dtype=np.uint8, count=lines * row_bytes, offset=offset).reshape(lines, row_bytes)
    dn = raw[:, prefix: prefix + samples * dtype.itemsize].copy().view(dtype)
    scale = _quantity(image.get("SCALING_FACTOR", "1"), "SCALING_FACTOR", src)[0]
    add = _quantity(image.get("OFFSET", "0"), "OFFSET", src)[0]
    z = dn.astype(np.float64) * scale
    info: dict[str, Any] = {"sample_type": stype, "sample_bits": bits, "scaling_factor": scale, "offset": add}
    if "MISSING_CONSTANT" in image:
        missing = _missing_value(image["MISSING_CONSTANT"], dtype, src)
        z[dn == missing] = np.nan
        info["missing_constant"] = float(missing)
    return z, info


def _missing_value(raw: str, dtype: np.dtype, src: str) -> Any:
    """MISSING_CONSTANT as the sample type; a based integer (16#FF7FFFFB#) is the sample's bit pattern."""
    value, unit = _quantity(raw, "MISSING_CONSTANT", src)
    if unit == "based" and dtype.kind == "f":
        return np.array(int(value), dtype=f"u{dtype.itemsize}").view(dtype.newbyteorder("="))[()]
    return dtype.type(value)


def _map_scale(label: dict[str, Any], n_rows: int, src: str) -> tuple[float, np.ndarray | None, dict[str, Any]]:
    """Row spacing from MAP_SCALE (KM/PIXEL by default, or M/PIXEL); for simple cylindrical maps the
    column spacing shrinks with cos(latitude), which matters near the poles."""
    chain = _find_object(label, "IMAGE_MAP_PROJECTION")
    raw = _lookup(chain, "MAP_SCALE") if chain else None
    if raw is None:
        raise DemError(f"{src}: PDS3 label has no MAP_SCALE (in IMAGE_MAP_PROJECTION): pass cell_size_m")
    value, unit = _quantity(raw, "MAP_SCALE", src)
    unit_l = (unit or "KM/PIXEL").lower().replace(" ", "")
    if unit_l.startswith("km"):
        scale = value * 1000.0
    elif unit_l.startswith("m"):
        scale = value
    else:
        raise DemError(f"{src}: MAP_SCALE unit <{unit}> is not KM/PIXEL or M/PIXEL")
    proj = {"map_scale_m": scale, "projection": (_lookup(chain, "MAP_PROJECTION_TYPE") or "").strip('"')}
    keys = ("MAP_RESOLUTION", "LINE_PROJECTION_OFFSET", "CENTER_LATITUDE")
    if proj["projection"].upper() not in _CYLINDRICAL or any(_lookup(chain, k) is None for k in keys):
        return scale, None, proj
    res, line_off, lat0 = (_quantity(_lookup(chain, k), k, src)[0] for k in keys)  # type: ignore[arg-type]
    lat = lat0 + (line_off - np.arange(n_rows)) / res  # row centres, 0-based rows
    proj["row_latitude_deg"] = [float(lat[0]), float(lat[-1])]
    dx = scale * np.cos(np.radians(lat)) / math.cos(math.radians(lat0))
    return scale, np.maximum(dx, 1e-9 * scale), proj


# ---------------------------------------------------------------- crop and holes

@dataclass(frozen=True)
class Window:
    """A crop: half-open [start, stop) rows and cols, in cells or (fraction=True) in fractions of the size."""

    rows: tuple[float, float]
    cols: tuple[float, float]
    fraction: bool = False

    def apply(self, hm: Heightmap) -> Heightmap:
        h, w = hm.shape
        (r0, r1), (c0, c1) = (self._cells(self.rows, h, "rows"), self._cells(self.cols, w, "cols"))
        base = hm.metadata.get("window", {"rows": [0, h], "cols": [0, w]})
        meta = {**hm.metadata, "window": {"rows": [base["rows"][0] + r0, base["rows"][0] + r1],
                                          "cols": [base["cols"][0] + c0, base["cols"][0] + c1]}}
        dx = None if hm.col_spacing_m is None else hm.col_spacing_m[r0:r1]
        return Heightmap(hm.elevation[r0:r1, c0:c1], hm.cell_size_m, hm.source, meta, dx)

    def _cells(self, span: tuple[float, float], n: int, axis: str) -> tuple[int, int]:
        lo, hi = span
        if self.fraction:
            if not 0.0 <= lo < hi <= 1.0:
                raise DemError(f"window {axis} fractions {span} must satisfy 0 <= start < stop <= 1")
            lo, hi = int(math.floor(lo * n)), int(math.ceil(hi * n))
        if lo != int(lo) or hi != int(hi) or not 0 <= lo < hi <= n or hi - lo < 2:
            raise DemError(f"window {axis} {span} must be whole cells with 0 <= start < stop <= {n} "
                           "and at least 2 cells")
        return int(lo), int(hi)


def fill_holes(hm: Heightmap, method: str | None = None) -> Heightmap:
    """Refuse NaN holes (the default: the planner must not invent terrain), or fill them:
    'nearest' grows the valid edge inwards ring by ring (mean of valid 8-neighbours); 'mean'
    uses the mean elevation, which leaves steep hole edges and so errs on the impassable side."""
    holes = np.isnan(hm.elevation)
    n = int(holes.sum())
    if n == 0:
        return hm
    if method is None:
        raise DemError(f"{hm.source}: {_describe_holes(holes)}; pass fill='nearest' or fill='mean' to fill them")
    if method not in FILL_METHODS:
        raise DemError(f"fill={method!r} is invalid: must be None (refuse holes) or one of {FILL_METHODS}")
    if n == holes.size:
        raise DemError(f"{hm.source}: every cell is NaN: nothing to fill from")
    z = hm.elevation.copy()
    if method == "mean":
        z[holes] = np.nanmean(z)
    else:
        z = _fill_nearest(z)
    meta = {**hm.metadata, "filled_holes": {"cells": n, "method": method}}
    return Heightmap(z, hm.cell_size_m, hm.source, meta, hm.col_spacing_m)


def _describe_holes(holes: np.ndarray) -> str:
    rows, cols = np.nonzero(holes)
    first = ", ".join(str((int(r), int(c))) for r, c in zip(rows[:5], cols[:5]))
    return (f"{len(rows)} NaN (no-data) cells of {holes.size} ({len(rows) / holes.size:.1%}) in rows "
            f"{rows.min()}..{rows.max()}, cols {cols.min()}..{cols.max()}; first at {first}")


def _fill_nearest(z: np.ndarray) -> np.ndarray:
    while np.isnan(z).any():
        p = np.pad(z, 1, constant_values=np.nan)
        h, w = z.shape
        shifted = np.stack([p[1 + dr: 1 + dr + h, 1 + dc: 1 + dc + w]
                            for dr in (-1, 0, 1) for dc in (-1, 0, 1) if dr or dc])
        valid = ~np.isnan(shifted)
        count = valid.sum(axis=0)
        ring = np.isnan(z) & (count > 0)
        z = z.copy()
        z[ring] = np.where(valid, shifted, 0.0).sum(axis=0)[ring] / count[ring]
    return z


# ---------------------------------------------------------------- slope, classes, resampling

def slope_degrees(hm: Heightmap) -> np.ndarray:
    """Slope of each cell in degrees: central differences inside, one-sided at the edges."""
    z = hm.elevation
    if np.isnan(z).any():
        raise DemError(f"{hm.source}: {_describe_holes(np.isnan(z))}; fill or crop them before computing slopes")
    dz_dy = np.gradient(z, hm.cell_size_m, axis=0)
    dx = np.full(z.shape[0], hm.cell_size_m) if hm.col_spacing_m is None else hm.col_spacing_m
    dz_dx = np.gradient(z, axis=1) / dx[:, None]
    return np.degrees(np.arctan(np.hypot(dz_dx, dz_dy)))


@dataclass(frozen=True)
class SlopeThresholds:
    """Slope limits in degrees: above large -> LARGE (impassable), above small -> SMALL, else FREE.
    Defaults: Yutu's rated climb of 20 degrees, and half of it for costly ground."""

    small_deg: float = 10.0
    large_deg: float = 20.0

    def __post_init__(self) -> None:
        for name in ("small_deg", "large_deg"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 < v < 90.0:
                raise DemError(f"{name}={v!r} is invalid: must be a number of degrees in (0, 90)")
        if not self.small_deg < self.large_deg:
            raise DemError(f"small_deg={self.small_deg} must be below large_deg={self.large_deg}")

    def classify(self, slope: np.ndarray) -> np.ndarray:
        return np.where(slope > self.large_deg, LARGE, np.where(slope > self.small_deg, SMALL, FREE)).astype(np.int8)


def max_pool(a: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Each output cell takes the maximum of every input cell it overlaps (works up or down)."""
    H, W = _check_shape(shape)
    h, w = a.shape

    def spans(n_in: int, n_out: int) -> list[tuple[int, int]]:
        return [((i * n_in) // n_out, -((-(i + 1) * n_in) // n_out)) for i in range(n_out)]

    rows = np.stack([a[r0:r1].max(axis=0) for r0, r1 in spans(h, H)])
    return np.stack([rows[:, c0:c1].max(axis=1) for c0, c1 in spans(w, W)], axis=1)


def _check_shape(shape: Sequence[int]) -> tuple[int, int]:
    if len(shape) != 2 or not all(isinstance(s, (int, np.integer)) and 3 <= s <= 4096 for s in shape):
        raise DemError(f"grid_shape={tuple(shape)!r} is invalid: must be (rows, cols), each an integer in [3, 4096]")
    return int(shape[0]), int(shape[1])


def planning_grid(hm: Heightmap, shape: tuple[int, int] | None = (20, 20),
                  thresholds: SlopeThresholds = SlopeThresholds()) -> tuple[np.ndarray, np.ndarray]:
    """(classes int8, worst slope in degrees) per planning cell; shape None keeps native cells."""
    slope = slope_degrees(hm)
    worst = slope if shape is None else max_pool(slope, shape)
    return thresholds.classify(worst), worst


def traversable_regions(grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """4-connected regions of non-large cells: (label per cell, -1 on large; cells per label)."""
    h, w = grid.shape
    label = np.full((h, w), -1, dtype=np.int32)
    sizes: list[int] = []
    for r, c in zip(*np.nonzero(grid != LARGE)):
        if label[r, c] >= 0:
            continue
        k, n = len(sizes), 0
        label[r, c] = k
        q = deque([(int(r), int(c))])
        while q:
            y, x = q.popleft()
            n += 1
            for yy, xx in ((y - 1, x), (y + 1, x), (y, x - 1), (y, x + 1)):
                if 0 <= yy < h and 0 <= xx < w and label[yy, xx] < 0 and grid[yy, xx] != LARGE:
                    label[yy, xx] = k
                    q.append((yy, xx))
        sizes.append(n)
    return label, np.asarray(sizes, dtype=np.int64)


# ---------------------------------------------------------------- placement

def place_world(grid: np.ndarray, worst: np.ndarray, n_rovers: int = 2, *, blender: Cell | None = None,
                mines: Sequence[Cell] | None = None, starts: Sequence[Cell] | None = None, seed: int = 0,
                zone_radius: int = 1, name: str = "dem") -> Map:
    """Place what was not given and build the Map. The blender goes on the flattest zone (lowest mean
    worst-slope over its zone) that has room for the rovers; mines, then starts, are drawn (seeded)
    from cells reachable from it, free cells first and outside the zone first."""
    if not isinstance(n_rovers, int) or n_rovers < 1:
        raise DemError(f"n_rovers={n_rovers!r} is invalid: must be an integer >= 1")
    for label, cells in (("mines", mines), ("starts", starts)):
        if cells is not None and len(cells) != n_rovers:
            raise DemError(f"{label}: got {len(cells)} cells for n_rovers={n_rovers}")
    given = [("blender", blender)] if blender is not None else []
    given += [(f"mine {i}", c) for i, c in enumerate([] if mines is None else mines)]
    given += [(f"start {i}", c) for i, c in enumerate([] if starts is None else starts)]
    for label, cell in given:
        _check_given(label, cell, grid, worst)
    if (grid != LARGE).sum() == 0:
        raise DemError(f"no traversable ground: all {grid.size} planning cells are large obstacles "
                       f"(worst slope in each cell above the large threshold; the least steep is {worst.min():.1f} deg)")
    regions, sizes = traversable_regions(grid)
    taken = {tuple(map(int, c)) for _, c in given}
    if blender is None:
        anchor = next((tuple(map(int, c)) for _, c in given), None)
        blender = _choose_blender(grid, worst, regions, sizes, n_rovers, zone_radius, taken,
                                  None if anchor is None else int(regions[anchor]))
        taken.add(blender)
    blender = tuple(map(int, blender))
    rng = np.random.default_rng(seed)
    zone = _zone_mask(grid.shape, blender, zone_radius)
    home = int(regions[blender])
    if mines is None:
        mines = _draw_cells(grid, regions == home, zone, n_rovers, taken, rng, "mines")
    if starts is None:
        starts = _draw_cells(grid, regions == home, zone, n_rovers, taken, rng, "rover starts")
    try:
        return from_arrays(grid, starts, mines, blender, zone_radius, name)
    except MapError as e:
        raise MapError(f"{e} [{_region_report(regions, sizes, blender, mines, starts)}]") from e


def _check_given(label: str, cell: Cell, grid: np.ndarray, worst: np.ndarray) -> None:
    r, c = (int(x) for x in cell)
    h, w = grid.shape
    if not (0 <= r < h and 0 <= c < w):
        raise MapError(f"{label} at {(r, c)} is off the {h}x{w} planning grid")
    if grid[r, c] == LARGE:
        raise MapError(f"{label} at {(r, c)} is on a large obstacle (worst slope {worst[r, c]:.1f} deg)")


def _zone_mask(shape: tuple[int, int], cell: Cell, radius: int) -> np.ndarray:
    rr, cc = np.mgrid[0:shape[0], 0:shape[1]]
    return (np.abs(rr - cell[0]) <= radius) & (np.abs(cc - cell[1]) <= radius)


def _shifts(a: np.ndarray, radius: int, fill: float) -> Iterable[np.ndarray]:
    """`a` shifted by every offset of the zone, padded with `fill` off the map."""
    h, w = a.shape
    p = np.pad(a, radius, constant_values=fill)
    for dr in range(-radius, radius + 1):
        for dc in range(-radius, radius + 1):
            yield p[radius + dr: radius + dr + h, radius + dc: radius + dc + w]


def _choose_blender(grid: np.ndarray, worst: np.ndarray, regions: np.ndarray, sizes: np.ndarray, n_rovers: int,
                    zone_radius: int, taken: set[Cell], within: int | None) -> Cell:
    """The flattest zone whose blender region can hold the blender, n mines, n starts and n rovers in the zone."""
    flatness = np.nanmean(np.stack(list(_shifts(worst.astype(np.float64), zone_radius, np.nan))), axis=0)
    same_region_in_zone = sum((s == regions) for s in _shifts(regions, zone_radius, -2))
    room = np.where(regions >= 0, sizes[np.maximum(regions, 0)], 0)
    ok = (regions >= 0) & (same_region_in_zone >= n_rovers) & (room >= 2 * n_rovers + 1 + len(taken))
    if within is not None:
        ok &= regions == within
    for cell in taken:
        ok[cell] = False
    if not ok.any():
        where = f" in the region of the given cells ({sizes[within]} cells)" if within is not None else ""
        raise DemError(f"no place for the blender{where}: need a non-large cell whose zone (radius {zone_radius}) "
                       f"holds {n_rovers} connected non-large cells, in a region of at least "
                       f"{2 * n_rovers + 1 + len(taken)} cells; the largest traversable region has {sizes.max()} cells")
    score = np.where(ok, flatness, np.inf)
    return tuple(int(x) for x in np.unravel_index(int(np.argmin(score)), grid.shape))  # type: ignore[return-value]


def _draw_cells(grid: np.ndarray, region: np.ndarray, zone: np.ndarray, k: int, taken: set[Cell],
                rng: np.random.Generator, what: str) -> list[Cell]:
    """k distinct cells of the region, FREE before SMALL and outside the zone before inside, seeded."""
    picked: list[Cell] = []
    for cls in (FREE, SMALL):
        for in_zone in (False, True):
            cells = [c for c in zip(*np.nonzero(region & (grid == cls) & (zone == in_zone)))
                     if (int(c[0]), int(c[1])) not in taken]
            for i in rng.permutation(len(cells)):
                if len(picked) < k:
                    picked.append((int(cells[i][0]), int(cells[i][1])))
    if len(picked) < k:
        raise DemError(f"only {len(picked)} non-large cells left for {k} {what} in the blender's region")
    taken.update(picked)
    return picked


def _region_report(regions: np.ndarray, sizes: np.ndarray, blender: Cell, mines: Sequence[Cell],
                   starts: Sequence[Cell]) -> str:
    home = int(regions[blender])
    parts = [f"blender {blender} is in a traversable region of {sizes[home]} cells"]
    for label, cells in (("mine", mines), ("start", starts)):
        for i, c in enumerate(cells):
            c = (int(c[0]), int(c[1]))
            if int(regions[c]) != home:
                parts.append(f"{label} {i} {c} is in another region of {sizes[regions[c]]} cells")
    return "; ".join(parts)


# ---------------------------------------------------------------- one call

def dem_world(source: str | Path | Heightmap, grid_shape: tuple[int, int] | None = (20, 20), n_rovers: int = 2,
              thresholds: SlopeThresholds = SlopeThresholds(), *, blender: Cell | None = None,
              mines: Sequence[Cell] | None = None, starts: Sequence[Cell] | None = None, seed: int = 0,
              window: Window | None = None, fill: str | None = None, cell_size_m: float | None = None,
              zone_radius: int = 1) -> Map:
    """A solvable Map from a DEM file or Heightmap, or DemError / MapError saying why not."""
    hm = source if isinstance(source, Heightmap) else read_dem(source, cell_size_m=cell_size_m)
    if window is not None:
        hm = window.apply(hm)
    hm = fill_holes(hm, fill)
    grid, worst = planning_grid(hm, grid_shape, thresholds)
    name = f"dem:{Path(hm.source).name or 'heightmap'}"
    return place_world(grid, worst, n_rovers, blender=blender, mines=mines, starts=starts, seed=seed,
                       zone_radius=zone_radius, name=name)
