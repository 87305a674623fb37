"""A map version: a documented bundle directory, published atomically to an ObjectStore.

Bundle layout (docs/map_bundle.md is the reference):

    manifest.json    schema, map id, creation time, list of files
    model/           the geo-referenced COLMAP model, binary (pycolmap.Reconstruction(dir))
    database.db      COLMAP database: cameras, keypoints + descriptors, matches
    cameras.json     intrinsics of each camera and the EXIF group it stands for
    photos.json      every photo given, in capture order, with its state
    retrieval.npz    global-descriptor vocabulary + one vector per registered photo
    stats.json       photos given / registered, points, fragments, reprojection error, metric
    report.json      per-stage timings, options, merging, geo-referencing, warnings
    failures.json    photos that failed, each with its reason
    gcp.csv          the control points, when the map was built with them
    index/           the localisation index, when pipeline.localization.index exists

Store layout (contracts/storage.py):

    maps/{map_id}/versions/{NNNN}/...   one bundle, every object written first
    maps/{map_id}/CURRENT               the current version id, written last

Writing CURRENT is the publication: a reader that sees a version id sees all of it.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

from contracts.storage import NotFound, ObjectStore

SCHEMA = "indoornav-map/1"
MANIFEST = "manifest.json"
MODEL_DIR = "model"
DATABASE = "database.db"
CAMERAS = "cameras.json"
PHOTOS = "photos.json"
RETRIEVAL = "retrieval.npz"
STATS = "stats.json"
REPORT = "report.json"
FAILURES = "failures.json"
GCP = "gcp.csv"
INDEX_DIR = "index"

_VERSION_RE = re.compile(r"^\d{4,}$")


class BundleError(ValueError):
    """Not a map bundle, or one of an unknown schema."""


def _map_prefix(map_id: str) -> str:
    if not map_id or "/" in map_id or map_id in (".", ".."):
        raise ValueError(f"invalid map id: {map_id!r}")
    return f"maps/{map_id}"


def versions(store: ObjectStore, map_id: str) -> list[str]:
    """Every complete version of a map (its manifest was written), oldest first."""
    prefix = f"{_map_prefix(map_id)}/versions/"
    found = set()
    for key in store.list(prefix):
        parts = key[len(prefix) :].split("/")
        if len(parts) == 2 and parts[1] == MANIFEST and _VERSION_RE.match(parts[0]):
            found.add(parts[0])
    return sorted(found, key=int)


def current(store: ObjectStore, map_id: str) -> str | None:
    """The current version id of a map, or None if it was never published."""
    try:
        return store.get_bytes(f"{_map_prefix(map_id)}/CURRENT").decode().strip() or None
    except NotFound:
        return None


def publish(store: ObjectStore, map_id: str, bundle_dir: str | os.PathLike) -> str:
    """Upload a bundle as the next version and make it current; returns the version id.
    The manifest goes after every other object of the version, CURRENT after the
    manifest: a crash part-way leaves an incomplete version nobody points at."""
    bundle_dir = Path(bundle_dir)
    manifest = read_manifest(bundle_dir)
    prefix = _map_prefix(map_id)
    existing = [int(v) for v in versions(store, map_id)]
    # also skip numbers of incomplete uploads, so a retry never writes into their objects
    for key in store.list(f"{prefix}/versions/"):
        head = key[len(f"{prefix}/versions/") :].split("/")[0]
        if _VERSION_RE.match(head):
            existing.append(int(head))
    version = f"{(max(existing) + 1) if existing else 1:04d}"
    vprefix = f"{prefix}/versions/{version}"
    for p in sorted(bundle_dir.rglob("*")):
        rel = p.relative_to(bundle_dir).as_posix()
        if p.is_file() and rel != MANIFEST:
            store.put_file(f"{vprefix}/{rel}", p)
    manifest = {**manifest, "map_id": map_id, "version": version}
    store.put_bytes(f"{vprefix}/{MANIFEST}", json.dumps(manifest, indent=2).encode())
    store.put_bytes(f"{prefix}/CURRENT", version.encode())
    return version


def fetch(store: ObjectStore, map_id: str, version: str | None, dest: str | os.PathLike) -> Path:
    """Download a version (None: the current one) into `dest` (created; replaced if it
    exists) and return it. The download goes to a sibling temp dir first."""
    version = version or current(store, map_id)
    if version is None:
        raise NotFound(f"map {map_id!r} has no published version")
    vprefix = f"{_map_prefix(map_id)}/versions/{version}"
    if not store.exists(f"{vprefix}/{MANIFEST}"):
        raise NotFound(f"map {map_id!r} has no complete version {version}")
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=dest.parent, prefix=f".{dest.name}."))
    try:
        store.get_dir(vprefix, tmp)
        if dest.exists():
            shutil.rmtree(dest)
        os.replace(tmp, dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return dest


def read_manifest(bundle_dir: str | os.PathLike) -> dict:
    path = Path(bundle_dir) / MANIFEST
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise BundleError(f"{bundle_dir} is not a map bundle (no {MANIFEST})") from None
    if manifest.get("schema") != SCHEMA:
        raise BundleError(f"{bundle_dir}: unknown bundle schema {manifest.get('schema')!r}")
    return manifest


@dataclass
class MapBundle:
    """A bundle on local disk, checked on load; heavy parts are loaded on demand."""

    root: Path
    manifest: dict
    stats: dict
    report: dict
    failures: list[dict]
    photos: list[dict]
    cameras: list[dict]

    @property
    def model_dir(self) -> Path:
        return self.root / MODEL_DIR

    @property
    def database_path(self) -> Path:
        return self.root / DATABASE

    @property
    def retrieval_path(self) -> Path:
        return self.root / RETRIEVAL

    @property
    def index_dir(self) -> Path:
        return self.root / INDEX_DIR

    @property
    def gcp_path(self) -> Path | None:
        p = self.root / GCP
        return p if p.is_file() else None

    @property
    def metric(self) -> bool:
        return bool(self.stats.get("metric"))

    def reconstruction(self):
        import pycolmap

        return pycolmap.Reconstruction(self.model_dir)

    def retrieval(self):
        from pipeline.mapping.retrieval import RetrievalIndex

        return RetrievalIndex.load(self.retrieval_path)


def load(bundle_dir: str | os.PathLike) -> MapBundle:
    root = Path(bundle_dir)
    manifest = read_manifest(root)
    for required in (MODEL_DIR, DATABASE, STATS):
        if not (root / required).exists():
            raise BundleError(f"{root}: incomplete bundle, missing {required}")

    def js(name, default):
        p = root / name
        return json.loads(p.read_text()) if p.is_file() else default

    return MapBundle(
        root=root,
        manifest=manifest,
        stats=js(STATS, {}),
        report=js(REPORT, {}),
        failures=js(FAILURES, []),
        photos=js(PHOTOS, []),
        cameras=js(CAMERAS, []),
    )
