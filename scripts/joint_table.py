"""The rows of docs/results.md's DAgger-student table from the eval JSON that scripts/joint.sh writes: success,
the means over the student's successful maps (path, small, near-large, task return, and the task return of
belief-greedy, astar and joint-priced on those same maps), the task return over all maps (a failure at its own
return) and the agreement rates.

    python scripts/joint_table.py docs/results/joint/rainbow-joint_s3_validation.json [more.json ...]
"""
from __future__ import annotations

import json
import statistics
import sys
from pathlib import Path

RULES = ("belief-greedy", "astar", "joint-priced")


def episodes(path: Path) -> dict[int, dict]:
    return {e["seed"]: e for e in json.loads(path.read_text())["episodes"]}


def row(path: Path) -> str:
    """One markdown row; the rules' files are beside it, named for its suite (validation or fresh)."""
    suite = "fresh" if "fresh" in path.name else "validation"
    eps = episodes(path)
    ok = [s for s, e in eps.items() if e["success"]]
    mean = lambda k, of=eps: statistics.mean(of[s][k] for s in ok)  # noqa: E731
    rules = ", ".join(f"{mean('task_reward', episodes(path.parent / f'{r}_{suite}.json')):.1f}" for r in RULES)
    agree = json.loads(path.read_text()).get("agreement", {})
    rates = " / ".join(f"{agree[r]['rate']:.1%}" for r in RULES if r in agree)
    same = " / ".join(str(agree[r]["episodes_identical"]) for r in RULES if r in agree)
    all_maps = statistics.mean(e["task_reward"] for e in eps.values())
    return (f"| {path.stem} | **{len(ok) / len(eps):.1%}** | {mean('path_length'):.2f} | {mean('small_crossings'):.2f} | "
            f"{mean('near_large'):.2f} | {mean('task_reward'):.1f} ({rules}) | {all_maps:.1f} | {rates} | "
            f"{same} of {len(eps)} |")


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    for arg in sys.argv[1:]:
        print(row(Path(arg)))
