"""Shards of work as Ray tasks: the one module that talks to Ray (`experiment --ray`, `eval --ray`).

A shard is one call `fn(*args)` of a module-level function (a fleet run at one grid point, a block
of maps) that needs no other shard: each becomes a Ray task declaring the CPUs it uses, runs on
whichever node has them, and comes back with the node it ran on. Ray is imported only here and
only when a run asks for it (`pip install 'lunarfleet[ray]'`); the fleet, `eval` and the demo never
load it.

Failures as Ray users know them: a task whose worker or node dies (Ray's "system failures") is
submitted again, up to `retries` times — a shard is deterministic for its seeds, so the retry is
exact; a shard that fails its own way (an exception in `fn`) is not retried and comes back with the
end of its traceback. The driver resubmits rather than setting Ray's `max_retries` (which follows
the same rule) because Ray does not say how often it retried, and the summary must.

It imports nothing of the project: `eval` (experiments.evaluate) and the sweeps (experiments.sweep)
hand it their work.
"""
from __future__ import annotations

import logging
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from tqdm import tqdm

RAY_EXTRA = "pip install 'lunarfleet[ray]'"
DEFAULT_RETRIES = 3  # Ray's own default max_retries for tasks


class ClusterError(RuntimeError):
    """Ray missing, the cluster unreachable, or a demand no node can meet; the message is one line."""


def import_ray():
    try:
        import ray
    except ModuleNotFoundError:
        raise ClusterError(f"--ray needs Ray, which is not installed: {RAY_EXTRA}") from None
    return ray


@dataclass(frozen=True)
class Shard:
    key: Any  # the caller's name for it, e.g. (point, shard)
    args: tuple
    units: int = 1  # progress-bar units it stands for (episodes, maps)


@dataclass
class Outcome:
    key: Any
    value: Any = None  # fn's return value; None when it failed
    error: str | None = None  # why it failed: its own exception's traceback tail, or the system failure
    node: str = ""  # where its last attempt ran: "ip/node-id prefix"
    attempts: int = 0
    span: tuple[float, float] = (0.0, 0.0)  # fn's start and end on the node (the last attempt), s after submission


@dataclass
class Report:
    """What ran where: the experiment's and the evaluation's summary of a Ray run."""
    address: str
    cpus_per_task: float
    nodes: dict[str, int] = field(default_factory=dict)  # node -> shards that finished there
    shards: int = 0
    retried: int = 0  # resubmissions after a node or worker died
    failed: int = 0  # shards that failed their own way (or ran out of retries)
    connect_s: float = 0.0  # ray.init
    wall_s: float = 0.0  # first submission to last result
    task_s_sum: float = 0.0  # the shards' own time on their nodes, summed
    # (node, start, end) per shard, s after submission (the nodes' clocks; one machine's in the tests)
    spans: list[tuple[str, float, float]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        out = {k: round(v, 3) if isinstance(v, float) else v for k, v in self.__dict__.items()}
        return out | {"spans": [(n, round(a, 3), round(b, 3)) for n, a, b in self.spans], "summary": self.line()}

    def line(self) -> str:
        where = ", ".join(f"{n}: {k}" for n, k in sorted(self.nodes.items()))
        return (f"ray {self.address}: {self.shards} shards on {len(self.nodes)} node(s) ({where}), "
                f"{self.retried} retried, {self.failed} failed, {self.cpus_per_task:g} CPUs per shard")


def _node_name(ray) -> str:
    return f"{ray.util.get_node_ip_address()}/{ray.get_runtime_context().get_node_id()[:8]}"


def _run_on_node(fn: Callable[..., Any], args: tuple) -> tuple[Any, str, float, float]:
    """The task's body: fn on this node, with the node's name and when it ran (epoch s: what Ray adds
    between shards is the gap between one's end and the next one's start)."""
    import ray

    t0 = time.time()
    value = fn(*args)
    return value, _node_name(ray), t0, time.time()


def connect(address: str | None):
    """ray.init to ADDRESS (None: RAY_ADDRESS, else the cluster `ray start` began here, else a local one)."""
    ray = import_ray()
    host, sep, port = (address or "").rpartition(":")
    if sep and host and port.isdigit() and "://" not in address:  # Ray would retry an unreachable GCS for minutes
        try:
            socket.create_connection((host, int(port)), timeout=5).close()
        except OSError as e:
            raise ClusterError(f"--ray {address}: cannot connect to a Ray cluster: {e.strerror or e}") from None
    try:
        ray.init(address=address or None, logging_level=logging.WARNING, log_to_driver=False,
                 ignore_reinit_error=True)
    except (ConnectionError, ValueError, RuntimeError) as e:
        raise ClusterError(f"--ray {address or ''}: cannot connect to a Ray cluster: "
                           f"{str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__}") from None
    return ray


def largest_node_cpus(ray) -> float:
    return max((n["Resources"].get("CPU", 0.0) for n in ray.nodes() if n.get("Alive")), default=0.0)


def fit_cpus(ray, wanted: float) -> tuple[float, str | None]:
    """The CPUs to declare per task: `wanted`, capped to the largest node so every task can be placed
    (with a note saying so), refused where no node has any."""
    most = largest_node_cpus(ray)
    if most <= 0:
        raise ClusterError("the Ray cluster has no node with CPUs to run shards on")
    if wanted > most:
        return most, f"note: {wanted:g} CPUs per shard wanted, the largest node has {most:g}: declaring {most:g}"
    return wanted, None


def run_shards(ray, fn: Callable[..., Any], shards: list[Shard], cpus: float, *,
               retries: int = DEFAULT_RETRIES, progress: bool = True, desc: str = "ray", unit: str = "shard",
               on_done: Callable[[Outcome], None] | None = None) -> tuple[list[Outcome], Report]:
    """Run every shard as a task of `cpus` CPUs; outcomes in the order of `shards`.

    `fn` must be importable on the nodes (a module-level function of an installed package)."""
    from ray.exceptions import (LocalRayletDiedError, NodeDiedError, ObjectLostError, OutOfMemoryError,
                                RayTaskError, WorkerCrashedError)

    system = (WorkerCrashedError, NodeDiedError, LocalRayletDiedError, ObjectLostError, OutOfMemoryError)
    task = ray.remote(_run_on_node).options(num_cpus=cpus, max_retries=0, name=desc)
    report = Report(address=ray.get_runtime_context().gcs_address, cpus_per_task=cpus, shards=len(shards))
    outcomes = [Outcome(s.key) for s in shards]
    t0, epoch0 = time.perf_counter(), time.time()
    pending = {}
    for i, s in enumerate(shards):
        pending[task.remote(fn, s.args)] = i
        outcomes[i].attempts = 1
    with tqdm(total=sum(s.units for s in shards), unit=unit, desc=desc,
              disable=not progress) as bar:
        while pending:
            (ref,), _ = ray.wait(list(pending), num_returns=1)
            i = pending.pop(ref)
            o = outcomes[i]
            try:
                o.value, o.node, start, end = ray.get(ref)
                o.span = (start - epoch0, end - epoch0)
            except system as e:
                if o.attempts <= retries:
                    o.attempts += 1
                    report.retried += 1
                    tqdm.write(f"shard {o.key}: {type(e).__name__} (its node or worker died): retrying "
                               f"(attempt {o.attempts} of {retries + 1})")
                    pending[task.remote(fn, shards[i].args)] = i
                    continue
                o.error = f"{type(e).__name__} after {o.attempts} attempts: {str(e).strip()[-1500:]}"
            except RayTaskError as e:
                o.error = f"failed on its node: {str(e).strip()[-1500:]}"
            bar.update(shards[i].units)
            if o.error:
                report.failed += 1
            else:
                report.nodes[o.node] = report.nodes.get(o.node, 0) + 1
                report.task_s_sum += o.span[1] - o.span[0]
                report.spans.append((o.node, *o.span))
            if on_done:
                on_done(o)
    report.wall_s = time.perf_counter() - t0
    return outcomes, report

