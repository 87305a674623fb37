"""What the HTTP benchmarks share (bench_services.py, bench_reliability.py): nearest-rank
percentiles, and the stack `indoornav serve` starts (a redis-server, one Celery worker,
the gateway under uvicorn), each its own process on loopback. Not a benchmark itself."""

from __future__ import annotations

import contextlib
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx

from indoornav.ports import free_port

ROOT = Path(__file__).resolve().parents[1]


def pct(values: list[float], q: float) -> float | None:
    if not values:
        return None
    v = sorted(values)
    return round(v[min(len(v) - 1, max(0, math.ceil(q * len(v)) - 1))], 2)


def summary(values: list[float]) -> dict:
    return {
        "n": len(values),
        "p50": pct(values, 0.50),
        "p95": pct(values, 0.95),
        "p99": pct(values, 0.99),
        "max": round(max(values), 2) if values else None,
    }


def wait_http(url: str, proc: subprocess.Popen, timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"{url}: server exited with {proc.returncode}")
        try:
            if httpx.get(url, timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise RuntimeError(f"{url} did not answer within {timeout} s")


@contextmanager
def local_stack(
    home: Path, base_env: dict, worker_name: str, processes: int = 1, worker: bool = True
) -> Iterator[str]:
    """Start redis-server on a free port, a Celery worker (unless `worker` is False) and
    the gateway with `base_env` plus the settings that tie them together (INDOORNAV_HOME,
    that Redis, no per-client localise limit: every bench client is 127.0.0.1); the
    gateway runs as `processes` uvicorn worker processes behind one socket. Yields the
    gateway's base URL and stops them all on the way out. Their output goes to
    home/bench-processes.log."""
    redis_port = free_port()
    env = {
        **base_env,
        "RAY_AUTH_MODE": "disabled",
        "INDOORNAV_HOME": str(home),
        "INDOORNAV_REDIS_URL": f"redis://127.0.0.1:{redis_port}/0",
        "INDOORNAV_LOCALIZE_RATE_PER_MIN": "0",
    }
    procs: list[subprocess.Popen] = []
    logs = open(home / "bench-processes.log", "ab")  # noqa: SIM115
    gport = free_port()
    try:
        procs.append(subprocess.Popen(
            ["redis-server", "--port", str(redis_port), "--bind", "127.0.0.1", "--save", "",
             "--appendonly", "no", "--dir", str(home)], stdout=logs, stderr=logs,
            start_new_session=True))  # fmt: skip
        if worker:
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "celery", "-A", "workers.celery_app:app", "worker",
                 "--pool", "solo", "-Q", "indoornav", "-n", worker_name, "--without-gossip",
                 "--without-mingle", "-l", "WARNING"], cwd=ROOT, env=env, stdout=logs,
                stderr=logs, start_new_session=True))  # fmt: skip
        many = ["--workers", str(processes)] if processes > 1 else []
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "uvicorn", "services.gateway:app", "--host", "127.0.0.1",
             "--port", str(gport), "--log-level", "warning", *many], cwd=ROOT, env=env,
            stdout=logs, stderr=logs, start_new_session=True))  # fmt: skip
        base = f"http://127.0.0.1:{gport}"
        wait_http(base + "/healthz", procs[-1])
        yield base
    finally:
        # Each process leads its own group (start_new_session): the whole group is
        # stopped, so uvicorn's worker processes and their matcher pools go with it (with
        # --workers, stopping the supervisor alone left a worker and its pool behind).
        for p in reversed(procs):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGTERM)
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(30)
            time.sleep(0.5)
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
            p.wait()
        logs.close()


def upload(client: httpx.Client, scene: Path, map_id: str) -> str:
    """Upload a rendered scene's photos and GCPs as a build; returns the job id."""
    photos = sorted((scene / "images").glob("*.jpg"))
    files = [("photos", (p.name, p.read_bytes(), "image/jpeg")) for p in photos]
    files.append(("gcp", ("gcp.csv", (scene / "ground_truth" / "gcp.csv").read_bytes())))
    r = client.post(f"/v1/maps/{map_id}/photosets", files=files, data={"mode": "build"})
    r.raise_for_status()
    return r.json()["job_id"]


def wait_job(
    client: httpx.Client, job_id: str, label: str, timeout: float = 7200, stages=None
) -> dict:
    deadline = time.monotonic() + timeout
    last = ""
    while time.monotonic() < deadline:
        job = client.get(f"/v1/jobs/{job_id}").json()
        if stages is not None and job["stage"] not in stages:
            stages.append(job["stage"])
        line = f"{label}: {job['state']} {job['stage']} {job['progress'] * 100:.0f}%"
        if line != last:
            print(line, file=sys.stderr, flush=True)
            last = line
        if job["state"] in ("succeeded", "failed"):
            return job
        time.sleep(1.0)
    raise RuntimeError(f"{label}: job {job_id} did not finish in {timeout} s")
