"""Shared fixtures. Others add theirs here too: keep edits small and names unique."""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from indoornav.ports import free_port

ROOT = Path(__file__).resolve().parents[1]
VENV_BIN = Path(sys.executable).parent


def wait_port(port: int, proc: subprocess.Popen, what: str, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"{what} exited with code {proc.returncode}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.1)
    raise RuntimeError(f"{what} did not listen on port {port} within {timeout} s")


def stop_proc(proc: subprocess.Popen, timeout: float = 10.0) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture(scope="session")
def redis_url(tmp_path_factory) -> Iterator[str]:
    """A real redis-server on a free loopback port, no persistence; stopped afterwards."""
    exe = shutil.which("redis-server")
    if exe is None:
        pytest.skip("redis-server is not installed (scripts/setup.sh installs it)")
    port = free_port()
    d = tmp_path_factory.mktemp("redis")
    proc = subprocess.Popen(
        [exe, "--port", str(port), "--bind", "127.0.0.1", "--save", "", "--appendonly", "no",
         "--dir", str(d)],
        cwd=d, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        wait_port(port, proc, "redis-server")
        yield f"redis://127.0.0.1:{port}/0"
    finally:
        stop_proc(proc)


@pytest.fixture(scope="session")
def s3_endpoint(tmp_path_factory) -> Iterator[str]:
    """moto's standalone S3 server on a free loopback port ("host:port" for minio)."""
    exe = VENV_BIN / "moto_server"
    if not exe.exists():
        pytest.skip("moto_server is not installed (pip install moto[server])")
    port = free_port()
    d = tmp_path_factory.mktemp("moto")
    env = {**os.environ, "AWS_ACCESS_KEY_ID": "test", "AWS_SECRET_ACCESS_KEY": "test"}
    proc = subprocess.Popen(
        [str(exe), "-H", "127.0.0.1", "-p", str(port)],
        cwd=d, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        wait_port(port, proc, "moto_server")
        yield f"127.0.0.1:{port}"
    finally:
        stop_proc(proc)


# Real S3 servers, built from their Go modules by scripts/setup.sh into a cache outside the
# work tree (a fresh clone, as CI makes, reuses it): MinIO, at the version
# docker-compose.yml deploys (deploy/minio.Dockerfile). INDOORNAV_CACHE moves the cache.
S3_SERVERS_CACHE = (
    Path(os.environ.get("INDOORNAV_CACHE") or Path.home() / ".cache" / "indoornav") / "s3-servers"
)


@pytest.fixture(scope="session")
def real_s3_server(tmp_path_factory) -> Iterator:
    """`real_s3_server("minio")`: that server on a free loopback port,
    started once a session, as (endpoint "host:port", access key, secret key); the test
    is skipped when scripts/setup.sh has not built it ({S3_SERVERS_CACHE}/NAME/NAME)."""
    import urllib.request

    started: dict[str, tuple[str, str, str]] = {}
    procs: list[subprocess.Popen] = []
    access, secret = "indoornav-test", "indoornav-test-secret"

    def start(name: str) -> tuple[str, str, str]:
        if name in started:
            return started[name]
        if name != "minio":
            raise ValueError(f"no real S3 server {name!r}: scripts/setup.sh builds minio only")
        exe = S3_SERVERS_CACHE / name / name
        if not exe.exists():
            pytest.skip(f"{exe} is not built (scripts/setup.sh builds it with go)")
        port, d = free_port(), tmp_path_factory.mktemp(name)
        # As deploy/minio.Dockerfile runs it, on loopback.
        argv = [str(exe), "server", str(d / "data"), "--quiet", "--address",
                f"127.0.0.1:{port}", "--console-address", f"127.0.0.1:{free_port()}"]  # fmt: skip
        env = {"MINIO_ROOT_USER": access, "MINIO_ROOT_PASSWORD": secret,
               "MINIO_BROWSER": "off", "MINIO_UPDATE": "off"}  # fmt: skip
        health = "/minio/health/ready"
        log = open(d / "server.log", "wb")  # noqa: SIM115 (lives as long as the server)
        proc = subprocess.Popen(argv, cwd=d, env={**os.environ, **env}, stdout=log,
                                stderr=subprocess.STDOUT)  # fmt: skip
        procs.append(proc)
        wait_port(port, proc, name, timeout=60)
        deadline = time.monotonic() + 60
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}{health}", timeout=2):
                    break
            except OSError:
                if time.monotonic() > deadline or proc.poll() is not None:
                    raise RuntimeError(f"{name} is not ready: see {d / 'server.log'}") from None
                time.sleep(0.2)
        started[name] = (f"127.0.0.1:{port}", access, secret)
        return started[name]

    try:
        yield start
    finally:
        for p in procs:
            stop_proc(p)


SCENES = ROOT / "data" / "scenes"


def _scene(size: str, seed: int = 1) -> Path:
    """A rendered scene under data/scenes/<size>-<seed>, rendered on first use and reused
    afterwards (the render is deterministic for a seed)."""
    from pipeline.scene.generate import generate

    out = SCENES / f"{size}-{seed}"
    generate(out, seed=seed, size=size)
    return out


@pytest.fixture(scope="module")
def ray_running():
    """One local Ray for every build of a test module (starting it costs seconds); left
    running when something else started it."""
    from pipeline import parallel

    info = parallel.init()
    yield info
    if info.started_here:
        parallel.shutdown()


@pytest.fixture(scope="session")
def small_scene() -> Path:
    """The small rendered scene (seed 1): images/, queries/, ground_truth/ (docs/scene.md)."""
    return _scene("small", 1)


@pytest.fixture(scope="session")
def varied_scene() -> Path:
    """A varied rendered room (seed 1: 11.5 m x 8 m, 155 photos, an island of two plain
    low cabinets, a table with chairs against a wall; docs/scene.md). About 3 min to
    render on 2 cores, reused afterwards."""
    return _scene("varied", 1)


@pytest.fixture(scope="session")
def varied_bundle(varied_scene, tmp_path_factory) -> Path:
    """The varied room's photos, SIFT features matched and triangulated by pycolmap from
    the true poses (as `loc_small_bundle`; about 1 min)."""
    import json

    from pipeline.geometry import Pose
    from pipeline.localization.refmap import build_reference_map

    gt = varied_scene / "ground_truth"
    truth = json.loads((gt / "images.json").read_text())
    cam = json.loads((gt / "scene.json").read_text())["camera"]
    out = tmp_path_factory.mktemp("varied") / "bundle"
    build_reference_map(
        varied_scene / "images",
        out,
        known_poses={t["name"]: Pose.from_json(t["cam_from_world"]) for t in truth},
        sequential_overlap=5,
        max_num_features=4096,
        camera_model=cam["model"],
        camera_params=",".join(str(p) for p in cam["params"]),
    )
    return out


DATASETS = ROOT.parent / "shared" / "datasets"


# --- services stack (tests/test_services*.py, tests/test_dashboard*.py) ----------------


# The shared stack's secrets come from its environment, as in production (not the
# embedded development defaults).
SVC_UPLOAD_TOKEN = "test-upload-token-4f9a2c7e"
SVC_OPERATOR_TOKEN = "test-operator-token-8b1d6e3f"
SVC_QUEUE = "indoornav"  # the default queue, which the gateway sends to


class SvcStack:
    """Redis, the S3 server, a Celery worker and the gateway, as `indoornav serve` runs
    them, with the store on S3."""

    upload_headers = {"Authorization": f"Bearer {SVC_UPLOAD_TOKEN}"}
    operator_headers = {"Authorization": f"Bearer {SVC_OPERATOR_TOKEN}"}

    def __init__(self, base_url: str, env: dict[str, str], logs: dict[str, Path]):
        self.base_url = base_url
        self.env = env
        self.logs = logs

    def store(self):
        from contracts.storage import S3Store

        e = self.env
        return S3Store(e["INDOORNAV_S3_ENDPOINT"], "test", "test", e["INDOORNAV_S3_BUCKET"])

    def submit_stored(self, map_id: str, photos: dict[str, bytes]) -> str:
        """A build job of photos written straight into the store, bypassing the upload's
        checks (photos damaged in storage): what the worker does with them on its own."""
        import uuid

        from contracts.queue import JobQueue
        from contracts.schemas import BuildJobMessage
        from contracts.settings import Settings

        store, photoset = self.store(), f"direct-{uuid.uuid4().hex[:6]}"
        keys = []
        for name, data in photos.items():
            keys.append(f"maps/{map_id}/photos/{photoset}/{name}")
            store.put_bytes(keys[-1], data)
        job_id = uuid.uuid4().hex
        msg = BuildJobMessage(job_id=job_id, map_id=map_id, mode="build",
                              photoset_id=photoset, photo_keys=keys)  # fmt: skip
        JobQueue(Settings(redis_url=self.env["INDOORNAV_REDIS_URL"])).submit(
            "build", map_id, msg, job_id=job_id
        )
        return job_id

    @contextlib.contextmanager
    def worker_paused(self) -> Iterator[None]:
        """The stack's worker takes no new job inside the block (Celery's remote control:
        cancel_consumer, then add_consumer): a job queued in it stays queued until the block
        ends, whatever the machine's speed."""
        from contracts.queue import make_celery
        from contracts.settings import Settings

        app = make_celery(Settings(redis_url=self.env["INDOORNAV_REDIS_URL"]))
        dest = [self.worker_name]  # the reply of one worker ends the wait
        replies = app.control.cancel_consumer(SVC_QUEUE, destination=dest, reply=True,
                                              timeout=120)  # fmt: skip
        assert replies, f"the worker did not answer cancel_consumer:\n{self.tail('worker')}"
        try:
            yield
        finally:
            replies = app.control.add_consumer(SVC_QUEUE, destination=dest, reply=True,
                                               timeout=120)  # fmt: skip
            assert replies, f"the worker did not answer add_consumer:\n{self.tail('worker')}"

    def tail(self, name: str, n: int = 40) -> str:
        lines = self.logs[name].read_text(errors="replace").splitlines()
        return "\n".join(lines[-n:])

    def upload(self, map_id: str, photos: list[tuple[str, bytes]], gcp: bytes | None = None,
               mode: str = "build", headers: dict[str, str] | None = None):  # fmt: skip
        """A contributor's upload (the upload token unless `headers` says otherwise)."""
        import httpx

        files = [("photos", (name, data, "image/jpeg")) for name, data in photos]
        if gcp is not None:
            files.append(("gcp", ("gcp.csv", gcp, "text/csv")))
        return httpx.post(
            f"{self.base_url}/v1/maps/{map_id}/photosets", files=files, data={"mode": mode},
            timeout=120, headers=self.upload_headers if headers is None else headers,
        )  # fmt: skip

    def wait_job(self, job_id: str, timeout: float = 900.0) -> dict:
        import httpx

        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            job = httpx.get(
                f"{self.base_url}/v1/jobs/{job_id}", timeout=10, headers=self.upload_headers
            ).json()
            if job["state"] in ("succeeded", "failed"):
                return job
            time.sleep(0.5)
        raise AssertionError(f"job {job_id} not finished in {timeout} s:\n{self.tail('worker')}")


@pytest.fixture(scope="session")
def svc_stack(redis_url, s3_endpoint, tmp_path_factory) -> Iterator[SvcStack]:
    import httpx

    d = tmp_path_factory.mktemp("svc")
    env = {
        **os.environ,
        "RAY_AUTH_MODE": "disabled",
        "INDOORNAV_HOME": str(d / "home"),
        "INDOORNAV_STORE": "s3",
        "INDOORNAV_S3_ENDPOINT": s3_endpoint,
        "INDOORNAV_S3_ACCESS_KEY": "test",
        "INDOORNAV_S3_SECRET_KEY": "test",
        "INDOORNAV_S3_BUCKET": "svc-e2e",
        "INDOORNAV_REDIS_URL": redis_url,
        "INDOORNAV_VERSION_POLL_S": "0.2",
        "INDOORNAV_UPLOAD_TOKEN": SVC_UPLOAD_TOKEN,
        "INDOORNAV_OPERATOR_TOKEN": SVC_OPERATOR_TOKEN,
        # Many queries from one address (the tests): the limit has its own tests.
        "INDOORNAV_LOCALIZE_RATE_PER_MIN": "0",
    }
    logs = {"worker": d / "worker.log", "gateway": d / "gateway.log"}
    port = free_port()
    procs = []
    with open(logs["worker"], "wb") as wlog, open(logs["gateway"], "wb") as glog:
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "celery", "-A", "workers.celery_app:app", "worker",
             "--pool", "solo", "-Q", SVC_QUEUE, "-n", f"test-{os.getpid()}@%h",
             "--without-gossip", "--without-mingle", "-l", "INFO"],
            cwd=ROOT, env=env, stdout=wlog, stderr=subprocess.STDOUT,
        ))  # fmt: skip
        # The gateway's own temporary directory: tests check a query photo leaves nothing.
        (d / "gateway-tmp").mkdir()
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "uvicorn", "services.gateway:app", "--host", "127.0.0.1",
             "--port", str(port)],
            cwd=ROOT, env={**env, "TMPDIR": str(d / "gateway-tmp")}, stdout=glog,
            stderr=subprocess.STDOUT,
        ))  # fmt: skip
    stack = SvcStack(f"http://127.0.0.1:{port}", env, logs)
    stack.gateway_tmp = d / "gateway-tmp"
    stack.pids = {"worker": procs[0].pid, "gateway": procs[1].pid}
    stack.worker_name = f"test-{os.getpid()}@{socket.gethostname()}"  # what -n expands to
    try:
        wait_port(port, procs[1], "gateway")
        httpx.get(stack.base_url + "/healthz", timeout=10).raise_for_status()
        yield stack
    finally:
        for p in reversed(procs):
            stop_proc(p, timeout=30)


@pytest.fixture(scope="session")
def svc_build_job(svc_stack, small_scene) -> dict:
    """The small scene uploaded (plus one corrupt photo, which the upload refuses and the
    job reports) and its build job queued: the dashboard test watches it run, the
    end-to-end test uses its map."""
    photos = [(p.name, p.read_bytes()) for p in sorted((small_scene / "images").glob("*.jpg"))]
    photos.append(("zz_corrupt.jpg", b"\xff\xd8\xff\xe0 this is not a photo"))
    gcp = (small_scene / "ground_truth" / "gcp.csv").read_bytes()
    r = svc_stack.upload("small", photos, gcp=gcp)
    assert r.status_code == 202, r.text
    assert [x["name"] for x in r.json()["refused"]] == ["zz_corrupt.jpg"], r.text
    return {**r.json(), "photos_sent": len(photos)}


@pytest.fixture(scope="session")
def svc_built_map(svc_stack, svc_build_job) -> dict:
    """The finished build job of svc_build_job (waits for it)."""
    job = svc_stack.wait_job(svc_build_job["job_id"])
    assert job["state"] == "succeeded", f"{job['error']}\n{svc_stack.tail('worker')}"
    return job


# --- localisation (tests/test_localization*.py) ------------------------------------------


@pytest.fixture(scope="session")
def loc_small_bundle(small_scene, tmp_path_factory) -> Path:
    """A map bundle of the small scene for the localisation tests: SIFT, sequential matching
    and points triangulated from the true poses (pycolmap), plus the localisation index.
    Made once per session (~1 min); not the mapping step's build, so that these tests
    measure localisation alone."""
    import json

    from pipeline.geometry import Pose
    from pipeline.localization.index import build_index
    from pipeline.localization.refmap import build_reference_map

    gt = small_scene / "ground_truth"
    truth = json.loads((gt / "images.json").read_text())
    cam = json.loads((gt / "scene.json").read_text())["camera"]
    poses = {t["name"]: Pose.from_json(t["cam_from_world"]) for t in truth}
    out = tmp_path_factory.mktemp("loc") / "bundle"
    build_reference_map(
        small_scene / "images",
        out,
        known_poses=poses,
        sequential_overlap=5,
        max_num_features=4096,
        camera_model=cam["model"],
        camera_params=",".join(str(p) for p in cam["params"]),
    )
    build_index(out)
    return out


# --- services in this process (tests/test_security_*.py, tests/test_reliability_*.py) ------


@pytest.fixture
def inproc_app(redis_url, tmp_path, monkeypatch):
    """A factory of the gateway app in this process (Starlette's TestClient), on a local
    store under tmp_path and a queue no worker reads (jobs are queued for real and stay
    there), with INDOORNAV_* overrides: `with inproc_app(MAX_BODY_BYTES="100") as c: ...`.
    The settings of the process are restored afterwards."""
    import uuid

    from fastapi.testclient import TestClient

    from services.common import reset_caches

    queue = f"inproc-{uuid.uuid4().hex[:8]}"

    def make(client: tuple[str, int] = ("127.0.0.1", 50000), raise_errors: bool = True,
             **env: str):  # fmt: skip
        for k in list(os.environ):
            if k.startswith("INDOORNAV_"):
                monkeypatch.delenv(k)
        base = {"HOME": str(tmp_path / "home"), "REDIS_URL": redis_url, "QUEUE_NAME": queue,
                "LOCALIZE_RATE_PER_MIN": "0"}  # fmt: skip
        for k, v in {**base, **env}.items():
            monkeypatch.setenv(f"INDOORNAV_{k}", v)
        reset_caches()
        from services.gateway import create_app

        app = create_app()
        app.state.queue_name = queue
        return TestClient(app, client=client, raise_server_exceptions=raise_errors)

    yield make
    reset_caches()


@pytest.fixture(scope="session")
def svc_unknown_map(svc_stack, svc_built_map, tmp_path_factory) -> dict:
    """The small map published again as map "small-unknown", its floor plan with an
    `unknown` area (never seen by a camera) as the floor-plan builder writes it: one feature,
    left out of the walkable area and so out of the mesh (rebuilt from it). The area is the
    two room corners farthest from every camera, joined to whatever the builder already
    marked unknown (until it emits the kind, nothing), so that the test always has some.
    Returns {"map", "unknown" (shapely), "floorplan"}."""
    import json

    from shapely.geometry import Point, box, mapping
    from shapely.ops import unary_union

    from contracts import mapstore
    from pipeline.navigation import meshfile
    from pipeline.navigation.navmesh import NavMeshParams, build_navmesh
    from pipeline.navigation.views import Views

    store = svc_stack.store()
    d = tmp_path_factory.mktemp("unknown-map") / "bundle"
    mapstore.fetch(store, svc_built_map["map_id"], None, d)
    fp = json.loads((d / meshfile.FLOORPLAN).read_text())
    boundary, obstacles, walkable = meshfile.load_floorplan_geojson(fp)
    cams = Views.load(d / meshfile.VIEWS).centers[:, [0, 2]]
    x0, z0, x1, z1 = boundary.bounds
    side = 1.5
    corners = [box(x, z, x + side, z + side) for x in (x0, x1 - side) for z in (z0, z1 - side)]
    corners.sort(key=lambda c: -min(c.distance(Point(p)) for p in cams))
    seen = unary_union([o for o, _ in obstacles])
    corner_area = unary_union([c.intersection(boundary) for c in corners[:2]])
    unknown = unary_union([corner_area.difference(seen), meshfile.load_unknown(fp)])
    walkable = walkable.difference(unknown)
    keep = [f for f in fp["features"] if f["properties"].get("kind") not in ("walkable", "unknown")]
    fp["features"] = keep + [
        {"type": "Feature", "geometry": mapping(g),
         "properties": {"kind": k, "area_m2": round(g.area, 3)}}
        for k, g in (("walkable", walkable), ("unknown", unknown))
    ]  # fmt: skip
    (d / meshfile.FLOORPLAN).write_text(json.dumps(fp))
    radius = meshfile.load_navmesh(d / meshfile.NAVMESH).agent_radius_m
    mesh = build_navmesh(walkable, NavMeshParams(agent_radius_m=radius))
    meshfile.save_navmesh(mesh, d / meshfile.NAVMESH)
    map_id = "small-unknown"
    src = f"maps/{svc_built_map['map_id']}/photos/"
    for key in store.list(src):  # the instruction photos come from the map's uploads
        store.put_bytes(f"maps/{map_id}/photos/" + key[len(src) :], store.get_bytes(key))
    mapstore.publish(store, map_id, d)
    return {"map": map_id, "unknown": unknown, "floorplan": fp}


@pytest.fixture(scope="session")
def svc_versioned_map(svc_stack, svc_built_map, tmp_path_factory):
    """A factory: the small map published twice under a new map id (with its photos), for
    the rollback and history tests; returns (map id, [v1, v2]) with v2 current. v1's
    bundle says its last 3 photos were not registered and has no largest obstacle in its
    floor plan, so v2 added 3 photos and 1 obstacle footprint (`make.added` says which)."""
    import json

    from shapely.geometry import shape
    from shapely.ops import unary_union

    from contracts import mapstore
    from pipeline import mapbundle
    from pipeline.navigation.meshfile import FLOORPLAN

    store = svc_stack.store()
    d = tmp_path_factory.mktemp("versioned-map")
    full, less = d / "v2", d / "v1"
    mapstore.fetch(store, svc_built_map["map_id"], None, full)
    shutil.copytree(full, less)
    photos = json.loads((less / mapbundle.PHOTOS).read_text())
    reg = [p for p in photos if p["state"] == "registered"]
    for p in reg[-3:]:
        p["state"] = "unregistered"
    (less / mapbundle.PHOTOS).write_text(json.dumps(photos))
    fp = json.loads((less / FLOORPLAN).read_text())
    obs = [f for f in fp["features"] if f["properties"]["kind"] == "obstacle"]

    def own(f):  # what of an obstacle's footprint no other obstacle covers
        others = unary_union([shape(o["geometry"]) for o in obs if o is not f])
        return shape(f["geometry"]).difference(others).area

    largest = max(obs, key=own)
    fp["features"].remove(largest)
    (less / FLOORPLAN).write_text(json.dumps(fp))
    added = {"photos": sorted(p["name"] for p in reg[-3:]), "obstacle_m2": own(largest)}
    src = f"maps/{svc_built_map['map_id']}/photos/"

    def make(map_id: str) -> tuple[str, list[str]]:
        for key in store.list(src):  # the instruction photos come from the map's uploads
            store.put_bytes(f"maps/{map_id}/photos/" + key[len(src) :], store.get_bytes(key))
        v1 = mapstore.publish(store, map_id, less)
        return map_id, [v1, mapstore.publish(store, map_id, full, expected=v1)]

    make.added = added

    return make
