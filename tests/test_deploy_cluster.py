"""The docker-compose topology launched as processes (deploy/local_cluster.py), standing in
for `docker compose up`: two Ray nodes on loopback (`ray start --head`, then `ray start
--address`), two Celery workers with distinct hostnames, the services under uvicorn, a
real Redis and the S3 server. An end-to-end build of the small scene and a localisation
over HTTP run on it, and the recorded data proves the spread:

- no directory is shared: every process has its own scratch, temporary and home
  directories, and the photos are only in the S3 server (moto keeps them in memory); while
  the build extracts and matches, no photo file is in any Ray node's directories nor in
  the Celery workers' scratch (the mapper's own staged copies, in its worker's temporary
  directory, aside), so the Ray tasks read the photos from the store;
- the build report (report.json of the published version, read back from the store) lists
  the feature-extraction and matching tasks per Ray node: both nodes ran both kinds. The
  first build has the cluster to itself until it has matched (the second job is sent
  when it is mapping), and pipeline/parallel.py spreads tasks over the nodes, so this
  holds on every run;
- each Celery worker's own log names the job it received: a second job, sent while the
  first one keeps its worker busy, was taken by the other worker.
"""

from __future__ import annotations

import importlib.util
import json
import re
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from contracts.storage import S3Store

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
RAY_CLI = Path(sys.executable).parent / "ray"
ARTIFACTS = Path(__file__).parent / "artifacts"
BUCKET = "deploy-e2e"


def _launcher():
    spec = importlib.util.spec_from_file_location(
        "local_cluster", ROOT / "deploy" / "local_cluster.py"
    )
    mod = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("local_cluster", mod)  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return sys.modules["local_cluster"]


@pytest.fixture(scope="module")
def cluster(redis_url, s3_endpoint, tmp_path_factory):
    if not RAY_CLI.exists():
        pytest.skip(f"the ray CLI is not installed ({RAY_CLI}); pip install 'ray[default]'")
    lc = _launcher()
    d = tmp_path_factory.mktemp("deploy")
    env = {
        "INDOORNAV_HOME": str(d / "home"),
        "INDOORNAV_STORE": "s3",
        "INDOORNAV_S3_ENDPOINT": s3_endpoint,
        "INDOORNAV_S3_ACCESS_KEY": "test",
        "INDOORNAV_S3_SECRET_KEY": "test",
        "INDOORNAV_S3_BUCKET": BUCKET,
        "INDOORNAV_VERSION_POLL_S": "0.2",
    }
    # Its own queue: other tests' workers may share this Redis.
    config = lc.ClusterConfig(redis_url=redis_url, env=env, queue="deploy-e2e")
    c = lc.LocalCluster(config, work=d).start()
    try:
        yield c
    finally:
        c.stop()


def _contributor() -> dict[str, str]:
    """The upload token the cluster's services read (their environment is this one's)."""
    from contracts.settings import Settings

    return {"Authorization": f"Bearer {Settings().upload_token.get_secret_value()}"}


def _upload(api: str, map_id: str, photos: list[Path], gcp: Path | None = None) -> str:
    files = [("photos", (p.name, p.read_bytes(), "image/jpeg")) for p in photos]
    if gcp is not None:
        files.append(("gcp", ("gcp.csv", gcp.read_bytes(), "text/csv")))
    r = httpx.post(
        f"{api}/v1/maps/{map_id}/photosets", files=files, data={"mode": "build"}, timeout=120,
        headers=_contributor(),
    )  # fmt: skip
    assert r.status_code == 202, r.text
    return r.json()["job_id"]


def _job(api: str, job_id: str) -> dict:
    return httpx.get(f"{api}/v1/jobs/{job_id}", timeout=10, headers=_contributor()).json()


def _wait(cluster, job_id: str, states: tuple[str, ...], timeout: float) -> dict:
    api = cluster.url("api")
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = _job(api, job_id)
        if job["state"] in states:
            return job
        if job["state"] == "failed":
            raise AssertionError(f"job failed: {job['error']}")
        time.sleep(0.5)
    logs = "\n".join(cluster.tail(f"worker{i}", 20) for i in (1, 2))
    raise AssertionError(f"job {job_id} not {states} in {timeout:.0f} s:\n{logs}")


# Stages of a build job up to and including matching (workers/handlers.py's names).
_UP_TO_MATCHING = {"queued", "download", "build", "build:features", "build:retrieval",
                   "build:matching"}  # fmt: skip


def _wait_past_matching(cluster, job_id: str, timeout: float) -> dict:
    """Until the build has matched (it maps, or later) or succeeded."""
    api = cluster.url("api")
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = _job(api, job_id)
        if job["state"] == "failed":
            raise AssertionError(f"job failed: {job['error']}")
        if job["state"] == "succeeded" or (
            job["state"] == "running" and job["stage"] not in _UP_TO_MATCHING
        ):
            return job
        time.sleep(0.5)
    raise AssertionError(f"job {job_id} did not get past matching in {timeout:.0f} s")


class PhotoWatch:
    """Samples, until stopped, the files in the directories where the Ray tasks could
    otherwise have found a job's photos: every Ray node's own directories and the Celery
    workers' scratch (INDOORNAV_WORK_DIR; the mapper stages its copies in its TMPDIR)."""

    def __init__(self, cluster, names: set[str]):
        self.names = names
        self.dirs = [cluster.work / "nodes" / p.name for p in cluster.procs
                     if p.name.startswith("ray-")]  # fmt: skip
        self.dirs += [cluster.work / "nodes" / f"worker{i}" / "scratch"
                      for i in range(1, len(cluster.worker_names) + 1)]  # fmt: skip
        self.found: set[str] = set()
        self.samples = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            for d in self.dirs:
                try:
                    files = list(d.rglob("*"))
                except OSError:  # a directory went away while it was walked
                    continue
                for p in files:
                    if p.name in self.names or p.name.removesuffix(".part") in self.names:
                        self.found.add(str(p))
            self.samples += 1
            self._stop.wait(0.3)

    def __enter__(self) -> PhotoWatch:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


def _taken_by(cluster, job_id: str) -> list[str]:
    """The Celery workers whose log says they received this job's task."""
    pat = re.compile(rf"Task indoornav\.\w+\[{job_id}\] received")
    return [
        name
        for i, name in enumerate(cluster.worker_names, start=1)
        if pat.search((cluster.work / "logs" / f"worker{i}.log").read_text(errors="replace"))
    ]


def test_build_and_localize_spread_over_the_cluster(cluster, small_scene):
    api, loc = cluster.url("api"), cluster.url("localize")
    images = sorted((small_scene / "images").glob("*.jpg"))
    gcp = small_scene / "ground_truth" / "gcp.csv"

    # Each process's directories are its own (deploy/local_cluster.py).
    dirs = [Path(d) for d in cluster.describe()["dirs"].values()]
    assert len({d.resolve() for d in dirs}) == len(dirs) == len(cluster.procs)
    assert all(not (a != b and a.is_relative_to(b)) for a in dirs for b in dirs)
    for name in ("ray-head", "ray-worker-1"):
        assert (cluster.work / "nodes" / name / "scratch").is_dir()

    # Job 1: the whole small scene, alone on the cluster until it has matched. While it
    # runs (solo pool, one job at a time), job 2, a small second map, can only be taken
    # by the other worker.
    with PhotoWatch(cluster, {p.name for p in images}) as watch:
        mall = _upload(api, "mall", images, gcp)
        _wait_past_matching(cluster, mall, timeout=900)
    assert watch.samples >= 3, watch.samples
    assert not watch.found, f"photos on a node's disk: {sorted(watch.found)[:5]}"
    annex = _upload(api, "annex", images[:10])
    annex_job = _wait(cluster, annex, ("succeeded",), timeout=400)
    mall_job = _wait(cluster, mall, ("succeeded",), timeout=400)

    took_mall, took_annex = _taken_by(cluster, mall), _taken_by(cluster, annex)
    assert len(took_mall) == 1 and len(took_annex) == 1, (took_mall, took_annex)
    assert {*took_mall, *took_annex} == set(cluster.worker_names)

    # Where the Ray tasks of the build ran, from its report in the published version.
    store = S3Store(cluster.config.env["INDOORNAV_S3_ENDPOINT"], "test", "test", BUCKET)
    version = mall_job["result"]["version"]
    report = json.loads(store.get_bytes(f"maps/mall/versions/{version}/report.json"))
    ray_info = report["ray"]
    assert ray_info["address"] == cluster.ray_address
    assert ray_info["cpus"] == 2  # one CPU on each of the two nodes
    nodes = set(ray_info["nodes"])
    assert len(nodes) == 2
    for task in ("extract_chunk", "match_chunk"):
        per_node = ray_info["tasks_by_node"][task]
        assert set(per_node) == nodes, f"{task} ran on {per_node}, cluster nodes {nodes}"
        assert all(n >= 1 for n in per_node.values())
    assert mall_job["result"]["summary"]["photos_registered"] >= 40
    assert annex_job["result"]["summary"]["photos_registered"] >= 5

    # Localise photos of the scene over HTTP on the localisation service.
    queries = json.loads((small_scene / "ground_truth" / "queries.json").read_text())
    q = next(q for q in queries if q["variant"] == "mapping")
    data = (small_scene / "queries" / q["name"]).read_bytes()
    r = httpx.post(
        f"{loc}/v1/maps/mall/localize",
        files={"image": (q["name"], data, "image/jpeg")},
        timeout=180,
    )
    assert r.status_code == 200, r.text
    answer = r.json()
    assert answer["found"] is True, answer
    assert answer["map_version"] == version
    err = float(np.linalg.norm(np.subtract(answer["position"], q["position"])))
    assert err < 0.5, f"{q['name']} localised {err:.2f} m from the truth"

    # The build report is what deploy/README.md's cost per photo is measured from.
    ARTIFACTS.mkdir(exist_ok=True)
    (ARTIFACTS / "deploy_cluster_report.json").write_text(
        json.dumps(
            {
                "mall": {
                    "report": report,
                    "job": {k: mall_job[k] for k in ("started_at", "finished_at")},
                },
                "annex_photos": 10,
                "localize": answer,
                "taken_by": {"mall": took_mall, "annex": took_annex},
            },
            indent=2,
        )
    )
