"""Two grow uploads of different photo sets on one map at once, with two workers: both
jobs succeed and the current version holds both sets' photos (before the map's lease and
compare-and-set publishing, the later publish silently dropped the earlier's photos)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest
from conftest import ROOT, stop_proc

from contracts import mapstore

pytestmark = pytest.mark.slow

MAP = "together"


@pytest.fixture(scope="module")
def second_worker(svc_stack, tmp_path_factory):
    """Another Celery worker on the stack's queue: two jobs can run at once."""
    log = tmp_path_factory.mktemp("worker2") / "worker2.log"
    with open(log, "wb") as f:
        proc = subprocess.Popen(
            [sys.executable, "-m", "celery", "-A", "workers.celery_app:app", "worker",
             "--pool", "solo", "-Q", "indoornav", "-n", f"second-{os.getpid()}@%h",
             "--without-gossip", "--without-mingle", "-l", "INFO"],
            cwd=ROOT, env=svc_stack.env, stdout=f, stderr=subprocess.STDOUT,
        )  # fmt: skip
    yield log
    stop_proc(proc, timeout=30)


def test_two_grows_at_once_keep_both_sets(svc_stack, svc_built_map, small_scene, second_worker):
    store = svc_stack.store()
    base = mapstore.fetch(store, svc_built_map["map_id"], None, second_worker.parent / "base")
    base_version = mapstore.publish(store, MAP, base, expected=None)
    base_stats = json.loads((base / "stats.json").read_text())

    # Two sets of the walk's photos under new names (a contributor photographing the same
    # shelves again): both register, so the final version must hold all of them.
    walk = sorted((small_scene / "images").glob("*.jpg"))
    sets = {
        tag: [(f"{tag}_{p.name}", p.read_bytes()) for p in walk[i::8]]
        for i, tag in ((0, "a"), (4, "b"))
    }
    with ThreadPoolExecutor(2) as pool:
        answers = list(pool.map(lambda s: svc_stack.upload(MAP, s, mode="grow"), sets.values()))
    assert all(r.status_code == 202 for r in answers), [r.text for r in answers]
    jobs = [svc_stack.wait_job(r.json()["job_id"], timeout=900) for r in answers]
    for job in jobs:
        assert job["state"] == "succeeded", f"{job['error']}\n{svc_stack.tail('worker')}"

    # One grew the base, the other grew the first one's version: nothing was dropped.
    grown = sorted((j["result"]["summary"]["grown_from"], j["result"]["version"]) for j in jobs)
    assert grown[0][0] == base_version and grown[1][0] == grown[0][1], grown
    m = httpx.get(
        f"{svc_stack.base_url}/v1/maps/{MAP}", headers=svc_stack.operator_headers, timeout=30
    ).json()
    assert m["current_version"] == grown[1][1]
    current = mapstore.fetch(store, MAP, None, second_worker.parent / "current")
    photos = {p["name"] for p in json.loads((current / "photos.json").read_text())}
    for tag, s in sets.items():
        missing = {n for n, _ in s} - photos
        assert not missing, f"set {tag}: {sorted(missing)} missing from the current version"
    n_new = sum(len(s) for s in sets.values())
    assert m["stats"]["photos_given"] == base_stats["photos_given"] + n_new
    assert m["stats"]["photos_registered"] > base_stats["photos_registered"]
