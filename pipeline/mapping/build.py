"""Build a map version from photos: the whole mapping pipeline, one function.

    summary = build_map(photos_dir, out_dir, gcp="gcp.csv")

features (Ray) -> retrieval -> pairs -> matching (Ray) -> database -> mapper -> merge
-> geo-referencing -> bundle (docs/map_bundle.md). The bundle directory is written under a
temporary name and renamed when complete, so a failed build leaves nothing half-done.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, is_dataclass
from pathlib import Path

import numpy as np

from pipeline import mapbundle, parallel
from pipeline.mapping import database as dbm
from pipeline.mapping.features import (
    FeatureOptions,
    ImageFeatures,
    PhotoFailure,
    extract_features,
    list_photos,
)
from pipeline.mapping.georef import GCP, GeorefOptions, GeorefResult, georeference, read_gcp_csv
from pipeline.mapping.mapper import MapperOptions, registered_names, run_mapper
from pipeline.mapping.matching import MatchOptions, PairResult, match_pairs, write_to_database
from pipeline.mapping.merge import MergeReport, boundary_pairs
from pipeline.mapping.pairs import PairOptions, select_pairs
from pipeline.mapping.retrieval import RetrievalIndex

# progress(stage, done, total): `total` 0 means "no count, just started"
ProgressFn = Callable[[str, int, int], None]

STAGES = ("features", "retrieval", "matching", "mapping", "merging", "georeferencing", "bundle")


class BuildError(ValueError):
    """The photos cannot make a map (none readable, nothing registered, bad arguments)."""


@dataclass(frozen=True)
class BuildOptions:
    features: FeatureOptions = field(default_factory=FeatureOptions)
    pairs: PairOptions = field(default_factory=PairOptions)
    match: MatchOptions = field(default_factory=MatchOptions)
    mapper: MapperOptions = field(default_factory=MapperOptions)
    georef: GeorefOptions = field(default_factory=GeorefOptions)
    camera: dbm.CameraSpec | None = None  # known intrinsics instead of EXIF
    merge_rounds: int = 2  # 0 disables merging
    localization_index: bool = True  # build pipeline.localization.index when present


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


def resolve_photos(
    photos: str | os.PathLike | Sequence[str | os.PathLike],
) -> list[tuple[str, str]]:
    """(name, path) in capture order. A directory: its files in name order. A list: in the
    given order, named by file name (names must be unique: they are the map's keys)."""
    if isinstance(photos, str | os.PathLike):
        p = Path(photos)
        if not p.is_dir():
            raise BuildError(f"photo directory not found: {p}")
        items = list_photos(p)
    else:
        items = [(Path(x).name, os.fspath(x)) for x in photos]
    names = [n for n, _ in items]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise BuildError(f"photo names must be unique; repeated: {', '.join(dupes[:5])}")
    if not items:
        raise BuildError("no photos given")
    return items


def stage_images(features: Sequence[ImageFeatures], image_dir: Path) -> None:
    """Links under the map's names, so COLMAP (colours) reads every photo from one dir."""
    image_dir.mkdir(parents=True, exist_ok=True)
    for f in features:
        link = image_dir / f.name
        if not link.exists():
            try:
                link.symlink_to(Path(f.path).resolve())
            except OSError:
                shutil.copyfile(f.path, link)


def match_and_store(
    db,
    pairs: Sequence[tuple[int, int]],
    features: Sequence[ImageFeatures],
    image_ids: Sequence[int],
    cameras: Sequence[object],
    options: MatchOptions,
    step: Callable[[int], None] | None,
    capture_gap: Callable[[int, int], int | None] | None = None,
) -> tuple[list[PairResult], int]:
    """Match and verify (Ray), then write (driver). `capture_gap(i, j)`: how far apart the
    two photos were taken in the walk (None: unknown); default |i - j|."""
    if not pairs:
        return [], 0
    results = match_pairs(
        pairs,
        [f.keypoints for f in features],
        [f.descriptors for f in features],
        cameras,
        options,
        progress=step,
    )
    return results, write_to_database(db, image_ids, results, options, capture_gap)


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


def finish_bundle(
    tmp_dir: Path,
    out_dir: Path,
    *,
    rec,
    georef: GeorefResult,
    db,
    groups: dict[tuple, int],
    photos: list[dict],
    failures: list[PhotoFailure],
    retrieval: RetrievalIndex,
    fragments: int,
    photos_given: int,
    timer: Timer,
    report: dict,
    gcp_path: str | os.PathLike | None,
    options: BuildOptions,
    pairs_matched: int,
    pairs_verified: int,
    warnings: list[str],
    kind: str,
) -> BuildSummary:
    """Write every bundle file into tmp_dir, then rename it to out_dir."""
    with timer.stage("bundle"):
        write_model(rec, tmp_dir / mapbundle.MODEL_DIR)
        reg = registered_names(rec)
        keep = [k for k, n in enumerate(retrieval.names) if n in reg]
        RetrievalIndex(
            retrieval.words, [retrieval.names[k] for k in keep], retrieval.vectors[keep]
        ).save(tmp_dir / mapbundle.RETRIEVAL)
        cams = refine_cameras_json(cameras_json(db, groups), rec)
        db.close()  # before the localisation index opens it, and before the rename
        (tmp_dir / mapbundle.CAMERAS).write_text(json.dumps(cams, indent=2))
        for p in photos:
            if p["state"] == "extracted":
                p["state"] = "registered" if p["name"] in reg else "unregistered"
        unregistered = [
            PhotoFailure(p["name"], "unregistered: no model could place it")
            for p in photos
            if p["state"] == "unregistered"
        ]
        all_failures = [f.to_json() for f in failures + unregistered]
        (tmp_dir / mapbundle.PHOTOS).write_text(json.dumps(photos, indent=2))
        (tmp_dir / mapbundle.FAILURES).write_text(json.dumps(all_failures, indent=2))
        if gcp_path:
            shutil.copyfile(gcp_path, tmp_dir / mapbundle.GCP)
        ms = model_stats(rec)
        stats = {
            "photos_given": photos_given,
            **ms,
            "registered_ratio": round(ms["photos_registered"] / max(1, photos_given), 4),
            "fragments": fragments,
            "metric": georef.metric,
            "failed": len(all_failures),
        }
        (tmp_dir / mapbundle.STATS).write_text(json.dumps(stats, indent=2))
    if options.localization_index:
        with timer.stage("localization_index"):
            add_localization_index(tmp_dir, warnings)
    timer.timings["total"] = round(sum(v for k, v in timer.timings.items() if k != "total"), 3)
    timer.cpu["total"] = round(sum(v for k, v in timer.cpu.items() if k != "total"), 3)
    report.update(
        {
            "kind": kind,
            "timings_s": timer.timings,
            "cpu_s": timer.cpu,
            "georeferencing": georef.to_json(),
            "pairs_matched": pairs_matched,
            "pairs_verified": pairs_verified,
            "options": _jsonable(options),
            "warnings": warnings,
        }
    )
    (tmp_dir / mapbundle.REPORT).write_text(json.dumps(_jsonable(report), indent=2))
    files = sorted(p.relative_to(tmp_dir).as_posix() for p in tmp_dir.rglob("*") if p.is_file())
    manifest = {
        "schema": mapbundle.SCHEMA,
        "created_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "kind": kind,
        "files": files,
    }
    (tmp_dir / mapbundle.MANIFEST).write_text(json.dumps(manifest, indent=2))
    if out_dir.exists():
        shutil.rmtree(out_dir)
    os.replace(tmp_dir, out_dir)
    return BuildSummary(
        bundle_dir=os.fspath(out_dir),
        photos_given=photos_given,
        photos_registered=stats["photos_registered"],
        points=stats["points"],
        fragments=fragments,
        mean_reprojection_error_px=stats["mean_reprojection_error_px"],
        metric=georef.metric,
        failures=all_failures,
        timings_s=dict(timer.timings),
        cpu_s=dict(timer.cpu),
        pairs_matched=pairs_matched,
        pairs_verified=pairs_verified,
        warnings=warnings,
    )


def prepare_out_dir(out_dir: str | os.PathLike) -> tuple[Path, Path]:
    out = Path(out_dir)
    if out.exists() and any(out.iterdir()):
        raise BuildError(f"output directory is not empty: {out}")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.building."))
    return out, tmp


def merge_fragments(
    *,
    models: list,
    db,
    db_path: Path,
    image_dir: Path,
    work: Path,
    names: list[str],
    features: list[ImageFeatures],
    image_ids: list[int],
    cameras: list,
    similarity: np.ndarray | None,
    matched: set[tuple[int, int]],
    options: BuildOptions,
    timer: Timer,
    candidates: set[str] | None = None,
    capture_gap: Callable[[int, int], int | None] | None = None,
) -> tuple[list, MergeReport]:
    """Re-match across fragment boundaries and continue the largest model (merge.py).
    `candidates`: the photos that should be in the model (default: all)."""
    want = set(names) if candidates is None else candidates
    # COLMAP lets models overlap (max_model_overlap): one whose photos are in the main model
    # already is no fragment
    models = _drop_covered(models)
    report = MergeReport(
        fragments_before=len(models),
        fragments_after=len(models),
        registered_before=models[0].num_reg_images() if models else 0,
        registered_after=models[0].num_reg_images() if models else 0,
        pairs_added=0,
        verified_added=0,
        rounds=0,
    )
    for rnd in range(options.merge_rounds):
        main = registered_names(models[0])
        if len(models) <= 1 and want <= main:
            break
        pairs = boundary_pairs(names, main, similarity, matched, window=2 * options.pairs.window)
        # only photos we still want placed drive new pairs
        pairs = [(i, j) for i, j in pairs if names[i] in want and names[j] in want]
        report.rounds = rnd + 1
        with timer.stage("merging"):
            step = timer.counter("merging", len(pairs))
            results, verified = match_and_store(
                db, pairs, features, image_ids, cameras, options.match, step, capture_gap
            )
            matched.update(pairs)
            report.pairs_added += len(pairs)
            report.verified_added += verified
            # Continuing the model costs a global bundle adjustment; it is only worth it
            # when some outside photo now has a link strong enough to register from.
            strong = options.mapper.abs_pose_min_num_inliers
            useful = sum(
                1
                for r in results
                if r.num_inliers >= strong and ((names[r.i] in main) != (names[r.j] in main))
            )
            if useful == 0:
                break
            seed_dir = work / f"merge{rnd}" / "input"
            write_model(models[0], seed_dir)
            before = models[0].num_reg_images()
            new_models = run_mapper(
                db_path, image_dir, work / f"merge{rnd}" / "out", options.mapper, seed_dir
            )
        if new_models and new_models[0].num_reg_images() >= before:
            models = _drop_covered(new_models)
        if models[0].num_reg_images() == before and verified == 0:
            break
    report.fragments_after = len(models)
    report.registered_after = models[0].num_reg_images()
    return models, report


def _drop_covered(models: list) -> list:
    """After merging, a leftover model whose photos are now mostly in the main one is not a
    fragment any more."""
    main = registered_names(models[0])
    keep = [models[0]]
    for m in models[1:]:
        names = registered_names(m)
        if len(names - main) >= max(2, len(names) // 2):
            keep.append(m)
    return keep


def build_map(
    photos: str | os.PathLike | Sequence[str | os.PathLike],
    out_dir: str | os.PathLike,
    gcp: str | os.PathLike | None = None,
    options: BuildOptions | None = None,
    progress: ProgressFn | None = None,
) -> BuildSummary:
    """Build a map bundle in `out_dir` (must not exist or be empty) from photos in capture
    order, optionally geo-referenced with a GCP CSV. Raises BuildError (and GCPError, a
    ValueError) on unusable input; unreadable photos are reported, not fatal."""
    options = options or BuildOptions()
    items = resolve_photos(photos)
    gcps: list[GCP] | None = read_gcp_csv(gcp) if gcp else None  # bad CSV fails early
    out, tmp = prepare_out_dir(out_dir)
    work = Path(tempfile.mkdtemp(prefix="indoornav-build-"))
    timer = Timer(progress)
    warnings: list[str] = []
    db = None
    try:
        with parallel.session() as ray_info, parallel.track_nodes() as tasks_by_node:
            with timer.stage("features"):
                ext = extract_features(
                    items, options.features, progress=timer.counter("features", len(items))
                )
            features = ext.features
            if len(features) < 2:
                raise BuildError(
                    f"only {len(features)} of {len(items)} photos could be read: "
                    + "; ".join(f"{f.name}: {f.reason}" for f in ext.failures[:5])
                )
            names = [f.name for f in features]
            image_dir = work / "images"
            stage_images(features, image_dir)
            db_path = tmp / mapbundle.DATABASE
            db = dbm.open_database(db_path)
            image_ids, groups = dbm.add_images(db, features, options.camera)
            cameras = dbm.cameras_by_image(db, image_ids)

            with timer.stage("retrieval"):
                retrieval = RetrievalIndex.learn([f.descriptors for f in features])
                retrieval.add(names, [f.descriptors for f in features])
                similarity = retrieval.scores(retrieval.vectors)

            with timer.stage("matching"):
                pairs = select_pairs(len(features), options.pairs, similarity)
                _, verified = match_and_store(
                    db,
                    pairs,
                    features,
                    image_ids,
                    cameras,
                    options.match,
                    timer.counter("matching", len(pairs)),
                )
            matched = set(pairs)

            with timer.stage("mapping"):
                models = run_mapper(db_path, image_dir, work / "sparse", options.mapper)
            if not models:
                raise BuildError(
                    f"no model could be built from {len(features)} photos "
                    f"({verified} of {len(pairs)} pairs verified): too little overlap"
                )
            fragments_first = len(models)
            merge_report = None
            if options.merge_rounds > 0 and (
                len(models) > 1 or models[0].num_reg_images() < len(features)
            ):
                models, merge_report = merge_fragments(
                    models=models,
                    db=db,
                    db_path=db_path,
                    image_dir=image_dir,
                    work=work,
                    names=names,
                    features=features,
                    image_ids=image_ids,
                    cameras=cameras,
                    similarity=similarity,
                    matched=matched,
                    options=options,
                    timer=timer,
                )
                verified += merge_report.verified_added
            rec = models[0]
            fragments = len(models)

            with timer.stage("georeferencing"):
                geo = georeference(rec, gcps, options.georef)
            warnings += geo.warnings

            failed = {f.name: f for f in ext.failures}
            photos_json = [
                {"name": n, "state": "failed" if n in failed else "extracted"} for n, _ in items
            ]
            report = {
                "ray": {
                    "address": ray_info.address or "local",
                    "cpus": ray_info.num_cpus,
                    # tasks per function and node: shows the work spread over a cluster
                    "tasks_by_node": tasks_by_node,
                    "nodes": parallel.node_names(),
                },
                "photos_given": len(items),
                "features_per_photo_median": int(np.median([len(f.keypoints) for f in features])),
                "fragments_first_pass": fragments_first,
                "merge": merge_report.to_json() if merge_report else None,
                "other_fragments": [
                    {"photos": m.num_reg_images(), "points": m.num_points3D()} for m in models[1:]
                ],
            }
            summary = finish_bundle(
                tmp,
                out,
                rec=rec,
                georef=geo,
                db=db,
                groups=groups,
                photos=photos_json,
                failures=ext.failures,
                retrieval=retrieval,
                fragments=fragments,
                photos_given=len(items),
                timer=timer,
                report=report,
                gcp_path=gcp,
                options=options,
                pairs_matched=len(matched),
                pairs_verified=verified,
                warnings=warnings,
                kind="build",
            )
            db = None
            return summary
    finally:
        if db is not None:
            db.close()
        shutil.rmtree(work, ignore_errors=True)
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
