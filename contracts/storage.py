"""Object storage behind one interface.

Keys are '/'-separated strings (`maps/lib/versions/0003/model/images.bin`). A writer never
leaves a half-written object visible: the local backend writes to a temporary file and
renames it; publishing a map version writes every object first and the pointer last.
"""

from __future__ import annotations

import abc
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path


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
        keys = []
        for p in self.root.rglob("*"):
            if p.is_file() and not p.name.startswith("."):
                key = p.relative_to(self.root).as_posix()
                if key.startswith(prefix):
                    keys.append(key)
        yield from sorted(keys)

    def delete(self, key: str) -> None:
        self._path(key).unlink(missing_ok=True)
