"""Photos read from the object store by key (contracts/photos.py), in the Ray tasks
themselves: a build's photos need no directory shared between the nodes.

- StorePhoto pickles small, without a client, its S3 secret out of its repr, and opens one
  store client per process and config;
- features extracted on a local Ray from photos that are only in an S3 server (moto): every
  photo read in the Ray worker processes (the driver never opened the store), named by its
  key; a damaged object is reported as corrupt and a missing one as unreadable, not fatal;
- the mapper's staging writes a store photo's bytes into its own directory, links a path;
- the job's photo step checks the set in the store, keeps no photo on disk, hands back
  StorePhoto objects and does not read the set again when the job is retried.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import badphotos as bp
import pytest

from contracts import photos as cphotos
from contracts.photos import StoreConfig, StorePhoto, store_for
from contracts.settings import Settings
from contracts.storage import LocalStore, S3Store
from pipeline.mapping.build import resolve_photos, stage_images
from pipeline.mapping.features import FeatureOptions, extract_features

BUCKET = "photos-from-store"
SECRET = "photo-test-secret-7f3a"


@pytest.fixture(scope="module")
def s3_config(s3_endpoint) -> StoreConfig:
    S3Store(s3_endpoint, "test", SECRET, BUCKET)  # creates the bucket
    return StoreConfig.from_settings(
        Settings(store="s3", s3_endpoint=s3_endpoint, s3_access_key="test",
                 s3_secret_key=SECRET, s3_bucket=BUCKET)
    )  # fmt: skip


def test_a_store_photo_pickles_small_and_keeps_its_secret_out_of_repr(s3_config, tmp_path):
    photo = StorePhoto.of("maps/m/photos/set1/0001.jpg", s3_config)
    assert photo.name == "0001.jpg" and str(photo) == "maps/m/photos/set1/0001.jpg"
    store_for(s3_config)  # a client is cached in this process: it must not travel
    data = pickle.dumps(photo)
    assert len(data) < 600 and b"urllib3" not in data and b"Minio" not in data
    assert pickle.loads(data) == photo
    assert SECRET not in repr(photo) and SECRET not in repr(s3_config)

    local = StoreConfig.from_settings(Settings(home=tmp_path / "home"))
    assert local == StoreConfig("local", root=str((tmp_path / "home").resolve()))
    assert store_for(local) is store_for(StoreConfig("local", root=local.root))
    assert isinstance(store_for(local), LocalStore)


def test_features_come_from_the_store_in_the_ray_tasks(
    s3_config, ray_running, small_scene, tmp_path
):
    writer = S3Store(s3_config.endpoint, "test", SECRET, BUCKET)
    images = sorted((small_scene / "images").glob("*.jpg"))[:6]
    keys = []
    for p in images:
        keys.append(f"maps/m/photos/set1/{p.name}")
        writer.put_bytes(keys[-1], p.read_bytes())
    writer.put_bytes("maps/m/photos/set1/zz_damaged.jpg", bp.truncated(images[0].read_bytes()))
    keys += ["maps/m/photos/set1/zz_damaged.jpg", "maps/m/photos/set1/zz_gone.jpg"]
    # This process's clients forgotten: afterwards the cache shows who opened the store.
    cphotos._stores.clear()

    items = resolve_photos([StorePhoto.of(k, s3_config) for k in keys])
    assert [n for n, _ in items] == [Path(k).name for k in keys]
    ext = extract_features(items, FeatureOptions(max_long_side=640, max_num_features=512))

    assert [f.name for f in ext.features] == [p.name for p in images]
    assert [f.path for f in ext.features] == keys[:6]  # where each was read: its key
    assert all(len(f.keypoints) >= 50 for f in ext.features)
    why = {f.name: f.reason for f in ext.failures}
    assert why["zz_damaged.jpg"].startswith("corrupt: ")
    assert why["zz_gone.jpg"].startswith("unreadable: NotFound")
    # Every photo was read by the Ray worker processes: this one never opened the store.
    assert s3_config not in cphotos._stores

    # The mapper stages its own copies (on its node) from the store; a path is linked.
    stage = tmp_path / "images"
    stage_images([*items[:2], ("local.jpg", images[2])], stage)
    assert (stage / images[0].name).read_bytes() == images[0].read_bytes()
    assert not (stage / images[0].name).is_symlink()
    assert (stage / "local.jpg").is_symlink()
    assert (stage / "local.jpg").resolve() == images[2].resolve()
    assert sorted(p.name for p in stage.iterdir()) == sorted(
        [images[0].name, images[1].name, "local.jpg"]
    )


class _Records:
    """What JobContext needs of JobRecords, in memory."""

    def __init__(self):
        self.lines: list[str] = []

    def log(self, job_id: str, line: str) -> None:
        self.lines.append(line)

    def progress(self, job_id, stage, progress, line=None) -> None:
        if line:
            self.lines.append(line)

    def is_cancelled(self, job_id: str) -> bool:
        return False


class _CountingStore(S3Store):
    gets = 0

    def get_bytes(self, key: str) -> bytes:
        type(self).gets += 1
        return super().get_bytes(key)


def test_the_job_checks_photos_in_the_store_and_keeps_none_on_disk(
    s3_config, small_scene, tmp_path
):
    from workers import handlers

    store = _CountingStore(s3_config.endpoint, "test", SECRET, BUCKET)
    good = sorted((small_scene / "images").glob("*.jpg"))[:3]
    keys = []
    for p in good:
        keys.append(f"maps/j/photos/s/{p.name}")
        store.put_bytes(keys[-1], p.read_bytes())
    keys.append("maps/j/photos/s/bad.jpg")
    store.put_bytes(keys[-1], b"hello")
    records = _Records()
    ctx = handlers.JobContext(records=records, job_id="job-1")
    dest = tmp_path / "scratch" / "jobs" / "job-1" / "photos"

    photos, skipped = handlers.fetch_photos(store, keys, dest, ctx, 0.0, 0.1, config=s3_config)
    assert photos == [StorePhoto.of(k, s3_config) for k in keys[:3]]
    assert [s["name"] for s in skipped] == ["bad.jpg"]
    assert photos[0].read_bytes() == good[0].read_bytes()
    # Nothing of the photos on disk: the job's scratch holds the check's record only.
    assert [p.name for p in dest.iterdir()] == ["checked.json"]
    assert sum(line.startswith("skipped bad.jpg") for line in records.lines) == 1

    # A retried job: the same answer from the record, the store not read again.
    _CountingStore.gets = 0
    again = handlers.fetch_photos(store, keys, dest, ctx, 0.0, 0.1, config=s3_config)
    assert again == (photos, skipped) and _CountingStore.gets == 0
    assert sum(line.startswith("skipped bad.jpg") for line in records.lines) == 2

    # Without a config, only a local store can say how the tasks open it.
    with pytest.raises(TypeError, match="StoreConfig"):
        handlers.fetch_photos(store, keys, tmp_path / "other", ctx, 0.0, 0.1)
    local = LocalStore(tmp_path / "home")
    local.put_bytes(keys[0], good[0].read_bytes())
    got, _ = handlers.fetch_photos(local, keys[:1], tmp_path / "l", ctx, 0.0, 0.1)
    assert got == [StorePhoto.of(keys[0], StoreConfig.for_local(local))]
