"""A map version on disk: a documented bundle directory.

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

Where a bundle lives in the object store, and how it is published there, is
contracts/mapstore.py's business: this module knows only the directory.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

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


class BundleError(ValueError):
    """Not a map bundle, or one of an unknown schema."""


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
