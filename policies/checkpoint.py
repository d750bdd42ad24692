"""Checkpoints that load without running code, and their checks.

Two containers, one content: format tag, the world and Rainbow configs it was trained
with, the observation size, the network weights and how it was trained.

* `.npz` (what ships): the weights as NumPy arrays, everything else as one JSON string;
  read with `np.load(allow_pickle=False)`, so the fleet and evaluation need no torch.
* `.pt` (what training writes, it holds the optimizer too): torch.load(weights_only=True);
  torch is imported only to read one.

Anything else — a pickle that would run code, another format, a network of another shape,
another preset or rover count — is refused with a message naming it.
"""
from __future__ import annotations

import json
import pickle
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "lunarfleet-rainbow"
VERSION = 1
_META = "__meta__"  # the .npz member holding the JSON metadata
TRAIN_EXTRA = "pip install 'lunarfleet[train]'"


class CheckpointError(ValueError):
    pass


def save(path: Path, payload: dict[str, Any]) -> None:
    """A training checkpoint (torch; `.pt`), written atomically."""
    import torch
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save({"format": FORMAT, "version": VERSION, **payload}, tmp)
    tmp.replace(path)  # a crash mid-save never leaves a half-written checkpoint


def save_npz(path: Path, payload: dict[str, Any]) -> None:
    """The shipping container: state_dict as float32 arrays, the rest as JSON."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {k: v for k, v in payload.items() if k not in ("state_dict", "format", "version")}
    arrays = {f"w/{k}": np.asarray(v, dtype=np.float32) for k, v in payload["state_dict"].items()}
    arrays[_META] = np.frombuffer(json.dumps({"format": FORMAT, "version": VERSION, **meta}).encode(), dtype=np.uint8)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **arrays)
    tmp.replace(path)


def _load_npz(path: Path) -> dict[str, Any]:
    try:
        with np.load(path, allow_pickle=False) as z:
            if _META not in z.files:
                raise CheckpointError(f"{path}: not a {FORMAT} checkpoint (no {_META} member)")
            ck = json.loads(z[_META].tobytes().decode())
            ck["state_dict"] = {k[2:]: z[k] for k in z.files if k.startswith("w/")}
    except CheckpointError:
        raise
    except ValueError as e:  # an object array: loading it would unpickle
        raise CheckpointError(f"{path}: refused — not a plain-weights checkpoint: {e}") from None
    except (OSError, zipfile.BadZipFile, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{path}: not a checkpoint ({type(e).__name__}: {e})") from None
    return ck


def _load_pt(path: Path) -> dict[str, Any]:
    try:
        import torch
    except ImportError:
        raise CheckpointError(f"{path}: a torch checkpoint needs torch ({TRAIN_EXTRA}); shipped policies are "
                              f".npz files that need none (lunarfleet export-policy CKPT OUT.npz)") from None
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        # torch's own message suggests weights_only=False, i.e. running the file's code: never quoted
        first = str(e).splitlines()[0].split(". ")[0]
        raise CheckpointError(f"{path}: refused — not a plain-weights checkpoint (loading it would run code or "
                              f"it is not a torch file): {first}") from None
    except Exception as e:  # zip/format errors: not a checkpoint at all
        raise CheckpointError(f"{path}: not a checkpoint ({type(e).__name__}: {e})") from None


def load(path: Path) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    ck = _load_npz(path) if path.suffix == ".npz" else _load_pt(path)
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a {FORMAT} checkpoint (format={ck.get('format') if isinstance(ck, dict) else type(ck).__name__!r})")
    if ck.get("version") != VERSION:
        raise CheckpointError(f"{path}: checkpoint version {ck.get('version')} is not the supported {VERSION}")
    for key in ("world_config", "rainbow_config", "obs_size", "state_dict"):
        if key not in ck:
            raise CheckpointError(f"{path}: checkpoint lacks {key!r}")
    return ck


def export(src: Path, dst: Path) -> dict[str, Any]:
    """A training checkpoint without what only training needs (optimizer, target net): what ships.
    `dst` ending in .npz (the default for shipping) loads without torch."""
    ck = load(src)
    slim = {k: v for k, v in ck.items() if k not in ("optimizer", "target_state_dict", "format", "version")}
    if Path(dst).suffix == ".npz":
        slim["state_dict"] = {k: np.asarray(v.float() if hasattr(v, "float") else v) for k, v in slim["state_dict"].items()}
        save_npz(dst, slim)
    else:
        save(dst, slim)
    return slim
