"""The job queue: Celery on Redis, used by task *name* only, plus job records in Redis.

Services call `JobQueue.submit(...)`, which writes a job record and sends the task by name
(`send_task`), so they never import worker code. Workers report stage, progress, log lines
and the outcome through `JobRecords`; the API and the dashboard read the same records.
Celery's own result backend is not used: a job record outlives a task's retries and says
why a job failed in words an operator can read.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
import uuid
from typing import TYPE_CHECKING, Any

import redis
from celery import Celery
from pydantic import BaseModel
from redis.backoff import ExponentialBackoff
from redis.retry import Retry

from contracts.schemas import JobKind, JobPublic, LocalizationStats

if TYPE_CHECKING:
    from contracts.settings import Settings

TASK_BUILD = "indoornav.build_map"
TASK_GROW = "indoornav.grow_map"
TASK_REFRESH = "indoornav.refresh_map"
TASK_NAVIGATION = "indoornav.build_navigation"
TASK_MERGE = "indoornav.merge_maps"
TASK_FOR_KIND: dict[str, str] = {
    "build": TASK_BUILD,
    "grow": TASK_GROW,
    "refresh": TASK_REFRESH,
    "navigation": TASK_NAVIGATION,
    "merge": TASK_MERGE,
}

_PREFIX = "indoornav"
_LOG_KEEP = 1000  # lines of log kept per job
_LAT_KEEP = 2000  # latency samples kept per map
_RECENT_KEEP = 20


class QueueUnavailable(RuntimeError):
    """Redis (the broker and the job records) cannot be reached."""


def require_redis_url(settings: Settings) -> str:
    if not settings.redis_url:
        raise QueueUnavailable(
            "no Redis configured: set INDOORNAV_REDIS_URL (or use `indoornav serve`, "
            "which launches one)"
        )
    return settings.redis_url


def make_celery(settings: Settings, main: str = "indoornav") -> Celery:
    """A Celery app configured for our jobs; the worker adds its tasks to the same config."""
    app = Celery(main, broker=require_redis_url(settings))
    app.conf.update(
        task_serializer="json",
        accept_content=["json"],
        task_ignore_result=True,
        # Late acks + reject on lost worker: a job whose worker dies is delivered again, which
        # is safe because every step of a job is idempotent.
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        worker_prefetch_multiplier=1,
        task_default_queue=settings.queue_name,
        broker_transport_options={
            "visibility_timeout": settings.job_visibility_timeout_s,
            # Look for messages of lost workers every 10 s (kombu's default scans every
            # 10th look, ~100 s): a dead worker's job is back within the timeout + 10 s.
            "unacked_restore_interval": 10,
            "unacked_restore_throttle": 1,
        },
        broker_connection_retry_on_startup=True,
        # Sending a job rides out a Redis restart (about 10 s) before the upload says 503.
        task_publish_retry_policy={
            "max_retries": 12,
            "interval_start": 0.1,
            "interval_step": 0.5,
            "interval_max": 1.0,
        },
        worker_hijack_root_logger=False,
    )
    return app


def redis_client(settings: Settings) -> redis.Redis:
    """A client that rides out a Redis restart: a command that meets a dropped connection
    is retried with back-off for about 10 s before it fails (then QueueUnavailable / 503
    in a service, a retried task in a worker)."""
    return redis.Redis.from_url(
        require_redis_url(settings),
        decode_responses=True,
        socket_connect_timeout=2,
        socket_timeout=10,
        retry=Retry(ExponentialBackoff(cap=1.0, base=0.05), retries=14),
        retry_on_error=[redis.ConnectionError, redis.TimeoutError],
        health_check_interval=15,
    )


class JobRecords:
    """State, stage, progress, log and outcome of every job, in Redis hashes and lists."""

    def __init__(self, r: redis.Redis):
        self.r = r

    @classmethod
    def from_settings(cls, settings: Settings) -> JobRecords:
        return cls(redis_client(settings))

    @staticmethod
    def _key(job_id: str) -> str:
        return f"{_PREFIX}:job:{job_id}"

    def create(
        self,
        kind: JobKind,
        map_id: str,
        job_id: str | None = None,
        message: dict[str, Any] | None = None,
    ) -> JobPublic:
        job_id = job_id or uuid.uuid4().hex
        now = time.time()
        fields = {
            "job_id": job_id,
            "kind": kind,
            "map_id": map_id,
            "state": "queued",
            "stage": "queued",
            "progress": "0",
            "attempts": "0",
            "created_at": repr(now),
            "updated_at": repr(now),
        }
        if message is not None:
            # Kept so that an operator can retry the job as it was sent.
            fields["message"] = json.dumps(message)
        try:
            with self.r.pipeline() as p:
                p.hset(self._key(job_id), mapping=fields)
                p.zadd(f"{_PREFIX}:jobs", {job_id: now})
                p.zadd(f"{_PREFIX}:jobs:{map_id}", {job_id: now})
                p.execute()
        except redis.RedisError as exc:
            raise QueueUnavailable(f"redis: {exc}") from exc
        self.log(job_id, f"queued {kind} job for map {map_id}")
        job = self.get(job_id)
        assert job is not None
        return job

    def get(self, job_id: str) -> JobPublic | None:
        try:
            with self.r.pipeline() as p:
                p.hgetall(self._key(job_id))
                p.lrange(self._key(job_id) + ":log", 0, -1)
                h, log = p.execute()
        except redis.RedisError as exc:
            raise QueueUnavailable(f"redis: {exc}") from exc
        if not h:
            return None
        return JobPublic(
            job_id=h["job_id"],
            kind=h["kind"],
            map_id=h["map_id"],
            state=h["state"],
            stage=h.get("stage", ""),
            progress=float(h.get("progress", 0)),
            log=log,
            result=json.loads(h["result"]) if h.get("result") else None,
            error=h.get("error") or None,
            attempts=int(h.get("attempts", 0)),
            created_at=float(h["created_at"]),
            updated_at=float(h["updated_at"]),
            started_at=float(h["started_at"]) if h.get("started_at") else None,
            finished_at=float(h["finished_at"]) if h.get("finished_at") else None,
        )

    def list(self, limit: int = 50, map_id: str | None = None) -> list[JobPublic]:
        key = f"{_PREFIX}:jobs:{map_id}" if map_id else f"{_PREFIX}:jobs"
        ids = self.r.zrevrange(key, 0, max(0, limit - 1))
        jobs = [self.get(i) for i in ids]
        return [j for j in jobs if j is not None]

    def _set(self, job_id: str, **fields: Any) -> None:
        fields["updated_at"] = repr(time.time())
        self.r.hset(self._key(job_id), mapping={k: str(v) for k, v in fields.items()})

    def log(self, job_id: str, line: str) -> None:
        stamp = time.strftime("%H:%M:%S", time.gmtime())
        key = self._key(job_id) + ":log"
        with self.r.pipeline() as p:
            p.rpush(key, f"{stamp} {line}")
            p.ltrim(key, -_LOG_KEEP, -1)
            p.execute()

    def start(self, job_id: str) -> int:
        """Mark a job running (again, on a retry); returns the attempt number."""
        attempts = self.r.hincrby(self._key(job_id), "attempts", 1)
        self._set(job_id, state="running", started_at=repr(time.time()))
        self.r.hdel(self._key(job_id), "error")
        return int(attempts)

    def progress(self, job_id: str, stage: str, progress: float, line: str | None = None) -> None:
        self._set(job_id, stage=stage, progress=f"{min(1.0, max(0.0, progress)):.4f}")
        if line:
            self.log(job_id, line)

    def succeed(self, job_id: str, result: dict[str, Any]) -> None:
        self._set(
            job_id,
            state="succeeded",
            stage="done",
            progress="1",
            result=json.dumps(result),
            finished_at=repr(time.time()),
        )
        self.log(job_id, "succeeded")

    def fail(self, job_id: str, error: str) -> None:
        self._set(job_id, state="failed", error=error, finished_at=repr(time.time()))
        self.log(job_id, f"failed: {error}")

    # --- job control (operators) -----------------------------------------------------

    def cancel(self, job_id: str) -> None:
        """Mark a queued or running job cancelled: a worker drops it when it picks it up,
        or stops at the next step of a running one, and never publishes it."""
        self.r.hset(self._key(job_id), "cancelled", "1")
        self.fail(job_id, "cancelled by an operator")

    def is_cancelled(self, job_id: str) -> bool:
        return self.r.hget(self._key(job_id), "cancelled") == "1"

    def message(self, job_id: str) -> dict[str, Any] | None:
        raw = self.r.hget(self._key(job_id), "message")
        return json.loads(raw) if raw else None

    def requeue(self, job_id: str, why: str) -> None:
        """A failed (or cancelled) job back to queued, its history kept."""
        self.r.hdel(self._key(job_id), "cancelled", "error", "finished_at", "result")
        self._set(job_id, state="queued", stage="queued", progress="0")
        self.log(job_id, why)


class JobQueue:
    """What a service uses to start a job: a record, then the task sent by name."""

    def __init__(self, settings: Settings):
        self.celery = make_celery(settings, main="indoornav-client")
        self.records = JobRecords.from_settings(settings)

    def submit(self, kind: JobKind, map_id: str, message: BaseModel, job_id: str) -> JobPublic:
        body = message.model_dump(mode="json")
        job = self.records.create(kind, map_id, job_id=job_id, message=body)
        self._send(kind, body, task_id=job_id)
        return job

    def retry(self, job: JobPublic) -> None:
        """Send a failed job's message again (a new task id, the same job id: the worker
        reuses what the earlier attempts finished)."""
        body = self.records.message(job.job_id)
        if body is None:
            raise ValueError(f"job {job.job_id} has no recorded message to send again")
        self.records.requeue(job.job_id, "retried by an operator")
        self._send(job.kind, body, task_id=uuid.uuid4().hex)

    def _send(self, kind: str, body: dict[str, Any], task_id: str) -> None:
        try:
            self.celery.send_task(TASK_FOR_KIND[kind], args=[body], task_id=task_id)
        except Exception as exc:  # kombu raises its own connection errors
            with contextlib.suppress(redis.RedisError):
                self.records.fail(body["job_id"], f"could not enqueue: {exc}")
            raise QueueUnavailable(f"could not enqueue job: {exc}") from exc


class LocalizationStatsRecorder:
    """Counts and latencies of /localize answers per map (never the photos)."""

    def __init__(self, r: redis.Redis):
        self.r = r

    def record(
        self,
        map_id: str,
        *,
        found: bool | None,
        latency_ms: float,
        inliers: int | None = None,
        reason: str | None = None,
        map_version: str | None = None,
    ) -> None:
        key = f"{_PREFIX}:loc:{map_id}"
        outcome = "rejected" if found is None else ("found" if found else "not_found")
        entry = json.dumps(
            {
                "t": round(time.time(), 3),
                "outcome": outcome,
                "latency_ms": round(latency_ms, 1),
                "inliers": inliers,
                "reason": reason,
                "map_version": map_version,
            }
        )
        with self.r.pipeline() as p:
            p.hincrby(key, "queries", 1)
            p.hincrby(key, outcome, 1)
            if found is not None:
                p.lpush(key + ":lat", f"{latency_ms:.3f}")
                p.ltrim(key + ":lat", 0, _LAT_KEEP - 1)
            p.lpush(key + ":recent", entry)
            p.ltrim(key + ":recent", 0, _RECENT_KEEP - 1)
            p.execute()

    def get(self, map_id: str) -> LocalizationStats:
        key = f"{_PREFIX}:loc:{map_id}"
        with self.r.pipeline() as p:
            p.hgetall(key)
            p.lrange(key + ":lat", 0, -1)
            p.lrange(key + ":recent", 0, -1)
            h, lat, recent = p.execute()
        found, not_found = int(h.get("found", 0)), int(h.get("not_found", 0))
        lats = sorted(float(x) for x in lat)

        def pct(q: float) -> float | None:
            if not lats:
                return None
            # Nearest-rank percentile: no interpolation between two real samples.
            i = min(len(lats) - 1, max(0, math.ceil(q * len(lats)) - 1))
            return round(lats[i], 1)

        answered = found + not_found
        return LocalizationStats(
            queries=int(h.get("queries", 0)),
            found=found,
            not_found=not_found,
            rejected=int(h.get("rejected", 0)),
            success_ratio=round(found / answered, 4) if answered else None,
            latency_ms_p50=pct(0.50),
            latency_ms_p95=pct(0.95),
            recent=[json.loads(x) for x in recent],
        )
