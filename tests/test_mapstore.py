"""A map's place in the store (contracts/mapstore.py), on the local directory and on S3
servers (moto, MinIO, versitygw): conditional writes, versions claimed by racing publishers, CURRENT moved by
compare-and-set, the map's lease, POIs written by concurrent writers."""

from __future__ import annotations

import json
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from contracts import mapstore
from contracts.storage import LocalStore, NotFound, S3Store
from pipeline import mapbundle


@pytest.fixture(params=["local", "s3-moto", "s3-minio", "s3-versitygw"])
def store(request, tmp_path):
    """The local directory, moto's S3 server and MinIO (what docker-compose.yml deploys)
    where scripts/setup.sh has built it."""
    if request.param == "s3-versitygw":
        # Measured: 16 threads incrementing one object by If-Match gave 13 and 14, and 1 run
        # of 5 had two winners of one If-None-Match create: its checks and writes are not
        # atomic, so two publishers could claim one version. Not a server for map stores.
        pytest.skip("versitygw v1.7.0's conditional writes are not atomic under concurrency")
    if request.param == "local":
        return LocalStore(tmp_path / "store")
    name = request.param.removeprefix("s3-")
    if name == "moto":
        endpoint, access, secret = request.getfixturevalue("s3_endpoint"), "test", "test"
    else:
        endpoint, access, secret = request.getfixturevalue("real_s3_server")(name)
    return S3Store(endpoint, access, secret, f"mapstore-{time.monotonic_ns()}")


def _bundle(d: Path, tag: str) -> Path:
    """A bundle-shaped directory whose files all carry `tag`."""
    (d / "model").mkdir(parents=True)
    (d / "model" / "images.bin").write_bytes(f"model-{tag}".encode())
    (d / "stats.json").write_text(json.dumps({"tag": tag}))
    (d / "manifest.json").write_text(json.dumps({"schema": mapbundle.SCHEMA, "tag": tag}))
    return d


def test_conditional_writes(store):
    assert store.put_if("maps/x/CURRENT", b"0001", None)
    assert not store.put_if("maps/x/CURRENT", b"0002", None)  # exists already
    data, tag = store.get_tagged("maps/x/CURRENT")
    assert data == b"0001"
    assert store.put_if("maps/x/CURRENT", b"0002", tag)
    assert not store.put_if("maps/x/CURRENT", b"0003", tag)  # the tag is stale now
    assert store.get_bytes("maps/x/CURRENT") == b"0002"
    with pytest.raises(NotFound):
        store.get_tagged("maps/x/none")
    assert not store.put_if("maps/x/none", b"1", tag)  # If-Match on nothing


def test_twenty_concurrent_publishes_are_twenty_versions(store, tmp_path):
    bundles = [_bundle(tmp_path / f"b{i}", f"t{i}") for i in range(20)]
    with ThreadPoolExecutor(20) as pool:
        got = list(pool.map(lambda b: mapstore.publish(store, "lib", b), bundles))
    assert len(set(got)) == 20
    assert mapstore.versions(store, "lib") == sorted(got, key=int)
    # Each version is one publisher's bundle, whole: nobody wrote into another's.
    seen = set()
    for version, b in zip(got, bundles, strict=True):
        tag = json.loads((b / "manifest.json").read_text())["tag"]
        d = mapstore.fetch(store, "lib", version, tmp_path / "got" / version)
        assert (d / "model" / "images.bin").read_bytes() == f"model-{tag}".encode()
        assert json.loads((d / "stats.json").read_text())["tag"] == tag
        manifest = json.loads((d / "manifest.json").read_text())
        assert (manifest["tag"], manifest["version"]) == (tag, version)
        seen.add(tag)
    assert len(seen) == 20
    assert mapstore.current(store, "lib") == max(got, key=int)  # never moved backwards


def test_current_moves_only_from_the_expected_version(store, tmp_path):
    v1 = mapstore.publish(store, "lib", _bundle(tmp_path / "a", "a"), expected=None)
    v2 = mapstore.publish(store, "lib", _bundle(tmp_path / "b", "b"), expected=v1)
    # A publisher that started from v1 finds CURRENT moved: its version is kept, whole,
    # but not made current, and it learns where CURRENT is now.
    with pytest.raises(mapstore.CurrentMoved) as moved:
        mapstore.publish(store, "lib", _bundle(tmp_path / "c", "c"), expected=v1)
    assert (moved.value.expected, moved.value.found) == (v1, v2)
    assert mapstore.current(store, "lib") == v2
    assert moved.value.version in mapstore.versions(store, "lib")
    with pytest.raises(mapstore.CurrentMoved):  # "no version yet" is a version too
        mapstore.publish(store, "lib", _bundle(tmp_path / "d", "d"), expected=None)


def test_an_operator_makes_an_earlier_version_current_again(store, tmp_path):
    """Rollback: CURRENT goes back to v1 and the choice is recorded; a job that started from
    v2 learns CURRENT moved instead of undoing it; a later publish moves on from v1."""
    v1 = mapstore.publish(store, "lib", _bundle(tmp_path / "a", "a"), expected=None)
    v2 = mapstore.publish(store, "lib", _bundle(tmp_path / "b", "b"), expected=v1)
    event = mapstore.make_current(store, "lib", v1, by="operator")
    assert mapstore.current(store, "lib") == v1
    assert (event["version"], event["previous"], event["by"]) == (v1, v2, "operator")
    with pytest.raises(mapstore.CurrentMoved):
        mapstore.publish(store, "lib", _bundle(tmp_path / "c", "c"), expected=v2)
    assert mapstore.current(store, "lib") == v1
    with pytest.raises(NotFound):  # only a complete version can be made current
        mapstore.make_current(store, "lib", "0099")
    mapstore.make_current(store, "lib", v2)  # forward again is a choice too
    assert [(h["version"], h["previous"]) for h in mapstore.history(store, "lib")] == [
        (v1, v2),
        (v2, v1),
    ]
    v4 = mapstore.publish(store, "lib", _bundle(tmp_path / "d", "d"), expected=v2)
    assert mapstore.current(store, "lib") == v4
    v5 = mapstore.publish(store, "lib", _bundle(tmp_path / "e", "e"))  # a build: replaces v4
    # Each version names the one it came from (its history is told against it), the one
    # left behind by CurrentMoved too.
    parents = {v: mapstore.parent(store, "lib", v) for v in mapstore.versions(store, "lib")}
    assert parents == {v1: None, v2: v1, "0003": v2, v4: v2, v5: v4}
    mapstore.delete_map(store, "lib")
    assert mapstore.history(store, "lib") == []


def test_a_live_fetch_leaves_out_what_only_grow_reads_until_asked(store, tmp_path):
    b = _bundle(tmp_path / "b", "b")
    assert set(mapstore.GROW_ONLY) == {mapbundle.DATABASE, mapbundle.RETRIEVAL}
    for name in mapstore.GROW_ONLY:
        (b / name).write_bytes(f"{name}-b".encode())
    v = mapstore.publish(store, "lib", b)
    live = mapstore.fetch(store, "lib", v, tmp_path / "live", live=True)
    assert (live / "model" / "images.bin").read_bytes() == b"model-b"
    assert json.loads((live / "manifest.json").read_text())["version"] == v
    assert not any((live / n).exists() for n in mapstore.GROW_ONLY)
    mapstore.fetch_files(store, "lib", v, [mapbundle.DATABASE], live)
    assert (live / mapbundle.DATABASE).read_bytes() == b"database.db-b"
    whole = mapstore.fetch(store, "lib", v, tmp_path / "whole")
    assert all((whole / n).read_bytes() == f"{n}-b".encode() for n in mapstore.GROW_ONLY)


def test_lease_excludes_renews_and_is_lost_by_a_dead_holder(store):
    a = mapstore.MapLock(store, "lib", "job-a", what="grow job", lease_s=1.2)
    b = mapstore.MapLock(store, "lib", "job-b", lease_s=1.2)
    a.acquire()
    with pytest.raises(mapstore.MapBusy, match="grow job"):
        b.acquire()
    time.sleep(2.0)  # longer than the lease: a's renewals keep it
    assert not b.try_acquire() and not a.lost
    a.release()
    assert b.try_acquire()
    b._stop.set()  # b "dies": nobody renews its lease, nobody releases it
    b._thread.join()
    c = mapstore.MapLock(store, "lib", "job-c", lease_s=1.2)
    assert not c.try_acquire()
    time.sleep(1.4)
    assert c.try_acquire()  # the dead holder lost it
    assert not b.renew() and b.lost
    b.release()  # a late release by the old holder undoes nothing of c's
    d = mapstore.MapLock(store, "lib", "job-d", lease_s=1.2)
    assert not d.try_acquire()
    c.release()
    assert d.try_acquire()
    d.release()


def test_one_holder_at_a_time_under_contention(store):
    inside, most = [0], [0]
    guard = threading.Lock()

    def job(i: int) -> None:
        lock = mapstore.MapLock(store, "lib", f"job-{i}", lease_s=5)
        lock.wait(60)
        with guard:
            inside[0] += 1
            most[0] = max(most[0], inside[0])
        time.sleep(0.05)
        with guard:
            inside[0] -= 1
        lock.release()

    with ThreadPoolExecutor(8) as pool:
        list(pool.map(job, range(8)))
    assert most[0] == 1


def test_concurrent_poi_writers_keep_every_poi(store):
    def add(i: int) -> None:
        poi = {"id": f"p{i}", "name": f"P {i}", "position": [i, 0, 0]}
        mapstore.update_pois(store, "lib", lambda ps: [*ps, poi])

    with ThreadPoolExecutor(16) as pool:
        list(pool.map(add, range(16)))
    assert sorted(p["id"] for p in mapstore.read_pois(store, "lib")) == sorted(
        f"p{i}" for i in range(16)
    )


def test_photoset_accepted_whole_or_not_at_all(store):
    photos = [mapstore.Photo(f"img_{i}.jpg", lambda i=i: b"jpeg%d" % i) for i in range(3)]
    msg = mapstore.accept_photoset(store, "lib", "build", photos, gcp=b"img_0.jpg,0,0,0\n")
    assert [k.rsplit("/", 1)[1] for k in msg.photo_keys] == ["img_0.jpg", "img_1.jpg", "img_2.jpg"]
    assert mapstore.photo_index(store, "lib")["img_1.jpg"] == msg.photo_keys[1]
    assert store.get_bytes(msg.gcp_key).startswith(b"img_0.jpg")

    def broken() -> bytes:
        raise OSError("disk gone")

    bad = [mapstore.Photo("a.jpg", lambda: b"a"), mapstore.Photo("b.jpg", broken)]
    with pytest.raises(OSError):
        mapstore.accept_photoset(store, "lib", "grow", bad)
    # Nothing of the failed set stayed behind.
    assert len(mapstore.photo_keys(store, "lib")) == 3


def test_a_map_is_listed_once_it_has_photos_or_a_version(store, tmp_path):
    # What a refused merge or build leaves (its expired lease, its job's result) and an
    # open upload session do not make a map.
    lock = mapstore.MapLock(store, "refused", "job-r")
    lock.acquire()
    lock.release()
    store.put_bytes(mapstore.Keys("refused").job("job-r"), b"{}")
    store.put_bytes("maps/pending/uploads/" + "0" * 32 + "/session.json", b"{}")
    assert mapstore.map_ids(store) == []
    mapstore.accept_photoset(store, "shot", "build", [mapstore.Photo("a.jpg", lambda: b"jpeg")])
    mapstore.publish(store, "built", _bundle(tmp_path / "b", "one"))
    assert mapstore.map_ids(store) == ["built", "shot"]
