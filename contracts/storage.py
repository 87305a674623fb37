"""Object storage behind one interface.

Keys are '/'-separated strings (`maps/lib/versions/0003/model/images.bin`). A writer never
leaves a half-written object visible: the local backend writes to a temporary file and
renames it; publishing a map version writes every object first and the pointer last.
"""

from __future__ import annotations

import abc
import fcntl
import hashlib
import io
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from contracts.settings import Settings


class StorageError(Exception):
    """The store could not be reached or refused the operation."""


class NotFound(StorageError, KeyError):
    """No object under that key."""


def _check_key(key: str) -> str:
    parts = key.split("/")
    if not key or key.startswith("/") or any(p in ("", ".", "..") for p in parts):
        raise ValueError(f"invalid object key: {key!r}")
    return key


class ObjectStore(abc.ABC):
    @abc.abstractmethod
    def put_bytes(self, key: str, data: bytes) -> None: ...

    @abc.abstractmethod
    def get_bytes(self, key: str) -> bytes: ...

    @abc.abstractmethod
    def exists(self, key: str) -> bool: ...

    @abc.abstractmethod
    def list(self, prefix: str = "") -> Iterator[str]:
        """Every key that starts with `prefix`, sorted."""

    @abc.abstractmethod
    def delete(self, key: str) -> None: ...

    # Conditional writes: what claiming a version number, moving CURRENT and holding a
    # map's lock rest on. Several processes, on several machines, may race on one key.
    @abc.abstractmethod
    def get_tagged(self, key: str) -> tuple[bytes, str]:
        """The object and a tag that changes whenever the object does (NotFound if none)."""

    @abc.abstractmethod
    def put_if(self, key: str, data: bytes, tag: str | None) -> bool:
        """Write only if the object is unchanged since `get_tagged` gave `tag`, or, with
        `tag=None`, only if there is no object yet. False (nothing written) otherwise."""

    # Conveniences built on the primitives; backends may override them for speed.
    def put_file(self, key: str, path: str | os.PathLike) -> None:
        self.put_bytes(key, Path(path).read_bytes())

    def get_file(self, key: str, path: str | os.PathLike) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".part")
        tmp.write_bytes(self.get_bytes(key))
        os.replace(tmp, path)
        return path

    def put_dir(self, prefix: str, directory: str | os.PathLike) -> list[str]:
        """Upload every file below `directory` under `prefix/`; returns the keys."""
        directory = Path(directory)
        keys = []
        for p in sorted(directory.rglob("*")):
            if p.is_file():
                key = f"{prefix.rstrip('/')}/{p.relative_to(directory).as_posix()}"
                self.put_file(key, p)
                keys.append(key)
        return keys

    def get_dir(self, prefix: str, directory: str | os.PathLike) -> Path:
        """Download every object under `prefix/` into `directory`."""
        directory = Path(directory)
        prefix = prefix.rstrip("/") + "/"
        for key in self.list(prefix):
            self.get_file(key, directory / key[len(prefix) :])
        return directory


class LocalStore(ObjectStore):
    """A directory on disk: the embedded default."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    def _path(self, key: str) -> Path:
        return self.root / _check_key(key)

    def path(self, key: str) -> Path:
        """Where the object under `key` (or the folder of keys below it) is on disk."""
        return self._path(key)

    def put_bytes(self, key: str, data: bytes) -> None:
        path = self._path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    def get_bytes(self, key: str) -> bytes:
        try:
            return self._path(key).read_bytes()
        except FileNotFoundError:
            raise NotFound(key) from None

    def exists(self, key: str) -> bool:
        return self._path(key).is_file()

    def list(self, prefix: str = "") -> Iterator[str]:
        # Walk only below the deepest directory the prefix names: the root may hold far more
        # than one map (INDOORNAV_HOME also holds rendered scenes).
        base = self.root
        head = prefix.rsplit("/", 1)[0] if "/" in prefix else ""
        if head:
            base = self.root / _check_key(head)
            if not base.is_dir():
                return
        keys = []
        for p in base.rglob("*"):
            if p.is_file() and not p.name.startswith("."):
                key = p.relative_to(self.root).as_posix()
                if key.startswith(prefix):
                    keys.append(key)
        yield from sorted(keys)

    def delete(self, key: str) -> None:
        self._path(key).unlink(missing_ok=True)

    def get_tagged(self, key: str) -> tuple[bytes, str]:
        data = self.get_bytes(key)
        return data, hashlib.sha256(data).hexdigest()

    def put_if(self, key: str, data: bytes, tag: str | None) -> bool:
        # An exclusive flock on a hidden sibling serialises the compare and the write
        # between threads and processes of this machine (every writer of a conditional
        # key goes through here; list() never shows dot files).
        path = self._path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path.with_name(f".{path.name}.lock"), "a+b") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            try:
                now = hashlib.sha256(path.read_bytes()).hexdigest()
            except FileNotFoundError:
                now = None
            if now != tag:
                return False
            self.put_bytes(key, data)
            return True


class S3Store(ObjectStore):
    """A bucket on MinIO or any S3 server, through the `minio` client.

    A PUT on S3 makes an object visible whole or not at all, so the same publication rule
    holds as on disk: objects of a version first, the CURRENT pointer last.
    """

    def __init__(
        self,
        endpoint: str,
        access_key: str,
        secret_key: str,
        bucket: str,
        *,
        secure: bool = False,
        region: str | None = "us-east-1",
        create_bucket: bool = True,
    ):
        from minio import Minio
        from minio.error import S3Error

        self._S3Error = S3Error
        self.bucket = bucket
        self.client = Minio(
            endpoint, access_key=access_key, secret_key=secret_key, secure=secure, region=region
        )
        try:
            if create_bucket and not self.client.bucket_exists(bucket):
                self.client.make_bucket(bucket)
        except S3Error as exc:
            # Another process may have created it between the check and the call.
            if exc.code not in ("BucketAlreadyOwnedByYou", "BucketAlreadyExists"):
                raise StorageError(f"s3 bucket {bucket!r}: {exc}") from exc
        except Exception as exc:  # urllib3 errors: the server is not there
            raise StorageError(f"s3 server at {endpoint} unreachable: {exc}") from exc

    def _call(self, what: str, key: str, fn, *args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except self._S3Error as exc:
            if exc.code in ("NoSuchKey", "NoSuchObject", "NotFound"):
                raise NotFound(key) from None
            raise StorageError(f"s3 {what} {key!r}: {exc}") from exc
        except NotFound:
            raise
        except Exception as exc:
            raise StorageError(f"s3 {what} {key!r}: {exc}") from exc

    def put_bytes(self, key: str, data: bytes) -> None:
        _check_key(key)
        self._call(
            "put", key, self.client.put_object, self.bucket, key, io.BytesIO(data), len(data)
        )

    def get_bytes(self, key: str) -> bytes:
        _check_key(key)

        def read() -> bytes:
            resp = self.client.get_object(self.bucket, key)
            try:
                return resp.read()
            finally:
                resp.close()
                resp.release_conn()

        return self._call("get", key, read)

    def exists(self, key: str) -> bool:
        _check_key(key)
        try:
            self._call("stat", key, self.client.stat_object, self.bucket, key)
            return True
        except NotFound:
            return False

    def list(self, prefix: str = "") -> Iterator[str]:
        objs = self._call(
            "list",
            prefix,
            lambda: [
                o.object_name
                for o in self.client.list_objects(self.bucket, prefix=prefix, recursive=True)
            ],
        )
        yield from sorted(k for k in objs if k is not None)

    def delete(self, key: str) -> None:
        _check_key(key)
        self._call("delete", key, self.client.remove_object, self.bucket, key)

    def put_file(self, key: str, path: str | os.PathLike) -> None:
        _check_key(key)
        self._call("put", key, self.client.fput_object, self.bucket, key, str(path))

    def get_tagged(self, key: str) -> tuple[bytes, str]:
        _check_key(key)

        def read() -> tuple[bytes, str]:
            resp = self.client.get_object(self.bucket, key)
            try:
                return resp.read(), resp.headers.get("ETag", "").strip('"')
            finally:
                resp.close()
                resp.release_conn()

        return self._call("get", key, read)

    def put_if(self, key: str, data: bytes, tag: str | None) -> bool:
        """S3 conditional writes (`If-None-Match: *`, `If-Match: <etag>`), which AWS S3,
        MinIO and moto honour. The client's public put_object turns unknown headers into
        user metadata, so the PUT goes through its request helper (minio 7.2, pinned)."""
        _check_key(key)
        cond = {"If-None-Match": "*"} if tag is None else {"If-Match": f'"{tag}"'}
        headers = {"Content-Type": "application/octet-stream", **cond}
        try:
            self.client._put_object(self.bucket, key, data, headers=headers)
        except self._S3Error as exc:
            # 412: the condition failed; 409: a concurrent conditional write won; 404:
            # If-Match on an object that is gone.
            if exc.code in ("PreconditionFailed", "ConditionalRequestConflict", "NoSuchKey"):
                return False
            raise StorageError(f"s3 conditional put {key!r}: {exc}") from exc
        except Exception as exc:
            raise StorageError(f"s3 conditional put {key!r}: {exc}") from exc
        return True


def open_store(settings: Settings) -> ObjectStore:
    """The store the settings name: what every service, worker and command should use."""
    if settings.store == "s3":
        return S3Store(
            settings.s3_endpoint,
            settings.s3_access_key,
            settings.s3_secret_key,
            settings.s3_bucket,
            secure=settings.s3_secure,
            region=settings.s3_region,
        )
    return LocalStore(settings.home)
