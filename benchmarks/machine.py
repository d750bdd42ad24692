"""What a benchmark ran on: every JSON records the CPU, since this project's machines vary
(an Intel Xeon with AMX one day, an AMD EPYC with AVX2 only another)."""
from __future__ import annotations

import os
import platform
from pathlib import Path


def cpu_model() -> str:
    try:
        return next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or platform.machine()


def cpu_flags(wanted: tuple[str, ...] = ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")) -> list[str]:
    """Which of the instruction sets that decide numeric speed (bf16 above all) the CPU has."""
    try:
        flags = next(line.split(":", 1)[1].split() for line in open("/proc/cpuinfo") if line.startswith("flags"))
    except (OSError, StopIteration):
        return []
    return [f for f in wanted if f in flags]


def machine() -> dict:
    return {"cpu": cpu_model(), "cpu_flags": cpu_flags(), "cpus": os.cpu_count(), "platform": platform.platform(),
            "python": platform.python_version()}


def print_and_save(text: str, out: str | Path | None) -> None:
    """A benchmark's (or a run script's) JSON on stdout and, given `--out`, in that file too, its
    folder made: the one way each of them ends, so a result is never printed one way and saved another."""
    print(text)
    if out:
        path = Path(out)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text + "\n")
