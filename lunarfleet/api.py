"""The Python API, for notebooks and scripts: `lunarfleet.evaluate(...)` and `lunarfleet.launch(...)`.

Each runs the console command it is named after — the same validation, the same code, the same
`--json` — and returns it as a dataclass; bad input raises `LunarFleetError` with the line the
console would print. Keyword arguments are the command's flags (`max_decisions=200` is
`--max-decisions 200`; `True` is a bare switch).

    import lunarfleet
    r = lunarfleet.evaluate("belief-greedy", seeds=range(1000, 1020))
    r.success, r.summary["path_length"], r.episodes[0].actions
    run = lunarfleet.launch(policy="bfs", episodes=2, delay="20ms", record="out/run.mcap")
    run.decisions_per_s, run.response_us["p50"]
"""
from __future__ import annotations

import contextlib
import io
import json
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable


class LunarFleetError(ValueError):
    """What the console would have refused or reported, in its one line."""


@dataclass(frozen=True)
class Episode:
    seed: int
    success: bool
    actions: list[int]
    metrics: dict[str, Any]  # every per-episode metric the world computed (SPEC §5)


@dataclass(frozen=True)
class EvalResult:
    policy: str
    preset: str
    success: float  # share of episodes solved
    summary: dict[str, Any]  # Table 6's rows and more: mean (std) over the successful episodes
    episodes: list[Episode]
    agreement: dict[str, Any] = field(default_factory=dict)
    raw: dict[str, Any] = field(default_factory=dict, repr=False)  # the whole `eval --json` document


@dataclass(frozen=True)
class LaunchResult:
    policy: str
    success: float
    decisions: int
    decisions_per_s: float
    response_us: dict[str, Any]  # the world's response time, percentiles (SPEC §6)
    episodes: list[Episode]
    failure: str  # empty, or the one line of a policy that failed
    raw: dict[str, Any] = field(default_factory=dict, repr=False)  # the whole `launch --json` document


def evaluate(policy: Any = None, preset: str = "paper", seeds: Iterable[int] | None = None,
             agree_with: Iterable[str] = (), **flags: Any) -> EvalResult:
    """`lunarfleet eval`: a policy name / spec (or a policy object, played in this process) on a map suite."""
    if policy is not None and not isinstance(policy, str):
        return _eval_result(_evaluate_object(policy, preset, seeds, agree_with))
    seeds = list(seeds) if seeds is not None else None
    argv = ["eval", "--preset", preset, "--no-progress"] + (["--policy", policy] if policy else [])
    if seeds:
        argv += ["--seeds", f"{seeds[0]}:{seeds[-1] + 1}"]
    if agree_with:
        argv += ["--agree-with", ",".join(agree_with)]
    return _eval_result(_run_with_json(argv + _flags(flags)))


def launch(**flags: Any) -> LaunchResult:
    """`lunarfleet launch`: a real fleet of processes; every flag of the command as a keyword."""
    doc = _run_with_json(["launch"] + _flags(flags))
    return LaunchResult(policy=doc["policy"], success=doc["success_rate"], decisions=doc["decisions"],
                        decisions_per_s=doc["decisions_per_s"], response_us=doc["response_us"],
                        episodes=[_episode(e["seed"], e["metrics"], e["actions"]) for e in doc["episodes"]],
                        failure=doc.get("failure") or "", raw=doc)


def _evaluate_object(policy: Any, preset: str, seeds: Iterable[int] | None, agree_with: Iterable[str]) -> dict:
    from experiments.evaluate import evaluate as run_eval
    from worldsim.config import VALIDATION_SEEDS
    try:
        return run_eval(policy, preset, list(seeds if seeds is not None else VALIDATION_SEEDS), progress=False,
                        agree_with=list(agree_with))
    except (ValueError, RuntimeError) as e:
        raise LunarFleetError(str(e)) from None


def _eval_result(doc: dict) -> EvalResult:
    eps = [_episode(e["seed"], e, e["actions"]) for e in doc["episodes"]]
    return EvalResult(policy=doc["policy"], preset=doc["preset"], success=doc["summary"]["success"],
                      summary=doc["summary"], episodes=eps, agreement=doc.get("agreement", {}), raw=doc)


def _episode(seed: int, metrics: dict, actions: list[int]) -> Episode:
    kept = {k: v for k, v in metrics.items() if k not in ("actions", "seed")}
    return Episode(seed=int(seed), success=bool(metrics.get("success")), actions=list(actions), metrics=kept)


def _flags(flags: dict[str, Any]) -> list[str]:
    argv: list[str] = []
    for name, value in flags.items():
        flag = "--" + name.replace("_", "-")
        if value is True:
            argv.append(flag)
        elif value is not None and value is not False:  # 0 is a value (`rovers=0` must be refused, not dropped)
            argv += [flag, str(value)]
    return argv


def _run_with_json(argv: list[str]) -> dict:
    """Run one console command with `--json` into a temporary file; its document, or the error it printed."""
    from lunarfleet.cli import main

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "result.json"
        err, rc = io.StringIO(), 2
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
            try:
                rc = main(argv + ["--json", str(out)])
            except SystemExit as e:  # argparse's refusal of a flag
                rc = e.code if isinstance(e.code, int) else 2
        doc = json.loads(out.read_text()) if out.exists() else None
    if doc is None or (rc != 0 and not doc.get("failure")):
        lines = [ln for ln in err.getvalue().splitlines() if ln.strip()]
        raise LunarFleetError(lines[-1] if lines else f"lunarfleet {argv[0]} exited with {rc}")
    return doc
