"""Celery tasks: each validates its message, then calls a plain handler.

Retries: only failures that may go away (the store or Redis unreachable) are retried, with
a back-off; a bad message or a pipeline error fails the job at once with its reason. Every
handler step is idempotent, so a retry or a redelivery (acks are late) redoes no harm.

A job whose map another job holds (contracts.mapstore.MapBusy) goes back on the queue and
is tried again a few seconds later, for as long as it takes: the worker meanwhile serves
other maps' jobs. Those waits do not count as failed attempts.
"""

from __future__ import annotations

import logging
from typing import Any

import redis
from celery import Celery, Task
from pydantic import BaseModel, ValidationError

from contracts.mapstore import MapBusy
from contracts.queue import (
    TASK_BUILD,
    TASK_GROW,
    TASK_MERGE,
    TASK_NAVIGATION,
    TASK_REFRESH,
    JobRecords,
    QueueUnavailable,
)
from contracts.schemas import BuildJobMessage, MergeJobMessage, NavigationJobMessage
from contracts.settings import get_settings
from contracts.storage import StorageError
from workers import handlers

log = logging.getLogger(__name__)

TRANSIENT = (StorageError, redis.ConnectionError, redis.TimeoutError, QueueUnavailable)
MAX_RETRIES = 3  # transient failures of one job; counted in the task's `failures` argument


BUSY_RETRY_S = 3


def _run(
    task: Task,
    message: dict[str, Any],
    schema: type[BaseModel],
    handler,
    failures: int,
    waited: bool,
) -> None:
    settings = get_settings()
    records = JobRecords.from_settings(settings)
    job_id = str(message.get("job_id") or task.request.id)
    try:
        msg = schema.model_validate(message)
    except ValidationError as exc:
        if records.get(job_id) is not None:
            records.fail(job_id, f"invalid job message: {exc.errors()[:3]}")
        log.error("invalid job message %s: %s", job_id, exc)
        return
    ctx = handlers.JobContext(records=records, job_id=job_id)
    try:
        handler(msg, ctx, settings)
    except handlers.JobCancelled:
        log.info("job %s cancelled", job_id)
    except handlers.JobFailed as exc:
        records.fail(job_id, str(exc))
    except MapBusy as exc:
        if not waited:
            ctx.log(f"waiting: {exc}")
        again = {"args": [message], "kwargs": {"failures": failures, "waited": True}}
        raise task.retry(**again, countdown=BUSY_RETRY_S) from exc
    except TRANSIENT as exc:
        if failures < MAX_RETRIES:
            countdown = 2 ** (failures + 1)
            ctx.log(f"attempt {failures + 1} hit {exc!r}; retrying in {countdown} s")
            again = {"args": [message], "kwargs": {"failures": failures + 1, "waited": waited}}
            raise task.retry(exc=exc, **again, countdown=countdown) from exc
        records.fail(job_id, f"gave up after {MAX_RETRIES + 1} attempts: {exc}")
    except Exception as exc:
        log.exception("job %s failed", job_id)
        records.fail(job_id, f"{type(exc).__name__}: {exc}")


def register(app: Celery) -> None:
    @app.task(name=TASK_BUILD, bind=True, acks_late=True, max_retries=None)
    def build_map(self: Task, message: dict[str, Any], failures: int = 0, waited: bool = False):
        _run(self, message, BuildJobMessage, handlers.run_build, failures, waited)

    @app.task(name=TASK_GROW, bind=True, acks_late=True, max_retries=None)
    def grow_map(self: Task, message: dict[str, Any], failures: int = 0, waited: bool = False):
        _run(self, message, BuildJobMessage, handlers.run_build, failures, waited)

    @app.task(name=TASK_REFRESH, bind=True, acks_late=True, max_retries=None)
    def refresh_map(self: Task, message: dict[str, Any], failures: int = 0, waited: bool = False):
        _run(self, message, BuildJobMessage, handlers.run_build, failures, waited)

    @app.task(name=TASK_NAVIGATION, bind=True, acks_late=True, max_retries=None)
    def build_navigation(
        self: Task, message: dict[str, Any], failures: int = 0, waited: bool = False
    ):
        _run(self, message, NavigationJobMessage, handlers.run_navigation, failures, waited)

    @app.task(name=TASK_MERGE, bind=True, acks_late=True, max_retries=None)
    def merge_maps(self: Task, message: dict[str, Any], failures: int = 0, waited: bool = False):
        _run(self, message, MergeJobMessage, handlers.run_merge, failures, waited)
