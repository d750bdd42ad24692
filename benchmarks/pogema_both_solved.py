"""A runner's SoC over a published solver's, per instance, on the instances both solved (JSON out), as the
MAPF-GPT summary computes SoC_over_LaCAM: the mean of per-instance ratios, only where both CSR are 1.

    .venv/bin/python benchmarks/pogema_both_solved.py benchmarks/results/pogema_learned.json \
        benchmarks/results/pogema_learned_small.json --runner policy:learned-mapf \
        --published ../shared/data/pogema/mapf-gpt/LaCAM.json

Inputs: bench_pogema.py outputs (their rows: `map` i is validation-random-seed-{i:03d}) and a published file of
the MAPF-GPT-DDG repository's format (a list of rows with metrics and env_grid_search).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path


def published_rows(path: Path) -> dict[tuple[int, str], dict]:
    """(agents, map name) -> the published row's metrics."""
    return {(r["env_grid_search"]["num_agents"], r["env_grid_search"]["map_name"]): r["metrics"]
            for r in json.loads(path.read_text())}


def both_solved(results: list[dict], runner: str, pub: dict[tuple[int, str], dict]) -> dict[str, dict]:
    out = {}
    for res in results:
        for n, rows in res["rows"].get(runner, {}).items():
            ratios = [r["SoC"] / p["SoC"] for r in rows
                      if (p := pub.get((int(n), f"validation-random-seed-{r['map']:03d}"))) and r["CSR"] == 1 and p["CSR"] == 1]
            out[n] = {"instances": len(rows), "both_solved": len(ratios),
                      "SoC_over_published": round(sum(ratios) / len(ratios), 4) if ratios else None}
    return dict(sorted(out.items(), key=lambda kv: int(kv[0])))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("results", nargs="+", type=Path, help="bench_pogema.py JSON outputs")
    ap.add_argument("--runner", required=True, help="a runner of those files, e.g. policy:learned-mapf")
    ap.add_argument("--published", required=True, type=Path, help="per-instance published rows (LaCAM.json)")
    args = ap.parse_args()
    for p in [*args.results, args.published]:
        if not p.is_file():
            ap.error(f"no file {p}")
    results = [json.loads(p.read_text()) for p in args.results]
    if not any(args.runner in r["rows"] for r in results):
        ap.error(f"no runner {args.runner!r} in {[str(p) for p in args.results]}")
    print(json.dumps({"runner": args.runner, "published": str(args.published),
                      "by_agents": both_solved(results, args.runner, published_rows(args.published))}, indent=1))


if __name__ == "__main__":
    main()
