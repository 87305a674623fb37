"""The one module that owns parallel execution: Ray.

Without `RAY_ADDRESS` a local Ray starts on this machine (all its cores); with it the same
code runs on an existing cluster. Every parallel step in the pipeline goes through
`map_chunks`: big read-only inputs are `ray.put` once and shared by every task, the work is
cut into coarse chunks (one task per chunk, each worth scheduling), and results come back
with a single `ray.get` at the end; progress is followed with `ray.wait`, which only waits.
Tasks are spread over the nodes (Ray's SPREAD strategy), not packed where their inputs
are: a task's inputs are small (photos it reads itself from where they are, e.g. the
object store) or shared by every task (each node pulls one copy), and a build should use
every node it was given.

On a cluster every node needs this package and pycolmap installed (the same image as the
driver); a local Ray imports the editable install directly.
"""

from __future__ import annotations

import contextlib
import math
import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

T = TypeVar("T")
R = TypeVar("R")

# Ray workers must not each start a BLAS / OpenMP pool as wide as the machine: two workers
# on two cores with two threads each is four threads fighting for two cores.
_WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@dataclass(frozen=True)
class RayInfo:
    address: str | None  # None: a local Ray started by us
    num_cpus: int
    started_here: bool


def _ray():
    import ray  # imported late: pipeline modules stay importable without starting Ray

    return ray


def init(num_cpus: int | None = None) -> RayInfo:
    """Start (or join) Ray once per process. Idempotent."""
    ray = _ray()
    address = os.environ.get("RAY_ADDRESS") or None
    started = False
    if not ray.is_initialized():
        os.environ.setdefault("RAY_AUTH_MODE", "disabled")
        kwargs: dict[str, Any] = {
            "runtime_env": {"env_vars": dict(_WORKER_ENV)},
            "log_to_driver": False,
            "include_dashboard": False,
            "configure_logging": False,
        }
        if address:
            kwargs["address"] = address
        else:
            kwargs["num_cpus"] = num_cpus or os.cpu_count() or 1
            # The object store defaults to 30% of RAM; the machine is shared, so keep it
            # at what a 300-photo build needs (descriptors are ~100 MB).
            kwargs["object_store_memory"] = 1_000_000_000
        ray.init(**kwargs)
        started = True
    cpus = int(ray.cluster_resources().get("CPU", 1))
    return RayInfo(address=address, num_cpus=cpus, started_here=started)


def shutdown() -> None:
    ray = _ray()
    if ray.is_initialized():
        ray.shutdown()


@contextlib.contextmanager
def session(num_cpus: int | None = None) -> Iterator[RayInfo]:
    """Ray for the duration of a block; shut down at the end only if this block started it
    (a test session or a long-lived worker may keep one running across builds)."""
    info = init(num_cpus)
    try:
        yield info
    finally:
        if info.started_here:
            shutdown()


def chunked(items: Sequence[T], num_chunks: int) -> list[list[T]]:
    """Split into at most `num_chunks` contiguous, nearly equal chunks."""
    if not items:
        return []
    num_chunks = max(1, min(num_chunks, len(items)))
    size = math.ceil(len(items) / num_chunks)
    return [list(items[i : i + size]) for i in range(0, len(items), size)]


def num_chunks_for(n_items: int, min_chunk: int, per_cpu: int = 3) -> int:
    """A few chunks per CPU so a slow chunk does not leave a core idle, but never chunks
    smaller than `min_chunk` (scheduling a task costs milliseconds)."""
    ray = _ray()
    cpus = int(ray.cluster_resources().get("CPU", 1)) if ray.is_initialized() else 1
    return max(1, min(cpus * per_cpu, math.ceil(n_items / max(1, min_chunk))))


# CPU seconds spent by tasks of map_chunks in this process's lifetime (all workers). With
# the driver's own CPU time it gives a stage's CPU cost, which, unlike wall time, does not
# depend on what else the machine runs.
_task_cpu_s = 0.0


def task_cpu_seconds() -> float:
    return _task_cpu_s


# Where tasks ran, for whoever asked (`track_nodes`): on a cluster this is how a build
# proves its work was spread over the nodes, and how an operator sees a node sitting idle.
_trackers: list[dict[str, dict[str, int]]] = []


@contextlib.contextmanager
def track_nodes() -> Iterator[dict[str, dict[str, int]]]:
    """Count the tasks of `map_chunks` finished inside this block, per task function and
    per Ray node: `{"extract_chunk": {"<node id>": 3, ...}, ...}`. The dict fills as tasks
    finish; `node_names` maps the ids to names."""
    counts: dict[str, dict[str, int]] = {}
    _trackers.append(counts)
    try:
        yield counts
    finally:
        _trackers.remove(counts)


def node_names() -> dict[str, str]:
    """Alive Ray nodes: node id -> node name (the node's IP unless set otherwise)."""
    ray = _ray()
    if not ray.is_initialized():
        return {}
    return {n["NodeID"]: n.get("NodeName", "") for n in ray.nodes() if n.get("Alive")}


def _run_timed(fn: Callable[..., list[R]], chunk: Any, **kwargs: Any) -> tuple:
    import time

    t0 = time.process_time()
    out = fn(chunk, **kwargs)
    node = _ray().get_runtime_context().get_node_id()
    return out, time.process_time() - t0, node


def map_chunks(
    fn: Callable[..., list[R]],
    chunks: Sequence[Any],
    shared: dict[str, Any] | None = None,
    progress: Callable[[int], None] | None = None,
    weights: Sequence[int] | None = None,
) -> list[R]:
    """Run `fn(chunk, **shared)` as one Ray task per chunk and concatenate the returned
    lists in chunk order. `shared` values are put in the object store once and handed to
    every task by reference. `progress(n)` is called with the weight of each finished chunk
    (default: its length)."""
    global _task_cpu_s
    ray = _ray()
    init()
    refs = {k: ray.put(v) for k, v in (shared or {}).items()}
    # SPREAD: round robin over the nodes with a free CPU. Ray's default would first fill
    # the node holding the shared inputs (the driver's), which can leave others idle.
    remote = ray.remote(num_cpus=1, max_retries=2, scheduling_strategy="SPREAD")(_run_timed)
    # refs passed as top-level arguments are resolved by Ray before the task runs
    futures = [remote.remote(fn, chunk, **refs) for chunk in chunks]
    if progress is not None:
        weight_of = {
            f.hex(): (weights[i] if weights is not None else len(chunks[i]))
            for i, f in enumerate(futures)
        }
        pending = list(futures)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for f in done:
                progress(weight_of[f.hex()])
    results = ray.get(futures)
    out: list[R] = []
    name = getattr(fn, "__name__", "task")
    for r, cpu, node in results:
        out.extend(r)
        _task_cpu_s += cpu
        for counts in _trackers:
            per_node = counts.setdefault(name, {})
            per_node[node] = per_node.get(node, 0) + 1
    return out
