"""The last stage of a build or a grow: the bundle (docs/map_bundle.md) from what they made.

    with build.workspace(out_dir, "indoornav-build-") as ws:
        ...                                      # the database is written in ws.tmp
        summary = write_bundle(BundleContents(...), ws)

A `Workspace` is where a build writes: the bundle under a temporary name next to its final
place (the database is written there from the start), renamed when complete, and a scratch
directory. `BundleContents` is everything else that goes into the bundle; `write_bundle`
writes it, times it, and returns the `BuildSummary`.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import shutil
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, is_dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from pipeline import mapbundle, parallel
from pipeline.mapping import database as dbm
from pipeline.mapping.features import PhotoFailure
from pipeline.mapping.georef import GeorefResult
from pipeline.mapping.mapper import registered_names
from pipeline.mapping.retrieval import RetrievalIndex

if TYPE_CHECKING:
    from pipeline.mapping.build import BuildOptions

# progress(stage, done, total): `total` 0 means "no count, just started"
ProgressFn = Callable[[str, int, int], None]


@dataclass
class BuildSummary:
    bundle_dir: str
    photos_given: int
    photos_registered: int
    points: int
    fragments: int
    mean_reprojection_error_px: float
    metric: bool
    failures: list[dict]
    timings_s: dict[str, float]
    pairs_matched: int
    pairs_verified: int
    warnings: list[str] = field(default_factory=list)
    cpu_s: dict[str, float] = field(default_factory=dict)  # CPU seconds per stage
    registered_new: int | None = None  # grow only: photos of the new set registered

    @property
    def registered_ratio(self) -> float:
        return self.photos_registered / self.photos_given if self.photos_given else 0.0

    def to_json(self) -> dict:
        d = asdict(self)
        d["registered_ratio"] = round(self.registered_ratio, 4)
        return d


class Timer:
    """Wall time per stage, and CPU time (the driver's, all threads, plus its Ray tasks'):
    wall time depends on what else the machine runs, CPU time much less."""

    def __init__(self, progress: ProgressFn | None):
        self.timings: dict[str, float] = {}
        self.cpu: dict[str, float] = {}
        self.progress = progress

    @contextmanager
    def stage(self, name: str):
        if self.progress:
            self.progress(name, 0, 0)
        t0 = time.perf_counter()
        c0 = time.process_time() + parallel.task_cpu_seconds()
        try:
            yield
        finally:
            self.timings[name] = round(self.timings.get(name, 0.0) + time.perf_counter() - t0, 3)
            c = time.process_time() + parallel.task_cpu_seconds() - c0
            self.cpu[name] = round(self.cpu.get(name, 0.0) + c, 3)

    def counter(self, name: str, total: int) -> Callable[[int], None]:
        done = [0]
        if self.progress:
            self.progress(name, 0, total)

        def step(n: int) -> None:
            done[0] += n
            if self.progress:
                self.progress(name, done[0], total)

        return step

    def add_totals(self) -> None:
        """`total`: the sum of the stages (wall and CPU)."""
        self.timings["total"] = round(sum(v for k, v in self.timings.items() if k != "total"), 3)
        self.cpu["total"] = round(sum(v for k, v in self.cpu.items() if k != "total"), 3)


@dataclass
class Workspace:
    out: Path  # the bundle's place once complete
    tmp: Path  # the bundle while it is written (next to `out`, renamed to it)
    work: Path  # scratch: staged photos, mapper output
    db: Any = None  # the bundle's COLMAP database (in `tmp`) while open

    @property
    def db_path(self) -> Path:
        return self.tmp / mapbundle.DATABASE

    @property
    def image_dir(self) -> Path:
        """Every photo under its map name (stage_images), where COLMAP reads them."""
        return self.work / "images"

    def open_database(self):
        self.db = dbm.open_database(self.db_path)
        return self.db

    def close_database(self) -> None:
        if self.db is not None:
            self.db.close()
            self.db = None


class ReportPart(Protocol):
    """What a build or a grow adds to report.json (build.BuildReport, grow.GrowReport)."""

    def to_json(self) -> dict: ...


@dataclass
class BundleContents:
    """Everything a bundle holds besides its database (written in the workspace already)."""

    kind: str  # "build" | "grow" | "refresh" | "merge"
    models: list  # the mapper's models (pycolmap.Reconstruction), the map first, geo-referenced
    georef: GeorefResult
    camera_groups: dict[tuple, int]  # EXIF group -> camera id (database.add_images)
    photos: list[str]  # every photo given, in capture order
    failed: set[str]  # of those, the ones that never reached the mapper
    failures: list[PhotoFailure]  # their reasons (unregistered photos are added on writing)
    retrieval: RetrievalIndex  # every photo's vector; kept: those the map may still place
    pairs_matched: int
    pairs_verified: int
    report: ReportPart
    gcp: str | os.PathLike | None  # the control points the map is aligned with: copied
    options: BuildOptions
    warnings: list[str]  # write_bundle may add its own
    timer: Timer  # the stages so far; write_bundle adds "bundle" and "localization_index"
    retired: dict[str, str] = field(default_factory=dict)  # refresh: photo -> why it left


def write_bundle(contents: BundleContents, ws: Workspace) -> BuildSummary:
    """Write every bundle file into ws.tmp, then rename it to ws.out."""
    c, timer = contents, contents.timer
    with timer.stage("bundle"):
        failures = _write_map_files(c, ws)
        stats = _write_stats(c, ws.tmp, len(failures))
    if c.options.localization_index:
        with timer.stage("localization_index"):
            add_localization_index(ws.tmp, c.warnings)
    timer.add_totals()
    _write_json(ws.tmp / mapbundle.REPORT, _jsonable(_report(c)))
    _write_manifest(ws.tmp, c.kind)
    if ws.out.exists():
        shutil.rmtree(ws.out)
    os.replace(ws.tmp, ws.out)
    return BuildSummary(
        bundle_dir=os.fspath(ws.out),
        photos_given=len(c.photos),
        photos_registered=stats["photos_registered"],
        points=stats["points"],
        fragments=len(c.models),
        mean_reprojection_error_px=stats["mean_reprojection_error_px"],
        metric=c.georef.metric,
        failures=failures,
        timings_s=dict(timer.timings),
        cpu_s=dict(timer.cpu),
        pairs_matched=c.pairs_matched,
        pairs_verified=c.pairs_verified,
        warnings=c.warnings,
    )


def _write_json(path: Path, obj) -> None:
    path.write_text(json.dumps(obj, indent=2))


def _write_map_files(c: BundleContents, ws: Workspace) -> list[dict]:
    """model/, retrieval.npz, cameras.json, photos.json, failures.json, gcp.csv; closes the
    database. Returns the failures as written (those given, then the unregistered)."""
    rec, tmp = c.models[0], ws.tmp
    write_model(rec, tmp / mapbundle.MODEL_DIR)
    reg = registered_names(rec)
    r = c.retrieval
    # The registered photos and those no model placed yet: a grow matches its new photos
    # with both, so that photos taken in between pull a fragmented map together. Every
    # second photo of full-1's first 120 (21 of 60 placed, 7 fragments) grown with the
    # rest: 53 of 120 in 11 fragments with the registered ones alone, 120 of 120 in one
    # with both (issue 18). Retired and failed photos are left out.
    keep = [k for k, n in enumerate(r.names) if n not in c.retired and n not in c.failed]
    RetrievalIndex(r.words, [r.names[k] for k in keep], r.vectors[keep]).save(
        tmp / mapbundle.RETRIEVAL
    )
    cams = refine_cameras_json(cameras_json(ws.db, c.camera_groups), rec)
    ws.close_database()  # before the localisation index opens it, and before the rename
    _write_json(tmp / mapbundle.CAMERAS, cams)
    states = {
        n: "failed" if n in c.failed else "registered" if n in reg
        else "retired" if n in c.retired else "unregistered"
        for n in c.photos
    }  # fmt: skip
    unregistered = [
        PhotoFailure(n, "unregistered: no model could place it")
        for n in c.photos
        if states[n] == "unregistered"
    ]
    failures = [f.to_json() for f in c.failures + unregistered]
    _write_json(tmp / mapbundle.PHOTOS, [
        {"name": n, "state": states[n], **({"reason": c.retired[n]} if states[n] == "retired" else {})}
        for n in c.photos
    ])  # fmt: skip
    _write_json(tmp / mapbundle.FAILURES, failures)
    if c.gcp:
        shutil.copyfile(c.gcp, tmp / mapbundle.GCP)
    return failures


def _write_stats(c: BundleContents, tmp: Path, failed: int) -> dict:
    ms = model_stats(c.models[0])
    given = len(c.photos)
    stats = {
        "photos_given": given,
        **ms,
        "registered_ratio": round(ms["photos_registered"] / max(1, given), 4),
        "fragments": len(c.models),
        "metric": c.georef.metric,
        "failed": failed,
    }
    _write_json(tmp / mapbundle.STATS, stats)
    return stats


def _report(c: BundleContents) -> dict:
    return {
        **c.report.to_json(),
        "kind": c.kind,
        "timings_s": c.timer.timings,
        "cpu_s": c.timer.cpu,
        "georeferencing": c.georef.to_json(),
        "pairs_matched": c.pairs_matched,
        "pairs_verified": c.pairs_verified,
        "options": _jsonable(c.options),
        "warnings": c.warnings,
    }


def _write_manifest(tmp: Path, kind: str) -> None:
    """Written last: it lists every file of the bundle."""
    files = sorted(p.relative_to(tmp).as_posix() for p in tmp.rglob("*") if p.is_file())
    manifest = {
        "schema": mapbundle.SCHEMA,
        "created_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "kind": kind,
        "files": files,
    }
    _write_json(tmp / mapbundle.MANIFEST, manifest)


def _jsonable(o):
    if is_dataclass(o):
        return {k: _jsonable(v) for k, v in asdict(o).items()}
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.generic):
        return o.item()
    return o


def write_model(rec, model_dir: Path) -> None:
    model_dir.mkdir(parents=True, exist_ok=True)
    rec.write_binary(os.fspath(model_dir))


def model_stats(rec) -> dict:
    return {
        "photos_registered": int(rec.num_reg_images()),
        "points": int(rec.num_points3D()),
        "mean_reprojection_error_px": round(float(rec.compute_mean_reprojection_error()), 4),
        "mean_track_length": round(float(rec.compute_mean_track_length()), 3),
        "mean_observations_per_photo": round(
            float(rec.compute_mean_observations_per_reg_image()), 2
        ),
    }


def cameras_json(db, groups: dict[tuple, int]) -> list[dict]:
    by_id = {c.camera_id: c for c in db.read_all_cameras()}
    out = []
    for key, cid in groups.items():
        c = by_id[cid]
        out.append(
            {
                "camera_id": cid,
                "model": c.model.name,
                "width": c.width,
                "height": c.height,
                "params": [float(x) for x in c.params],
                "group": {
                    "width": key[0],
                    "height": key[1],
                    "make": key[2],
                    "model": key[3],
                    "focal_length_35mm": key[4],
                },
            }
        )
    return out


def refine_cameras_json(cams: list[dict], rec) -> list[dict]:
    """Intrinsics as refined by bundle adjustment (what localisation must use)."""
    for c in cams:
        if rec.exists_camera(c["camera_id"]):
            c["params"] = [float(x) for x in rec.camera(c["camera_id"]).params]
    return cams


def add_localization_index(bundle_dir: Path, warnings: list[str]) -> None:
    """Build the localisation helper's retrieval index into the bundle, if that module
    exists in this checkout; the bundle is complete without it (localisation builds it
    itself), so its absence is only noted."""
    try:
        from pipeline.localization import index as loc_index  # type: ignore[import-not-found]
    except ImportError:
        warnings.append("pipeline.localization.index not available: no localisation index")
        return
    loc_index.build_index(bundle_dir)
