"""How a `train-fleet` run picks its best checkpoint; torch-free, so the report can pick the same row of a
committed training log."""
from __future__ import annotations

SELECTION_WORLDS = ("paper", "paper3")  # the selection suites evaluated during training


def selection_key(ev: dict[str, dict]) -> tuple:
    """Best checkpoint: success on both selection suites, then the shorter paths."""
    return (min(e["success"] for e in ev.values()), -sum(e["path"] for e in ev.values()))


def best_logged_row(log: dict) -> int:
    """The row of a training log (columns `<world>_success`, `<world>_path`) that `selection_key` picks first."""
    keys = [selection_key({w: {"success": log[f"{w}_success"][k], "path": log[f"{w}_path"][k]} for w in SELECTION_WORLDS})
            for k in range(len(log["decisions"]))]
    return max(range(len(keys)), key=lambda k: (keys[k], -k))
