"""A map's place in the object store: the one module that knows its keys.

    maps/{map}/versions/{NNNN}/...        one bundle (pipeline/mapbundle.py), manifest last
    maps/{map}/claims/{NNNN}              who claimed version NNNN (written before it)
    maps/{map}/CURRENT                    the current version id, moved by compare-and-set
    maps/{map}/history/{us}-{id}.json     an operator making a version current (rollback)
    maps/{map}/LOCK                       the lease of the job working on the map
    maps/{map}/photos/{photoset}/{name}   every photo of every accepted photo set
    maps/{map}/photosets/{photoset}/...   a set's manifest.json (its job message), gcp.csv
    maps/{map}/jobs/{job}.json            a published job's result (redelivery answers it)
    maps/{map}/pois.json                  the operators' POIs (outlive versions)
    maps/{map}/connectors.json            the operators' connectors between floors (too)
    maps/{map}/uploads/{upload}/...       a resumable upload session (staged photos, commit)

Publishing: a version number is claimed with a create-only write (no two publishers share
one), every object of the version is written, its manifest after them, and CURRENT moves
last, by compare-and-set from the version the publisher started from. A reader that sees a
version id in CURRENT sees all of it; a publisher that finds CURRENT moved learns it
(`CurrentMoved`) instead of overwriting the other's work.

Jobs on one map never overlap: `MapLock` is a lease in the store (so the command line and
every worker, on any machine, share it) that its holder renews while it works and that a
holder which died loses when the lease runs out. Leases compare wall clocks: the machines
of a deployment must agree on the time within a few seconds.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import shutil
import tempfile
import threading
import time
import uuid
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

from contracts.schemas import BuildJobMessage, check_map_id
from contracts.storage import LocalStore, NotFound, ObjectStore, StorageError

MANIFEST = "manifest.json"  # the bundle's own manifest (pipeline/mapbundle.py), written last
# What of a version only grow reads (and a rebuild of its localisation index): the COLMAP
# database and the retrieval vectors (pipeline/mapbundle.py). A server fetches the rest
# (`fetch(..., live=True)`): on varied-3's 300 photos, 32 of 131 MB.
DATABASE = "database.db"  # also what a rebuild of the localisation index reads
GROW_ONLY = (DATABASE, "retrieval.npz")
_VERSION_RE = re.compile(r"^\d{4,}$")


class CurrentMoved(StorageError):
    """CURRENT no longer names the version a publisher started from."""

    def __init__(self, map_id: str, version: str, expected: str | None, found: str | None):
        super().__init__(
            f"map {map_id!r}: version {version} was published, but CURRENT moved from "
            f"{expected} to {found} meanwhile, so it was not made current"
        )
        self.version, self.expected, self.found = version, expected, found


class MapBusy(StorageError):
    """Another job holds the map's lock."""

    def __init__(self, map_id: str, holder: dict[str, Any]):
        left = max(0.0, float(holder.get("expires_at", 0)) - time.time())
        super().__init__(
            f"map {map_id!r} is busy: {holder.get('what') or 'a job'} "
            f"({holder.get('owner')}) holds it, lease {left:.0f} s left"
        )
        self.holder = holder


class Keys:
    """Every key of one map."""

    def __init__(self, map_id: str):
        self.map_id = check_map_id(map_id)
        self.prefix = f"maps/{self.map_id}/"

    current = property(lambda self: self.prefix + "CURRENT")
    lock = property(lambda self: self.prefix + "LOCK")
    versions = property(lambda self: self.prefix + "versions/")
    claims = property(lambda self: self.prefix + "claims/")
    photos = property(lambda self: self.prefix + "photos/")
    pois = property(lambda self: self.prefix + "pois.json")
    connectors = property(lambda self: self.prefix + "connectors.json")
    history = property(lambda self: self.prefix + "history/")

    def version(self, version: str) -> str:
        return f"{self.versions}{version}"

    def claim(self, version: str) -> str:
        return f"{self.claims}{version}"

    def photo(self, photoset_id: str, name: str) -> str:
        return f"{self.photos}{photoset_id}/{name}"

    def photoset(self, photoset_id: str, name: str) -> str:
        return f"{self.prefix}photosets/{photoset_id}/{name}"

    def job(self, job_id: str) -> str:
        return f"{self.prefix}jobs/{job_id}.json"


# --- maps and versions -----------------------------------------------------------------


def map_ids(store: ObjectStore) -> list[str]:
    """Every map that has photos or versions. A map's other keys do not make it one: a
    refused merge or build leaves its expired lease (LOCK) and its job's result behind,
    and an open upload session has no accepted photo yet."""
    found = set()
    for key in store.list("maps/"):
        parts = key.split("/")
        if len(parts) >= 4 and parts[2] in ("photos", "versions"):
            found.add(parts[1])
    return sorted(found)


def exists(store: ObjectStore, map_id: str) -> bool:
    return next(iter(store.list(Keys(map_id).prefix)), None) is not None


def versions(store: ObjectStore, map_id: str) -> list[str]:
    """Every complete version of a map (its manifest was written), oldest first."""
    prefix = Keys(map_id).versions
    found = set()
    for key in store.list(prefix):
        parts = key[len(prefix) :].split("/")
        if len(parts) == 2 and parts[1] == MANIFEST and _VERSION_RE.match(parts[0]):
            found.add(parts[0])
    return sorted(found, key=int)


def current(store: ObjectStore, map_id: str) -> str | None:
    """The current version id of a map, or None if it was never published."""
    try:
        return store.get_bytes(Keys(map_id).current).decode().strip() or None
    except NotFound:
        return None


def version_file(store: ObjectStore, map_id: str, version: str, name: str) -> bytes:
    """One file of a version's bundle (NotFound if it has none)."""
    return store.get_bytes(f"{Keys(map_id).version(version)}/{name}")


def claim_version(store: ObjectStore, map_id: str, owner: str) -> str:
    """A version number nobody else has or will get: one past every claimed or uploaded
    number (an upload that died part-way keeps its number), taken with a create-only write
    so that two publishers racing for it get two numbers."""
    k = Keys(map_id)
    taken = [0]
    for prefix in (k.claims, k.versions):
        for key in store.list(prefix):
            head = key[len(prefix) :].split("/")[0]
            if _VERSION_RE.match(head):
                taken.append(int(head))
    n = max(taken) + 1
    body = json.dumps({"owner": owner, "at": time.time()}).encode()
    while not store.put_if(k.claim(f"{n:04d}"), body, None):
        n += 1
    return f"{n:04d}"


ANY = "any"  # publish(expected=ANY): make the version current unless a newer one is


def move_current(store: ObjectStore, map_id: str, version: str, expected: str | None) -> None:
    """CURRENT := version, by compare-and-set. `expected` is the version the publisher
    started from (None: the map had none); if CURRENT is no longer that, CurrentMoved.
    With expected=ANY it moves unless CURRENT already names a newer version."""
    key = Keys(map_id).current
    while True:
        try:
            raw, tag = store.get_tagged(key)
            now = raw.decode().strip() or None
        except NotFound:
            now, tag = None, None
        if expected == ANY:
            if now is not None and int(now) >= int(version):
                return
        elif now != expected:
            raise CurrentMoved(map_id, version, expected, now)
        if store.put_if(key, version.encode(), tag):
            return
        # Someone wrote CURRENT between the read and the write: look again.


def make_current(store: ObjectStore, map_id: str, version: str, by: str = "") -> dict[str, Any]:
    """An operator's choice: CURRENT := `version`, an earlier (rollback) or a later complete
    version, whatever CURRENT names now; the record of it, also kept under history/. The
    caller holds the map's lease (MapLock), so no job publishes meanwhile; a job that
    started from the version CURRENT named before learns it (CurrentMoved) instead of
    undoing the choice. A later grow starts from the version made current."""
    if version not in versions(store, map_id):
        raise NotFound(f"map {map_id!r} has no complete version {version!r}")
    k = Keys(map_id)
    while True:
        try:
            raw, tag = store.get_tagged(k.current)
            before = raw.decode().strip() or None
        except NotFound:
            before, tag = None, None
        if store.put_if(k.current, version.encode(), tag):
            break
    at = time.time()
    event = {"action": "make_current", "version": version, "previous": before, "at": at, "by": by}
    name = f"{int(at * 1e6):017d}-{uuid.uuid4().hex[:8]}.json"  # listed in time order
    store.put_bytes(k.history + name, json.dumps(event).encode())
    return event


def parent(store: ObjectStore, map_id: str, version: str) -> str | None:
    """The version `version` came from (its manifest's "parent"); for versions published
    before manifests named it, the complete version numbered just below it; None for the
    first."""
    try:
        manifest = json.loads(version_file(store, map_id, version, MANIFEST))
    except (NotFound, ValueError):
        manifest = {}
    if "parent" in manifest:
        return manifest["parent"]
    earlier = [v for v in versions(store, map_id) if int(v) < int(version)]
    return earlier[-1] if earlier else None


def history(store: ObjectStore, map_id: str) -> list[dict[str, Any]]:
    """Every `make_current` record of the map, oldest first."""
    prefix = Keys(map_id).history
    out = []
    for key in sorted(store.list(prefix)):
        try:
            out.append(json.loads(store.get_bytes(key)))
        except (NotFound, ValueError):
            continue  # deleted meanwhile, or unreadable: not part of the record
    return out


def publish(
    store: ObjectStore,
    map_id: str,
    bundle_dir: str | os.PathLike,
    *,
    expected: str | None = ANY,
    owner: str = "",
) -> str:
    """Upload a bundle as a newly claimed version, then make it current (see
    `move_current` for `expected`); returns the version id. The manifest goes after every
    other object, CURRENT after the manifest: a crash part-way leaves an incomplete version
    nobody points at. On CurrentMoved the version stays, complete but not current."""
    bundle_dir = Path(bundle_dir)
    try:
        manifest = json.loads((bundle_dir / MANIFEST).read_text())
    except FileNotFoundError:
        raise ValueError(f"{bundle_dir} is not a map bundle (no {MANIFEST})") from None
    # The version this one came from (what it grew, or what it replaces), for the history:
    # what each version added and retired is told against it (pipeline/changes.py).
    parent = expected if expected != ANY else current(store, map_id)
    version = claim_version(store, map_id, owner or f"publish-{uuid.uuid4().hex[:8]}")
    vprefix = Keys(map_id).version(version)
    for p in sorted(bundle_dir.rglob("*")):
        rel = p.relative_to(bundle_dir).as_posix()
        if p.is_file() and rel != MANIFEST:
            store.put_file(f"{vprefix}/{rel}", p)
    manifest = {**manifest, "map_id": map_id, "version": version, "parent": parent}
    store.put_bytes(f"{vprefix}/{MANIFEST}", json.dumps(manifest, indent=2).encode())
    move_current(store, map_id, version, expected)
    return version


def fetch(
    store: ObjectStore,
    map_id: str,
    version: str | None,
    dest: str | os.PathLike,
    *,
    live: bool = False,
) -> Path:
    """Download a version (None: the current one) into `dest` (created; replaced if it
    exists) and return it; `live`: without what only grow reads (`GROW_ONLY`, fetched
    later by `fetch_files` if needed). The download goes to a sibling temp dir first."""
    version = version or current(store, map_id)
    if version is None:
        raise NotFound(f"map {map_id!r} has no published version")
    vprefix = Keys(map_id).version(version)
    if not store.exists(f"{vprefix}/{MANIFEST}"):
        raise NotFound(f"map {map_id!r} has no complete version {version}")
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=dest.parent, prefix=f".{dest.name}."))
    try:
        if live:
            prefix = vprefix + "/"
            for key in store.list(prefix):
                if key[len(prefix) :] not in GROW_ONLY:
                    store.get_file(key, tmp / key[len(prefix) :])
        else:
            store.get_dir(vprefix, tmp)
        if dest.exists():
            shutil.rmtree(dest)
        os.replace(tmp, dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return dest


def fetch_files(
    store: ObjectStore, map_id: str, version: str, names: Iterable[str], dest: str | os.PathLike
) -> None:
    """Download some files of a version (paths inside its bundle) into the bundle directory
    `dest` (each written whole, then renamed: ObjectStore.get_file)."""
    vprefix = Keys(map_id).version(version)
    for name in names:
        store.get_file(f"{vprefix}/{name}", Path(dest) / name)


def local_bundle(store: ObjectStore, map_id: str, version: str) -> Path | None:
    """The version's bundle directory itself when the store is a local directory (None
    for a remote store: fetch it); NotFound when that version is not complete."""
    if not isinstance(store, LocalStore):
        return None
    path = store.path(Keys(map_id).version(version))
    if not (path / MANIFEST).is_file():
        raise NotFound(f"map {map_id!r} has no complete version {version}")
    return path


def delete_map(store: ObjectStore, map_id: str) -> int:
    """Every object of a map, CURRENT first (from then on nobody serves it); the count."""
    k = Keys(map_id)
    store.delete(k.current)
    keys = list(store.list(k.prefix))
    for key in keys:
        store.delete(key)
    return len(keys) + 1


# --- photos and photo sets -------------------------------------------------------------


def photo_keys(store: ObjectStore, map_id: str) -> list[str]:
    return list(store.list(Keys(map_id).photos))


def photoset_of(key: str) -> str:
    """The photo set a photo key belongs to."""
    return key.split("/")[3]


def photo_index(store: ObjectStore, map_id: str) -> dict[str, str]:
    """A map photo's key by its name as uploaded (later photo sets win)."""
    return {PurePosixPath(k).name: k for k in photo_keys(store, map_id)}  # sorted keys


def new_photoset_id() -> str:
    return time.strftime("%Y%m%dT%H%M%S", time.gmtime()) + "-" + uuid.uuid4().hex[:6]


@dataclass(frozen=True)
class Photo:
    """A photo to store: its name in the map and a way to read its bytes."""

    name: str
    read: Callable[[], bytes]


def accept_photoset(
    store: ObjectStore,
    map_id: str,
    mode: str,
    photos: Iterable[Photo],
    *,
    gcp: bytes | None = None,
    refused: list[dict[str, Any]] | None = None,
    job_id: str | None = None,
) -> BuildJobMessage:
    """Store a photo set whole, then its manifest (the job's message), and return that
    message: what the API does before it acknowledges an upload, and the command line
    before it builds. If the store fails part-way, what was written is removed again
    (best effort) and the error propagates: nothing half-stored is acknowledged."""
    k, photoset_id = Keys(map_id), new_photoset_id()
    stored: list[str] = []
    try:
        keys = []
        for photo in photos:
            keys.append(k.photo(photoset_id, photo.name))
            store.put_bytes(keys[-1], photo.read())
            stored.append(keys[-1])
        gcp_key = None
        if gcp is not None:
            gcp_key = k.photoset(photoset_id, "gcp.csv")
            store.put_bytes(gcp_key, gcp)
            stored.append(gcp_key)
        msg = BuildJobMessage(
            job_id=job_id or uuid.uuid4().hex,
            map_id=map_id,
            mode=mode,
            photoset_id=photoset_id,
            photo_keys=keys,
            gcp_key=gcp_key,
            refused=refused or [],
        )
        body = {**msg.model_dump(mode="json"), "uploaded_at": time.time()}
        stored.append(k.photoset(photoset_id, "manifest.json"))
        store.put_bytes(stored[-1], json.dumps(body).encode())
        return msg
    except BaseException:
        forget(store, stored)
        raise


def forget_photoset(store: ObjectStore, msg: BuildJobMessage) -> None:
    """Take back a stored photo set whose job could not be queued (best effort)."""
    k = Keys(msg.map_id)
    extra = [msg.gcp_key] if msg.gcp_key else []
    forget(store, [*msg.photo_keys, *extra, k.photoset(msg.photoset_id, "manifest.json")])


def forget(store: ObjectStore, keys: list[str]) -> None:
    """Best effort: remove what a refused upload had stored (the store may be down)."""
    for key in reversed(keys):
        try:
            store.delete(key)
        except StorageError:
            return


# --- published jobs and POIs -----------------------------------------------------------


def published_job(store: ObjectStore, map_id: str, job_id: str) -> dict[str, Any] | None:
    try:
        return json.loads(store.get_bytes(Keys(map_id).job(job_id)))
    except NotFound:
        return None


def record_published_job(
    store: ObjectStore, map_id: str, job_id: str, result: dict[str, Any]
) -> None:
    store.put_bytes(Keys(map_id).job(job_id), json.dumps(result, default=str).encode())


def _read_list(store: ObjectStore, key: str) -> list[dict[str, Any]]:
    try:
        raw = json.loads(store.get_bytes(key))
    except NotFound:
        return []
    return raw if isinstance(raw, list) else []


def _update_list(
    store: ObjectStore, key: str, change: Callable[[list[dict[str, Any]]], list[dict[str, Any]]]
) -> list[dict[str, Any]]:
    """Read, change and write a JSON list by compare-and-set, again if another writer came
    in between: concurrent writers never lose each other's entries."""
    while True:
        try:
            raw, tag = store.get_tagged(key)
            items = json.loads(raw)
        except NotFound:
            items, tag = [], None
        new = change(items if isinstance(items, list) else [])
        if store.put_if(key, json.dumps(new, indent=1).encode(), tag):
            return new


def read_pois(store: ObjectStore, map_id: str) -> list[dict[str, Any]]:
    """The operators' POIs as stored (a list of dicts; [] when there are none)."""
    return _read_list(store, Keys(map_id).pois)


def update_pois(
    store: ObjectStore,
    map_id: str,
    change: Callable[[list[dict[str, Any]]], list[dict[str, Any]]],
) -> list[dict[str, Any]]:
    """Read, change and write the POIs by compare-and-set (concurrent writers never lose
    each other's POIs)."""
    return _update_list(store, Keys(map_id).pois, change)


def read_connectors(store: ObjectStore, map_id: str) -> list[dict[str, Any]]:
    """The operators' connectors between floors (lifts, stairs the photos missed)."""
    return _read_list(store, Keys(map_id).connectors)


def update_connectors(
    store: ObjectStore,
    map_id: str,
    change: Callable[[list[dict[str, Any]]], list[dict[str, Any]]],
) -> list[dict[str, Any]]:
    """As update_pois, for the operators' connectors."""
    return _update_list(store, Keys(map_id).connectors, change)


# --- the map's lock --------------------------------------------------------------------


class MapLock:
    """A lease on one map, held by one job at a time, kept in the store.

    `acquire()` takes it if it is free, released, or its lease ran out (a holder that died
    loses it), and raises MapBusy otherwise. While held, a thread renews it every third of
    the lease; `lost` says whether someone took it over meanwhile (the holder stalled for a
    whole lease), which publishing by compare-and-set still catches.
    """

    def __init__(
        self, store: ObjectStore, map_id: str, owner: str, what: str = "", lease_s: float = 60.0
    ):
        self.store, self.map_id, self.owner, self.what = store, map_id, owner, what
        self.key, self.lease_s = Keys(map_id).lock, lease_s
        self.lost = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _record(self, expires_at: float) -> bytes:
        return json.dumps(
            {"owner": self.owner, "what": self.what, "expires_at": expires_at}
        ).encode()

    def _read(self) -> tuple[dict[str, Any], str | None]:
        try:
            raw, tag = self.store.get_tagged(self.key)
        except NotFound:
            return {}, None
        try:
            return json.loads(raw), tag
        except ValueError:
            return {}, tag  # unreadable: treated as free

    def holder(self) -> dict[str, Any] | None:
        """Who holds the lease now (None: nobody)."""
        rec, _ = self._read()
        if rec.get("owner") and float(rec.get("expires_at", 0)) > time.time():
            return rec
        return None

    def try_acquire(self) -> bool:
        for _ in range(5):  # a few rounds of losing a race to a write in between
            rec, tag = self._read()
            held = rec.get("owner") and float(rec.get("expires_at", 0)) > time.time()
            if held and rec.get("owner") != self.owner:
                return False
            if self.store.put_if(self.key, self._record(time.time() + self.lease_s), tag):
                self.lost = False
                self._start_renewing()
                return True
        return False

    def acquire(self) -> MapLock:
        if not self.try_acquire():
            raise MapBusy(self.map_id, self.holder() or {})
        return self

    def wait(self, timeout_s: float, on_wait: Callable[[MapBusy], None] | None = None) -> MapLock:
        """acquire(), waiting up to `timeout_s` for the holder to finish."""
        deadline, told = time.monotonic() + timeout_s, False
        while True:
            try:
                return self.acquire()
            except MapBusy as busy:
                if time.monotonic() > deadline:
                    raise
                if on_wait is not None and not told:
                    on_wait(busy)
                    told = True
            time.sleep(min(2.0, self.lease_s / 10))

    def renew(self) -> bool:
        rec, tag = self._read()
        if rec.get("owner") != self.owner or float(rec.get("expires_at", 0)) < time.time():
            self.lost = True
            return False
        if not self.store.put_if(self.key, self._record(time.time() + self.lease_s), tag):
            self.lost = True
        return not self.lost

    def _start_renewing(self) -> None:
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop.clear()

        def loop() -> None:
            while not self._stop.wait(self.lease_s / 3):
                with contextlib.suppress(StorageError):  # the next round tries again
                    if not self.renew():
                        return

        self._thread = threading.Thread(target=loop, name=f"lease-{self.map_id}", daemon=True)
        self._thread.start()

    def release(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        rec, tag = self._read()
        if rec.get("owner") == self.owner:
            # An expired record, by compare-and-set: a new holder's lease is never undone.
            with contextlib.suppress(StorageError):
                self.store.put_if(self.key, self._record(0.0), tag)

    def __enter__(self) -> MapLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


# --- resumable uploads (services/api/uploads.py) ---------------------------------------
#
#   maps/{map}/uploads/{upload}/session.json           the session: created, by whom
#   maps/{map}/uploads/{upload}/photos/{name}          a photo, checked and stored
#   maps/{map}/uploads/{upload}/sent/{name}.json       what the client sent of it (sha256)
#   maps/{map}/uploads/{upload}/parts/{name}/{a}-{b}   bytes [a, b) of a photo sent in parts
#   maps/{map}/uploads/{upload}/refused/{h}.json       a photo refused, with its reason
#   maps/{map}/uploads/{upload}/commit.json            the commit: claimed, then committed
#
# A session's photos are staged apart from the map's photo sets (`photo_keys` and
# `photo_index` never see them) until the commit turns them into one accepted photo set
# with `accept_upload`, the same step as an upload in one request (`accept_photoset`).

_UPLOAD_ID_RE = re.compile(r"^[0-9a-f]{32}$")


class UploadKeys:
    """Every key of one upload session of one map."""

    def __init__(self, map_id: str, upload_id: str):
        if not _UPLOAD_ID_RE.match(upload_id):
            raise ValueError(f"invalid upload id {upload_id!r}")
        self.map_id, self.upload_id = check_map_id(map_id), upload_id
        self.prefix = f"{Keys(map_id).prefix}uploads/{upload_id}/"

    session = property(lambda self: self.prefix + "session.json")
    commit = property(lambda self: self.prefix + "commit.json")
    photos = property(lambda self: self.prefix + "photos/")
    refusals = property(lambda self: self.prefix + "refused/")

    def photo(self, name: str) -> str:
        return f"{self.photos}{name}"

    def parts(self, name: str) -> str:
        return f"{self.prefix}parts/{name}/"

    def part(self, name: str, start: int, stop: int) -> str:
        return f"{self.parts(name)}{start:012d}-{stop:012d}"

    def sent(self, name: str) -> str:
        return f"{self.prefix}sent/{name}.json"

    def refusal(self, name: str) -> str:
        h = hashlib.sha256(name.encode("utf-8", "surrogatepass")).hexdigest()[:24]
        return f"{self.refusals}{h}.json"


def valid_upload_id(upload_id: str) -> bool:
    return bool(_UPLOAD_ID_RE.match(upload_id))


def create_upload(store: ObjectStore, map_id: str, info: dict[str, Any] | None = None) -> str:
    """A new upload session of a map (create-only: an id is never handed out twice)."""
    while True:
        upload_id = uuid.uuid4().hex
        body = {"upload_id": upload_id, "map_id": map_id, "created_at": time.time(), **(info or {})}
        if store.put_if(UploadKeys(map_id, upload_id).session, json.dumps(body).encode(), None):
            return upload_id


def upload_session(store: ObjectStore, map_id: str, upload_id: str) -> dict[str, Any] | None:
    """The session's record, or None when the map has no such session."""
    if not valid_upload_id(upload_id):
        return None
    try:
        return json.loads(store.get_bytes(UploadKeys(map_id, upload_id).session))
    except NotFound:
        return None


def staged_photos(store: ObjectStore, map_id: str, upload_id: str) -> list[str]:
    """The names of the photos the session has stored, sorted (= capture order)."""
    prefix = UploadKeys(map_id, upload_id).photos
    return [k[len(prefix) :] for k in store.list(prefix) if "/" not in k[len(prefix) :]]


def staged_photo(
    store: ObjectStore, map_id: str, upload_id: str, name: str
) -> dict[str, Any] | None:
    """What was sent of a stored photo of the session (sha256, bytes), None if none is."""
    k = UploadKeys(map_id, upload_id)
    if not store.exists(k.photo(name)):
        return None
    try:
        return json.loads(store.get_bytes(k.sent(name)))
    except (NotFound, ValueError):
        return {}


def stage_photo(
    store: ObjectStore,
    map_id: str,
    upload_id: str,
    name: str,
    data: bytes,
    sent: dict[str, Any] | None = None,
) -> None:
    """Store one checked photo of a session (it is acknowledged only after this returns),
    after `sent` (what the client sent: sha256, bytes; the stored photo may be a scaled
    copy), which tells the same photo sent again from another; what was staged of it in
    parts and a refusal of that name go."""
    k = UploadKeys(map_id, upload_id)
    store.put_bytes(k.sent(name), json.dumps(sent or {}).encode())
    store.put_bytes(k.photo(name), data)
    with contextlib.suppress(StorageError):
        store.delete(k.refusal(name))
    drop_parts(store, map_id, upload_id, name)


def staged_parts(
    store: ObjectStore, map_id: str, upload_id: str, name: str
) -> list[tuple[int, int]]:
    """The [start, stop) byte ranges of a photo the session holds in parts, by start."""
    prefix = UploadKeys(map_id, upload_id).parts(name)
    out = []
    for key in store.list(prefix):
        a, _, b = key[len(prefix) :].partition("-")
        if a.isdigit() and b.isdigit():
            out.append((int(a), int(b)))
    return sorted(out)


def parts_received(parts: list[tuple[int, int]]) -> int:
    """How many bytes from the start the parts cover without a gap."""
    got = 0
    for a, b in parts:
        if a > got:
            break
        got = max(got, b)
    return got


def stage_part(
    store: ObjectStore, map_id: str, upload_id: str, name: str, start: int, data: bytes
) -> None:
    store.put_bytes(UploadKeys(map_id, upload_id).part(name, start, start + len(data)), data)


def read_parts(store: ObjectStore, map_id: str, upload_id: str, name: str, total: int) -> bytes:
    """The bytes [0, total) of a photo from its parts (NotFound if they do not cover it)."""
    k = UploadKeys(map_id, upload_id)
    out = bytearray()
    for a, b in staged_parts(store, map_id, upload_id, name):
        if b <= len(out):
            continue
        if a > len(out):
            break
        out += store.get_bytes(k.part(name, a, b))[len(out) - a :]
    if len(out) < total:
        raise NotFound(f"upload {upload_id}: {name} has {len(out)} of {total} bytes")
    return bytes(out[:total])


def drop_parts(store: ObjectStore, map_id: str, upload_id: str, name: str) -> None:
    forget(store, list(store.list(UploadKeys(map_id, upload_id).parts(name))))


def partial_photos(store: ObjectStore, map_id: str, upload_id: str) -> dict[str, int]:
    """Photos the session holds only parts of: name -> bytes received from the start."""
    prefix = UploadKeys(map_id, upload_id).prefix + "parts/"
    names = sorted({k[len(prefix) :].split("/")[0] for k in store.list(prefix)})
    return {n: parts_received(staged_parts(store, map_id, upload_id, n)) for n in names}


def record_refusal(
    store: ObjectStore, map_id: str, upload_id: str, name: str, refusal: dict[str, Any]
) -> None:
    """A photo of the session that was refused (shown name, status, reason): the job
    reports it as a photo set's refused photos are."""
    k = UploadKeys(map_id, upload_id)
    store.put_bytes(k.refusal(name), json.dumps(refusal).encode())


def refusals(store: ObjectStore, map_id: str, upload_id: str) -> list[dict[str, Any]]:
    out = []
    for key in store.list(UploadKeys(map_id, upload_id).refusals):
        with contextlib.suppress(NotFound, ValueError):
            out.append(json.loads(store.get_bytes(key)))
    return sorted(out, key=lambda r: str(r.get("name")))


def upload_commit(
    store: ObjectStore, map_id: str, upload_id: str
) -> tuple[dict[str, Any], str] | None:
    """The session's commit record and its tag, or None before anyone committed it."""
    try:
        raw, tag = store.get_tagged(UploadKeys(map_id, upload_id).commit)
    except NotFound:
        return None
    return json.loads(raw), tag


def put_upload_commit(
    store: ObjectStore, map_id: str, upload_id: str, record: dict[str, Any], tag: str | None
) -> bool:
    """Write the commit record by compare-and-set (`tag=None`: only if there is none):
    of two commits racing, one claims the session."""
    body = json.dumps(record).encode()
    return store.put_if(UploadKeys(map_id, upload_id).commit, body, tag)


def drop_upload_commit(store: ObjectStore, map_id: str, upload_id: str) -> None:
    """Release a claim whose commit failed (best effort), so that it can be tried again."""
    forget(store, [UploadKeys(map_id, upload_id).commit])


def accept_upload(
    store: ObjectStore,
    map_id: str,
    upload_id: str,
    mode: str,
    names: list[str],
    *,
    gcp: bytes | None = None,
    refused: list[dict[str, Any]] | None = None,
    job_id: str | None = None,
) -> BuildJobMessage:
    """The session's staged photos `names` (in this order) as one accepted photo set:
    `accept_photoset`, the one acceptance step, reading each from the session."""
    k = UploadKeys(map_id, upload_id)

    def reader(name: str) -> Callable[[], bytes]:
        return lambda: store.get_bytes(k.photo(name))

    photos = [Photo(n, reader(n)) for n in names]
    return accept_photoset(store, map_id, mode, photos, gcp=gcp, refused=refused, job_id=job_id)


def forget_upload_staging(store: ObjectStore, map_id: str, upload_id: str) -> None:
    """The staged photos and parts of a committed session (they are the photo set's
    now); the session, its refusals and its commit record stay (best effort)."""
    k = UploadKeys(map_id, upload_id)
    forget(store, [*store.list(k.photos), *store.list(k.prefix + "parts/")])
    forget(store, list(store.list(k.prefix + "sent/")))
