"""Job records, localisation statistics and the queue itself, on a real Redis and a real
Celery worker (no eager mode)."""

from __future__ import annotations

import uuid

import redis

from contracts.queue import JobRecords, LocalizationStatsRecorder


def test_job_record_life(redis_url):
    rec = JobRecords(redis.Redis.from_url(redis_url, decode_responses=True))
    job = rec.create("build", "lib")
    assert (job.state, job.progress, job.attempts) == ("queued", 0.0, 0)
    assert rec.start(job.job_id) == 1
    rec.progress(job.job_id, "build:features", 0.3, "features 10/50")
    mid = rec.get(job.job_id)
    assert (mid.state, mid.stage, mid.progress) == ("running", "build:features", 0.3)
    assert mid.log[-1].endswith("features 10/50")
    rec.fail(job.job_id, "no readable photo")
    assert rec.start(job.job_id) == 2  # a retry clears the previous failure
    assert rec.get(job.job_id).error is None
    rec.succeed(job.job_id, {"version": "0001"})
    done = rec.get(job.job_id)
    assert (done.state, done.progress, done.result) == ("succeeded", 1.0, {"version": "0001"})
    assert done.finished_at >= done.created_at
    assert [j.job_id for j in rec.list(map_id="lib")][0] == job.job_id
    assert rec.get("no-such-job") is None


def test_localization_stats(redis_url):
    stats = LocalizationStatsRecorder(redis.Redis.from_url(redis_url, decode_responses=True))
    m = f"m-{uuid.uuid4().hex[:8]}"
    for i in range(1, 21):  # latencies 10..200 ms
        stats.record(m, found=i % 4 != 0, latency_ms=10.0 * i, inliers=100)
    stats.record(m, found=None, latency_ms=1.0, reason="empty image")
    s = stats.get(m)
    assert (s.queries, s.found, s.not_found, s.rejected) == (21, 15, 5, 1)
    assert s.success_ratio == 0.75
    # Nearest rank: the 10th and the 19th of 20 sorted samples; rejected ones are not timed.
    assert (s.latency_ms_p50, s.latency_ms_p95) == (100.0, 190.0)
    assert s.recent[0]["outcome"] == "rejected" and "photo" not in s.recent[0]
