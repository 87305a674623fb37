"""Faults (issue 9), with real processes: a Celery worker killed in the middle of a build,
Redis restarted in the middle of a job, the S3 server stopped during an upload, a new map
version swapped in while localisation runs.

The first three run on a stack of their own (a redis-server with its append-only file, a
moto S3 server, the gateway under uvicorn, Celery workers started and killed here), so
the shared session fixtures are not disturbed; a job's message is redelivered when its
worker dies after `INDOORNAV_JOB_VISIBILITY_TIMEOUT_S`, set short here. The swap runs on
the shared stack and a copy of its small map.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import httpx
import psutil
import pytest
import redis
from conftest import ROOT, VENV_BIN, free_port, stop_proc, wait_port

from contracts import mapstore
from contracts.queue import JobRecords
from contracts.settings import DEV_OPERATOR_TOKEN, DEV_UPLOAD_TOKEN
from contracts.storage import S3Store, StorageError

pytestmark = pytest.mark.slow

UP = {"Authorization": f"Bearer {DEV_UPLOAD_TOKEN}"}
OP = {"Authorization": f"Bearer {DEV_OPERATOR_TOKEN}"}
BUCKET = "faults"
VISIBILITY_S = 8


class FaultStack:
    """Processes this module starts, each stopped or killed by its own PID."""

    def __init__(self, d: Path):
        self.d = d
        self.redis_port, self.s3_port, self.api_port = free_port(), free_port(), free_port()
        self.redis_proc: subprocess.Popen | None = None
        self.s3_proc: subprocess.Popen | None = None
        self.gateway: subprocess.Popen | None = None
        self.workers: list[subprocess.Popen] = []
        (d / "redis").mkdir()
        self.env = {
            **{k: v for k, v in os.environ.items() if not k.startswith("INDOORNAV_")},
            "RAY_AUTH_MODE": "disabled",
            "INDOORNAV_HOME": str(d / "home"),
            "INDOORNAV_STORE": "s3",
            "INDOORNAV_S3_ENDPOINT": f"127.0.0.1:{self.s3_port}",
            "INDOORNAV_S3_ACCESS_KEY": "test",
            "INDOORNAV_S3_SECRET_KEY": "test",
            "INDOORNAV_S3_BUCKET": BUCKET,
            "INDOORNAV_REDIS_URL": f"redis://127.0.0.1:{self.redis_port}/0",
            "INDOORNAV_QUEUE_NAME": "faults",
            "INDOORNAV_JOB_VISIBILITY_TIMEOUT_S": str(VISIBILITY_S),
            "INDOORNAV_VERSION_POLL_S": "0.2",
        }
        self.base = f"http://127.0.0.1:{self.api_port}"

    # Redis with its append-only file fsynced on every write, as production keeps it
    # (docker-compose.yml: appendonly yes), so that a restart loses nothing.
    def start_redis(self) -> None:
        self.redis_proc = subprocess.Popen(
            ["redis-server", "--port", str(self.redis_port), "--bind", "127.0.0.1",
             "--appendonly", "yes", "--appendfsync", "always", "--save", "",
             "--dir", str(self.d / "redis")],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        wait_port(self.redis_port, self.redis_proc, "redis-server")

    def restart_redis(self) -> float:
        """SIGTERM (Redis flushes and exits), then the same port and directory again;
        returns how long it was away."""
        t0 = time.monotonic()
        assert self.redis_proc is not None
        self.redis_proc.terminate()
        self.redis_proc.wait(30)
        self.start_redis()
        return time.monotonic() - t0

    def start_s3(self) -> None:
        env = {**os.environ, "AWS_ACCESS_KEY_ID": "test", "AWS_SECRET_ACCESS_KEY": "test"}
        self.s3_proc = subprocess.Popen(
            [str(VENV_BIN / "moto_server"), "-H", "127.0.0.1", "-p", str(self.s3_port)],
            cwd=self.d, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        wait_port(self.s3_port, self.s3_proc, "moto_server")

    def stop_s3(self) -> None:
        assert self.s3_proc is not None
        self.s3_proc.kill()
        self.s3_proc.wait(10)

    def store(self) -> S3Store:
        return S3Store(f"127.0.0.1:{self.s3_port}", "test", "test", BUCKET)

    def records(self) -> JobRecords:
        return JobRecords(
            redis.Redis.from_url(self.env["INDOORNAV_REDIS_URL"], decode_responses=True)
        )

    def start_gateway(self) -> None:
        log = open(self.d / "gateway.log", "ab")  # noqa: SIM115 (closed with the process)
        self.gateway = subprocess.Popen(
            [sys.executable, "-m", "uvicorn", "services.gateway:app", "--host", "127.0.0.1",
             "--port", str(self.api_port)],
            cwd=ROOT, env=self.env, stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip
        wait_port(self.api_port, self.gateway, "gateway")

    def start_worker(self, name: str) -> subprocess.Popen:
        log = open(self.d / f"{name}.log", "ab")  # noqa: SIM115
        w = subprocess.Popen(
            [sys.executable, "-m", "celery", "-A", "workers.celery_app:app", "worker",
             "--pool", "solo", "-Q", "faults", "-n", f"{name}-{uuid.uuid4().hex[:6]}@%h",
             "--without-gossip", "--without-mingle", "-l", "INFO"],
            cwd=ROOT, env=self.env, stdout=log, stderr=subprocess.STDOUT,
            start_new_session=True,  # its own process group: killed with all it started
        )  # fmt: skip
        self.workers.append(w)
        return w

    def kill_worker(self, w: subprocess.Popen) -> list[int]:
        """SIGKILL the worker and everything it started (Ray's processes), as a machine
        that loses power would; returns the PIDs killed."""
        family = [w.pid] + [c.pid for c in psutil.Process(w.pid).children(recursive=True)]
        os.killpg(w.pid, signal.SIGKILL)
        for pid in family[1:]:  # any that left the group
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        w.wait(30)
        deadline = time.monotonic() + 30
        while any(psutil.pid_exists(p) and psutil.Process(p).status() != psutil.STATUS_ZOMBIE
                  for p in family[1:]) and time.monotonic() < deadline:  # fmt: skip
            time.sleep(0.2)
        return family

    def tail(self, name: str, n: int = 30) -> str:
        p = self.d / f"{name}.log"
        return "\n".join(p.read_text(errors="replace").splitlines()[-n:]) if p.exists() else ""

    def stop(self) -> None:
        for w in self.workers:
            if w.poll() is None:
                with contextlib.suppress(ProcessLookupError, psutil.NoSuchProcess):
                    self.kill_worker(w)
        for p in (self.gateway, self.s3_proc, self.redis_proc):
            if p is not None:
                stop_proc(p, timeout=20)


@pytest.fixture(scope="module")
def faults(tmp_path_factory):
    if shutil.which("redis-server") is None or not (VENV_BIN / "moto_server").exists():
        pytest.skip("redis-server and moto_server are needed")
    stack = FaultStack(tmp_path_factory.mktemp("faults"))
    try:
        stack.start_redis()
        stack.start_s3()
        stack.start_gateway()
        yield stack
    finally:
        stack.stop()


def _photos(scene: Path, start: int, n: int) -> list[tuple[str, bytes]]:
    paths = sorted((scene / "images").glob("*.jpg"))[start : start + n]
    return [(p.name, p.read_bytes()) for p in paths]


def _upload(base: str, map_id: str, photos, timeout: float = 120) -> httpx.Response:
    files = [("photos", (n, d, "image/jpeg")) for n, d in photos]
    return httpx.post(f"{base}/v1/maps/{map_id}/photosets", files=files, data={"mode": "build"},
                      headers=UP, timeout=timeout)  # fmt: skip


def _job(base: str, job_id: str) -> dict:
    return httpx.get(f"{base}/v1/jobs/{job_id}", headers=UP, timeout=30).json()


def _wait(stack: FaultStack, job_id: str, until, timeout: float, what: str) -> dict:
    deadline = time.monotonic() + timeout
    job: dict = {}
    while time.monotonic() < deadline:
        try:
            job = _job(stack.base, job_id)
        except httpx.HTTPError:
            job = {}
        if job and until(job):
            return job
        time.sleep(0.25)
    logs = "\n".join(stack.tail(w) for w in ("worker-a", "worker-b"))
    raise AssertionError(f"{what}: not reached in {timeout} s: {job}\n{logs}")


class VersionWatch(threading.Thread):
    """Reads the store as a service does, every 0.2 s: every version it can see (listed,
    or named by CURRENT) must be whole, i.e. hold every file of its manifest."""

    def __init__(self, store: S3Store, map_id: str):
        super().__init__(daemon=True)
        self.store, self.map_id = store, map_id
        self.stop = threading.Event()
        self.seen: set[str] = set()
        self.partial: list[str] = []
        self.reads = 0

    def run(self) -> None:
        import json

        while True:
            # A read that starts after stop was set: a version published just before the
            # job said it succeeded is seen even when stop follows within one period.
            last = self.stop.is_set()
            try:
                visible = set(mapstore.versions(self.store, self.map_id))
                cur = mapstore.current(self.store, self.map_id)
                if cur is not None:
                    visible.add(cur)
                for v in visible - self.seen:
                    prefix = f"maps/{self.map_id}/versions/{v}/"
                    keys = set(self.store.list(prefix))
                    try:
                        files = json.loads(self.store.get_bytes(prefix + "manifest.json"))["files"]
                    except Exception as exc:
                        self.partial.append(f"{v}: no manifest ({exc})")
                        continue
                    missing = [f for f in files if prefix + f not in keys]
                    if missing:
                        self.partial.append(f"{v}: missing {missing[:3]}")
                    else:
                        self.seen.add(v)
                self.reads += 1
            except StorageError:
                pass
            if last:
                break
            self.stop.wait(0.2)


def test_worker_killed_mid_build_job_retried_no_partial_version(faults, small_scene):
    """SIGKILL the worker (and its Ray) in the middle of a build: the unacknowledged
    message comes back, another worker retries the job to success, and a reader of the
    store never sees a half-written version."""
    store = faults.store()
    watch = VersionWatch(store, "killed")
    watch.start()
    a = faults.start_worker("worker-a")
    r = _upload(faults.base, "killed", _photos(small_scene, 0, 14))
    assert r.status_code == 202, r.text
    job_id = r.json()["job_id"]
    mid = _wait(faults, job_id, lambda j: j["stage"].startswith("build:") and j["progress"] > 0.1,
                240, "build under way")  # fmt: skip
    killed = faults.kill_worker(a)
    assert len(killed) > 1  # the worker and the Ray processes it had started
    assert all(not psutil.pid_exists(p) or psutil.Process(p).status() == psutil.STATUS_ZOMBIE
               for p in killed)  # fmt: skip
    after_kill = _job(faults.base, job_id)
    assert after_kill["state"] == "running" and after_kill["attempts"] == 1
    assert mapstore.current(store, "killed") is None

    faults.start_worker("worker-b")
    done = _wait(faults, job_id, lambda j: j["state"] in ("succeeded", "failed"), 420, "retry")
    watch.stop.set()
    watch.join(5)
    assert done["state"] == "succeeded", (done["error"], faults.tail("worker-b"))
    assert done["attempts"] >= 2
    assert any("attempt 2:" in line for line in done["log"]), done["log"]
    assert mid["stage"].startswith("build:")
    assert watch.partial == [], watch.partial
    assert watch.reads > 20 and watch.seen == {done["result"]["version"]} == {"0001"}
    assert mapstore.versions(store, "killed") == ["0001"]
    assert mapstore.current(store, "killed") == "0001"


_SLOW_PUBLISH = """
import sys, time
from contracts.storage import S3Store
from contracts import mapstore
from pipeline import mapbundle

class Slow(S3Store):  # the real store, each write followed by a pause (a slow link)
    def put_file(self, key, path):
        super().put_file(key, path); print(key, flush=True); time.sleep(0.4)
    def put_bytes(self, key, data):
        super().put_bytes(key, data); print(key, flush=True); time.sleep(0.4)

endpoint, map_id, bundle = sys.argv[1:4]
mapstore.publish(Slow(endpoint, "test", "test", "faults"), map_id, bundle)
"""


def test_publish_killed_midway_leaves_no_visible_version(faults, small_scene, tmp_path):
    """A process publishing a version is SIGKILLed after a few of its objects: readers
    see no version at all; publishing again makes the next number, whole."""
    store = faults.store()
    if mapstore.current(store, "killed") is None:  # run alone: make the map first
        if not any(w.poll() is None for w in faults.workers):
            faults.start_worker("worker-b")
        r = _upload(faults.base, "killed", _photos(small_scene, 0, 14))
        _wait(faults, r.json()["job_id"], lambda j: j["state"] == "succeeded", 420, "build")
    bundle = mapstore.fetch(store, "killed", None, tmp_path / "bundle")
    watch = VersionWatch(store, "half")
    watch.start()
    pub = subprocess.Popen(
        [sys.executable, "-c", _SLOW_PUBLISH, f"127.0.0.1:{faults.s3_port}", "half", str(bundle)],
        cwd=ROOT, env=faults.env, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    written = [pub.stdout.readline().strip() for _ in range(3)]
    pub.kill()
    pub.wait(10)
    time.sleep(1.0)  # a few more reads by the watcher
    assert all(k.startswith("maps/half/versions/0001/") for k in written), written
    assert len(list(store.list("maps/half/versions/0001/"))) >= 3  # half of it is there
    assert mapstore.versions(store, "half") == [] and mapstore.current(store, "half") is None
    assert mapstore.publish(store, "half", bundle) == "0002"  # the retry: a new number
    time.sleep(1.0)
    watch.stop.set()
    watch.join(5)
    assert watch.partial == [], watch.partial
    assert watch.seen == {"0002"} and mapstore.versions(store, "half") == ["0002"]


def test_redis_restart_mid_job_loses_no_job(faults, small_scene):
    """Restart Redis while one job runs and another waits in the queue: both finish,
    with their records (state, log) intact."""
    records = faults.records()
    if not any(w.poll() is None for w in faults.workers):
        faults.start_worker("worker-b")
    r = _upload(faults.base, "restart-1", _photos(small_scene, 14, 12))
    assert r.status_code == 202, r.text
    running = r.json()["job_id"]
    r = _upload(faults.base, "restart-2", _photos(small_scene, 26, 12))
    assert r.status_code == 202, r.text
    queued = r.json()["job_id"]
    _wait(faults, running, lambda j: j["stage"].startswith("build:"), 240, "first job building")
    assert _job(faults.base, queued)["state"] == "queued"
    before = {j: records.get(j) for j in (running, queued)}

    away = faults.restart_redis()
    assert away < 10
    # The API rides out the restart: the record is there, and a new upload is accepted.
    assert _job(faults.base, running)["created_at"] == before[running].created_at
    late = _upload(faults.base, "restart-3", _photos(small_scene, 0, 3))
    assert late.status_code == 202, late.text

    for job_id in (running, queued):
        done = _wait(faults, job_id, lambda j: j["state"] in ("succeeded", "failed"), 480,
                     f"job {job_id}")  # fmt: skip
        assert done["state"] == "succeeded", (done["error"], faults.tail("worker-b"))
        assert done["log"][: len(before[job_id].log)] == before[job_id].log  # history kept
    assert mapstore.current(faults.store(), "restart-1") is not None
    assert mapstore.current(faults.store(), "restart-2") is not None
    r = httpx.post(f"{faults.base}/v1/jobs/{late.json()['job_id']}/cancel", headers=OP, timeout=30)
    assert r.status_code in (200, 409)  # a small set: cancelled, or already failed/done


def test_s3_stopped_during_upload_is_503_and_nothing_acknowledged(faults):
    """The S3 server goes away while a photo set is being stored: the answer is a 503,
    no job id, no job record, nothing queued. Once it is back, uploads are taken."""
    import badphotos as bp

    store = faults.store()
    r = redis.Redis.from_url(faults.env["INDOORNAV_REDIS_URL"], decode_responses=True)
    queued_before = r.llen("faults")
    photos = [(f"{i:04d}.jpg", bp.jpeg(320, 240, i)) for i in range(250)]
    stopped = threading.Event()

    def stop_midway() -> None:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            try:
                if len(list(store.list("maps/s3-down/photos/"))) >= 10:
                    break
            except StorageError:
                pass
            time.sleep(0.02)
        faults.stop_s3()
        stopped.set()

    killer = threading.Thread(target=stop_midway, daemon=True)
    killer.start()
    resp = _upload(faults.base, "s3-down", photos, timeout=300)
    killer.join(130)
    assert stopped.is_set()
    assert resp.status_code == 503, resp.text
    body = resp.json()
    assert "job_id" not in body and "object store" in body["detail"]
    assert "not accepted" in body["detail"]
    assert faults.records().list(map_id="s3-down") == []
    assert r.llen("faults") == queued_before

    faults.start_s3()  # a fresh, empty server: make the bucket as minio-init would
    S3Store(f"127.0.0.1:{faults.s3_port}", "test", "test", BUCKET)
    again = _upload(faults.base, "s3-back", photos[:3])
    assert again.status_code == 202, again.text
    assert len(list(faults.store().list("maps/s3-back/photos/"))) == 3


def test_version_swap_under_localize_load_fails_no_query(svc_stack, svc_built_map, small_scene):
    """Two clients localise without pause while new versions of the map are published:
    every answer is a 200 and found, and each client moves to the new version."""
    import json

    store = svc_stack.store()
    bundle = svc_stack.env["INDOORNAV_HOME"] + f"/swap-{uuid.uuid4().hex[:6]}"
    mapstore.fetch(store, svc_built_map["map_id"], None, bundle)
    m = f"swap-{uuid.uuid4().hex[:6]}"
    mapstore.publish(store, m, bundle)
    qs = json.loads((small_scene / "ground_truth" / "queries.json").read_text())
    photos = [(small_scene / "queries" / q["name"]).read_bytes() for q in qs
              if q["variant"] == "mapping"][:3]  # fmt: skip
    url = f"{svc_stack.base_url}/v1/maps/{m}/localize"
    answers: dict[int, list[tuple[int, str | None, bool]]] = {0: [], 1: []}
    stop = threading.Event()

    def client(i: int) -> None:
        with httpx.Client(timeout=180) as c:
            k = 0
            while not stop.is_set():
                rr = c.post(
                    url, files={"image": ("q.jpg", photos[(i + k) % len(photos)], "image/jpeg")}
                )
                body = rr.json() if rr.headers.get("content-type") == "application/json" else {}
                answers[i].append(
                    (rr.status_code, body.get("map_version"), bool(body.get("found")))
                )
                k += 1

    def seen(v: str, n: int = 2) -> bool:
        return all(sum(1 for _, ver, _ in answers[i] if ver == v) >= n for i in answers)

    threads = [threading.Thread(target=client, args=(i,)) for i in answers]
    for t in threads:
        t.start()
    try:
        for version in ("0002", "0003"):
            deadline = time.monotonic() + 240
            while not seen(f"{int(version) - 1:04d}") and time.monotonic() < deadline:
                time.sleep(0.2)
            assert mapstore.publish(store, m, bundle) == version
        deadline = time.monotonic() + 240
        while not seen("0003") and time.monotonic() < deadline:
            time.sleep(0.2)
    finally:
        stop.set()
        for t in threads:
            t.join(240)
    every = [a for i in answers for a in answers[i]]
    assert every and all(code == 200 for code, _, _ in every), [a for a in every if a[0] != 200]
    assert all(found for _, _, found in every), every
    for i in answers:
        order = [int(v) for _, v, _ in answers[i]]
        assert order == sorted(order), order  # never back to an older version
        assert {1, 2, 3} <= set(order), order
    # An operator deletes the copy: it is gone for the services too.
    r = httpx.delete(
        f"{svc_stack.base_url}/v1/maps/{m}", headers=svc_stack.operator_headers, timeout=60
    )
    assert r.status_code == 200, r.text
    assert list(store.list(f"maps/{m}/")) == []
    time.sleep(0.5)  # > INDOORNAV_VERSION_POLL_S of the stack
    q = httpx.post(url, files={"image": ("q.jpg", photos[0], "image/jpeg")}, timeout=60)
    assert q.status_code == 404
