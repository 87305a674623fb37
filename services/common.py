"""What the services share among themselves: settings, store, job records and the cache of
map versions. Each service works alone too (`uvicorn services.route.app:app`).

A service never holds a map version it was started with: `MapVersions.current()` looks at
the CURRENT pointer at most every `version_poll_s`, and loaded objects (a localiser, a
navigation mesh) are keyed by version, so a newly published version is picked up by the
next request without a restart, while requests in flight finish on the old one.
"""

from __future__ import annotations

import re
import shutil
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Annotated, Any, TypeVar

from fastapi import Depends, HTTPException

from contracts import mapstore
from contracts.queue import JobQueue, JobRecords, LocalizationStatsRecorder, redis_client
from contracts.schemas import check_map_id
from contracts.settings import Settings, get_settings
from contracts.storage import NotFound, ObjectStore, open_store

T = TypeVar("T")

# What a version id may be, before it names a directory (MapVersions.loaded_at).
_VERSION_ID = re.compile(r"^\d{1,20}$")


class NotAvailable(HTTPException):
    """A part of the pipeline this version does not have: 503, never a made-up answer."""

    def __init__(self, what: str, why: str = ""):
        detail = f"{what} is not available in this version"
        if why:
            detail += f" ({why})"
        super().__init__(status_code=503, detail=detail)


def valid_map_id(map_id: str) -> str:
    try:
        return check_map_id(map_id)
    except ValueError as exc:
        raise HTTPException(status_code=400, detail=str(exc)) from None


def mapbundle_module():
    """pipeline.mapbundle (the map helper's publish/current/fetch), or a 503."""
    try:
        from pipeline import mapbundle
    except ImportError as exc:
        raise NotAvailable("map bundles", str(exc)) from None
    return mapbundle


@dataclass
class _Loaded:
    version: str
    value: Any


@dataclass
class MapVersions:
    """Current version per map, bundles fetched to local disk, objects loaded from them."""

    store: ObjectStore
    cache_dir: Path
    poll_s: float = 1.0
    _current: dict[str, tuple[float, str | None]] = field(default_factory=dict)
    _loaded: dict[tuple[str, str], _Loaded] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _load_locks: dict[tuple[str, str], threading.Lock] = field(default_factory=dict)
    # Older versions' objects `loaded_at` keeps, per (map, kind, version).
    keep_older: int = 2
    _older: OrderedDict[tuple[str, str, str], Any] = field(default_factory=OrderedDict)

    def current(self, map_id: str) -> str | None:
        now = time.monotonic()
        hit = self._current.get(map_id)
        if hit is not None and now - hit[0] < self.poll_s:
            return hit[1]
        version = mapstore.current(self.store, map_id)
        self._current[map_id] = (now, version)
        return version

    def require_current(self, map_id: str) -> str:
        version = self.current(map_id)
        if version is None:
            raise HTTPException(
                status_code=404, detail=f"map {map_id!r} has no published version yet"
            )
        return version

    def bundle_dir(self, map_id: str, version: str) -> Path:
        """The version's bundle on local disk as a server needs it (without what only grow
        reads: mapstore.GROW_ONLY, see `with_files`), fetched once (a marker says it is
        whole)."""
        dest = self.cache_dir / map_id / version
        marker = dest / ".fetched"
        if marker.exists():
            return dest
        with self._lock_for((map_id, "fetch:" + version)):
            if marker.exists():
                return dest
            part = dest.with_name(dest.name + ".part")
            shutil.rmtree(part, ignore_errors=True)
            mapstore.fetch(self.store, map_id, version, part, live=True)
            shutil.rmtree(dest, ignore_errors=True)
            part.rename(dest)
            marker.write_text(version)
        return dest

    def with_files(self, map_id: str, version: str, names: list[str]) -> Path:
        """`bundle_dir` with some of what it leaves out (mapstore.GROW_ONLY) fetched too."""
        dest = self.bundle_dir(map_id, version)
        with self._lock_for((map_id, "more-files:" + version)):
            missing = [n for n in names if not (dest / n).exists()]
            if missing:
                mapstore.fetch_files(self.store, map_id, version, missing, dest)
        return dest

    def _lock_for(self, key: tuple[str, str]) -> threading.Lock:
        with self._lock:
            return self._load_locks.setdefault(key, threading.Lock())

    def loaded(self, map_id: str, kind: str, load: Callable[[Path, str], T]) -> tuple[str, T]:
        """`load(bundle_dir, version)` once per (map, kind, version); the newest wins."""
        version = self.require_current(map_id)
        key = (map_id, kind)
        hit = self._loaded.get(key)
        if hit is not None and hit.version == version:
            return hit.version, hit.value
        with self._lock_for(key):
            hit = self._loaded.get(key)
            if hit is not None and hit.version == version:
                return hit.version, hit.value
            value = load(self.bundle_dir(map_id, version), version)
            # One assignment: readers see the old or the new version, never a mix.
            self._loaded[key] = _Loaded(version, value)
            return version, value

    def loaded_at(self, map_id: str, version: str, kind: str, load: Callable[[Path, str], T]) -> T:
        """`load(bundle_dir, version)` of a given version, current or older: for what names
        its version (a route's instruction photos and minimap), so that it is answered the
        same after a newer version is published. The current version's object is the one
        `loaded` keeps; `keep_older` older ones (of all maps) are kept besides, the least
        recently used going first. 404 when the map is no longer published (deleted) or
        has no such version. Versions are immutable: an older one is fetched once too."""
        current = self.require_current(map_id)
        if version == current:
            got, value = self.loaded(map_id, kind, load)
            if got == version:
                return value
            # CURRENT moved meanwhile: the asked version is an older one now.
        missing = HTTPException(status_code=404, detail=f"map {map_id!r} has no version {version}")
        if not _VERSION_ID.match(version):
            raise missing
        key = (map_id, kind, version)
        with self._lock:
            hit = self._older.get(key)
            if hit is not None:
                self._older.move_to_end(key)
                return hit
        with self._lock_for((map_id, f"{kind}@{version}")):
            with self._lock:
                hit = self._older.get(key)
            if hit is not None:
                return hit
            try:
                bundle = self.bundle_dir(map_id, version)
            except NotFound:
                raise missing from None
            value = load(bundle, version)
            with self._lock:
                self._older[key] = value
                while len(self._older) > max(0, self.keep_older):
                    self._older.popitem(last=False)
            return value


@lru_cache
def get_store() -> ObjectStore:
    return open_store(get_settings())


@lru_cache
def get_versions() -> MapVersions:
    s = get_settings()
    return MapVersions(get_store(), s.scratch / "service-cache", poll_s=s.version_poll_s)


@lru_cache
def get_queue() -> JobQueue:
    return JobQueue(get_settings())


@lru_cache
def get_records() -> JobRecords:
    return JobRecords.from_settings(get_settings())


@lru_cache
def get_loc_stats() -> LocalizationStatsRecorder:
    return LocalizationStatsRecorder(redis_client(get_settings()))


SettingsDep = Annotated[Settings, Depends(get_settings)]
StoreDep = Annotated[ObjectStore, Depends(get_store)]
VersionsDep = Annotated[MapVersions, Depends(get_versions)]
QueueDep = Annotated[JobQueue, Depends(get_queue)]
RecordsDep = Annotated[JobRecords, Depends(get_records)]
LocStatsDep = Annotated[LocalizationStatsRecorder, Depends(get_loc_stats)]
MapIdDep = Annotated[str, Depends(valid_map_id)]


def reset_caches() -> None:
    """Forget the cached settings, store, queue and versions (tests that change the
    environment call this before creating an app)."""
    from services import security

    for f in (get_settings, get_store, get_versions, get_queue, get_records, get_loc_stats):
        f.cache_clear()
    security._limiters.clear()


def map_exists(store: ObjectStore, map_id: str) -> bool:
    return mapstore.exists(store, map_id)
