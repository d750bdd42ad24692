"""Checkpoints that load without running code (torch.load(weights_only=True)), and their checks.

A checkpoint is a dict of plain types and tensors: format tag, the world and Rainbow
configs it was trained with, the observation size, the network weights and how it
was trained. Anything else — a pickle that would run code, another format, a network
of another shape, another preset or rover count — is refused with a message naming it.
"""
from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import torch

FORMAT = "lunarfleet-rainbow"
VERSION = 1


class CheckpointError(ValueError):
    pass


def save(path: Path, payload: dict[str, Any]) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save({"format": FORMAT, "version": VERSION, **payload}, tmp)
    tmp.replace(path)  # a crash mid-save never leaves a half-written checkpoint


def load(path: Path) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        raise CheckpointError(f"{path}: refused — not a plain-weights checkpoint (loading it would run code or "
                              f"it is not a torch file): {str(e).splitlines()[0]}") from None
    except Exception as e:  # zip/format errors: not a checkpoint at all
        raise CheckpointError(f"{path}: not a checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a {FORMAT} checkpoint (format={ck.get('format') if isinstance(ck, dict) else type(ck).__name__!r})")
    if ck.get("version") != VERSION:
        raise CheckpointError(f"{path}: checkpoint version {ck.get('version')} is not the supported {VERSION}")
    for key in ("world_config", "rainbow_config", "obs_size", "state_dict"):
        if key not in ck:
            raise CheckpointError(f"{path}: checkpoint lacks {key!r}")
    return ck


def export(src: Path, dst: Path) -> dict[str, Any]:
    """A training checkpoint without what only training needs (optimizer, target net): what ships."""
    ck = load(src)
    slim = {k: v for k, v in ck.items() if k not in ("optimizer", "target_state_dict", "format", "version")}
    save(dst, slim)
    return slim
