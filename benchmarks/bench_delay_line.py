"""How late the impairment's delay line delivers: the part of the response-time overhead
under pure delay that the emulation itself adds (per hop), beside the fleet's own cost.

    python benchmarks/bench_delay_line.py --out benchmarks/results/delay_line.json
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the repo root: benchmarks.machine

from benchmarks.machine import print_and_save  # noqa: E402
from radio.impairment import DelayLine  # noqa: E402


def measure(delay_s: float, n: int) -> dict[str, float]:
    line, late, done = DelayLine(), [], threading.Event()
    for _ in range(n):
        due = time.monotonic() + delay_s
        line.at(due, lambda due=due: (late.append(time.monotonic() - due), done.set()))
        done.wait()
        done.clear()
    a = np.asarray(late) * 1e3
    return {"delay_ms": delay_s * 1e3, "n": n, "late_p50_ms": round(float(np.percentile(a, 50)), 3),
            "late_p90_ms": round(float(np.percentile(a, 90)), 3), "late_p99_ms": round(float(np.percentile(a, 99)), 3),
            "late_max_ms": round(float(a.max()), 3)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=300)
    p.add_argument("--out", type=Path)
    args = p.parse_args()
    res = {"results": [measure(d, args.n) for d in (0.001, 0.01, 0.02, 0.04)],
           "load_average": os.getloadavg(), "cpu_count": os.cpu_count()}
    print_and_save(json.dumps(res, indent=1), args.out)


if __name__ == "__main__":
    main()
