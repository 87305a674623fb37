"""Photos read from the object store by key, in whichever process needs them.

A map build's photos are in the store (`maps/{map}/photos/{set}/{name}`). The Ray tasks
that extract their features run on other nodes than the job's worker, and no filesystem
is shared between the nodes: each task reads the bytes itself.

    config = StoreConfig.from_settings(settings)
    photos = [StorePhoto(PurePosixPath(key).name, key, config) for key in keys]
    build_map(photos, out_dir)          # pipeline.mapping: any object with read_bytes()

`StorePhoto` is what pipeline.mapping.features calls a Photo: a `name` and `read_bytes()`.
It pickles small (name, key and the store's `StoreConfig`, never a client or a
connection); `read_bytes()` opens the store in the process it runs in, once per process
and config (`store_for`), so a Ray worker that reads a thousand photos opens one client.

The config holds the S3 keys: they travel with each task to the Ray nodes, which are
trusted as the workers are (every node of the deployment gets them in its environment
anyway). They are left out of `repr`, so a logged photo or task argument does not show
them. With the local store (`INDOORNAV_STORE=local`) the config is its directory, which
is only right where every process sees that directory: one machine, as `indoornav serve`
runs; a cluster needs the S3 store.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from pathlib import PurePosixPath
from typing import TYPE_CHECKING, Literal

from contracts.storage import LocalStore, ObjectStore, S3Store

if TYPE_CHECKING:
    from contracts.settings import Settings


@dataclass(frozen=True)
class StoreConfig:
    """Enough to open the store anywhere (contracts.storage.open_store's arguments)."""

    kind: Literal["local", "s3"]
    root: str = ""  # local: the store's directory
    endpoint: str = ""  # s3: host:port
    access_key: str = ""
    secret_key: str = field(default="", repr=False)
    bucket: str = ""
    secure: bool = False
    region: str | None = "us-east-1"

    @classmethod
    def from_settings(cls, settings: Settings) -> StoreConfig:
        if settings.store == "s3":
            return cls(
                "s3",
                endpoint=settings.s3_endpoint,
                access_key=settings.s3_access_key,
                secret_key=settings.s3_secret_key,
                bucket=settings.s3_bucket,
                secure=settings.s3_secure,
                region=settings.s3_region,
            )
        return cls("local", root=str(settings.home.resolve()))

    @classmethod
    def for_local(cls, store: LocalStore) -> StoreConfig:
        return cls("local", root=str(store.root.resolve()))

    def open(self) -> ObjectStore:
        """A new client of the store (store_for keeps one per process)."""
        if self.kind == "s3":
            # The bucket is the deployment's: readers do not create it.
            return S3Store(
                self.endpoint,
                self.access_key,
                self.secret_key,
                self.bucket,
                secure=self.secure,
                region=self.region,
                create_bucket=False,
            )
        return LocalStore(self.root)


_stores: dict[StoreConfig, ObjectStore] = {}
_stores_lock = threading.Lock()


def store_for(config: StoreConfig) -> ObjectStore:
    """This process's client of the store `config` names, opened on first use."""
    with _stores_lock:
        store = _stores.get(config)
        if store is None:
            store = _stores[config] = config.open()
        return store


@dataclass(frozen=True)
class StorePhoto:
    """A photo in the object store: `name` in the map, `key` in the store."""

    name: str
    key: str
    store: StoreConfig

    @classmethod
    def of(cls, key: str, store: StoreConfig) -> StorePhoto:
        """Named by the key's last part, as the upload named it."""
        return cls(PurePosixPath(key).name, key, store)

    def read_bytes(self) -> bytes:
        """The photo's bytes, from the store (contracts.storage.NotFound if it is gone)."""
        return store_for(self.store).get_bytes(self.key)

    def __str__(self) -> str:
        # what the pipeline reports as where the photo was read from
        return self.key
