"""Both object-store backends behave the same: local directory and S3, on moto's server
and on a real one (MinIO, the server docker-compose.yml deploys, at the same version)
where scripts/setup.sh has built it (tests/conftest.py, real_s3_server)."""

from __future__ import annotations

import uuid

import pytest

from contracts.settings import Settings
from contracts.storage import LocalStore, NotFound, ObjectStore, S3Store, open_store

S3_SERVERS = ["moto", "minio"]


def _s3_server(request, name: str) -> tuple[str, str, str]:
    """(endpoint, access key, secret key) of that S3 server."""
    if name == "moto":
        return request.getfixturevalue("s3_endpoint"), "test", "test"
    return request.getfixturevalue("real_s3_server")(name)


@pytest.fixture(params=["local", *(f"s3-{n}" for n in S3_SERVERS)])
def store(request, tmp_path) -> ObjectStore:
    if request.param == "local":
        return LocalStore(tmp_path / "store")
    endpoint, access, secret = _s3_server(request, request.param.removeprefix("s3-"))
    # A fresh bucket per test keeps the tests independent on one server.
    return S3Store(endpoint, access, secret, f"t-{uuid.uuid4().hex[:12]}")


def test_put_get_exists_delete(store: ObjectStore):
    store.put_bytes("maps/a/photos/p1/0001.jpg", b"\xff\xd8jpeg")
    assert store.exists("maps/a/photos/p1/0001.jpg")
    assert store.get_bytes("maps/a/photos/p1/0001.jpg") == b"\xff\xd8jpeg"
    store.put_bytes("maps/a/photos/p1/0001.jpg", b"v2")  # overwrite
    assert store.get_bytes("maps/a/photos/p1/0001.jpg") == b"v2"
    store.delete("maps/a/photos/p1/0001.jpg")
    assert not store.exists("maps/a/photos/p1/0001.jpg")
    with pytest.raises(NotFound):
        store.get_bytes("maps/a/photos/p1/0001.jpg")
    store.delete("maps/a/never-there")  # deleting nothing is not an error


def test_list_is_sorted_and_prefix_scoped(store: ObjectStore):
    for k in ["maps/b/CURRENT", "maps/a/versions/0002/x", "maps/a/versions/0001/y", "other/z"]:
        store.put_bytes(k, k.encode())
    assert list(store.list("maps/a/")) == ["maps/a/versions/0001/y", "maps/a/versions/0002/x"]
    assert list(store.list("maps/")) == [
        "maps/a/versions/0001/y",
        "maps/a/versions/0002/x",
        "maps/b/CURRENT",
    ]
    assert list(store.list("maps/c/")) == []
    assert len(list(store.list())) == 4


def test_dir_round_trip(store: ObjectStore, tmp_path):
    src = tmp_path / "src"
    (src / "model").mkdir(parents=True)
    (src / "model" / "images.bin").write_bytes(b"\x00" * 1000)
    (src / "summary.json").write_text("{}")
    keys = store.put_dir("maps/a/versions/0001", src)
    assert keys == ["maps/a/versions/0001/model/images.bin", "maps/a/versions/0001/summary.json"]
    out = store.get_dir("maps/a/versions/0001", tmp_path / "out")
    assert (out / "model" / "images.bin").read_bytes() == b"\x00" * 1000
    assert (out / "summary.json").read_text() == "{}"


@pytest.mark.parametrize("key", ["", "/abs", "a//b", "a/../b", "a/./b"])
def test_bad_keys_are_refused(store: ObjectStore, key: str):
    with pytest.raises(ValueError):
        store.put_bytes(key, b"x")


@pytest.mark.parametrize("server", S3_SERVERS)
def test_open_store_follows_settings(request, tmp_path, server):
    s3_endpoint, access, secret = _s3_server(request, server)
    local = open_store(Settings(home=tmp_path))
    assert isinstance(local, LocalStore) and local.root == tmp_path
    s3 = open_store(
        Settings(store="s3", s3_endpoint=s3_endpoint, s3_access_key=access,
                 s3_secret_key=secret, s3_bucket="from-settings")
    )  # fmt: skip
    s3.put_bytes("k", b"v")
    assert isinstance(s3, S3Store) and s3.get_bytes("k") == b"v"
