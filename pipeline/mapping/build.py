"""Build a map version from photos: the whole mapping pipeline, one function.

    summary = build_map(photos_dir, out_dir, gcp="gcp.csv")

features (Ray) -> retrieval -> pairs -> matching (Ray) -> database -> mapper -> merge
-> geo-referencing -> bundle (assemble.py, docs/map_bundle.md). The bundle directory is
written under a temporary name and renamed when complete, so a failed build leaves nothing
half-done.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline import parallel
from pipeline.mapping import database as dbm
from pipeline.mapping.assemble import (
    BuildSummary,
    BundleContents,
    ProgressFn,
    Timer,
    Workspace,
    write_bundle,
    write_model,
)
from pipeline.mapping.features import (
    ExtractionResult,
    FeatureOptions,
    ImageFeatures,
    Photo,
    extract_features,
    list_photos,
    photo_label,
)
from pipeline.mapping.gcp_join import GcpJoin, gcp_join_warning, join_by_gcps
from pipeline.mapping.georef import GCP, GeorefOptions, georeference, read_gcp_csv
from pipeline.mapping.mapper import MapperOptions, registered_names, run_mapper
from pipeline.mapping.matching import MatchOptions, PairResult, match_pairs, write_to_database
from pipeline.mapping.merge import MergeReport, boundary_pairs
from pipeline.mapping.pairs import PairOptions, select_pairs
from pipeline.mapping.point_join import PointJoinOptions, join_by_points
from pipeline.mapping.retrieval import RetrievalIndex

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
    point_join: PointJoinOptions = field(default_factory=PointJoinOptions)
    localization_index: bool = True  # build pipeline.localization.index when present


@dataclass
class RayReport:
    """Where a build ran (report.json `ray`)."""

    address: str
    cpus: int
    # tasks per function and node: shows the work spread over a cluster (fills as they run)
    tasks_by_node: dict[str, dict[str, int]]
    nodes: dict[str, str]  # node id -> name

    def to_json(self) -> dict:
        return {
            "address": self.address,
            "cpus": self.cpus,
            "tasks_by_node": self.tasks_by_node,
            "nodes": self.nodes,
        }


@dataclass
class BuildReport:
    """What a build adds to report.json (assemble.write_bundle adds the rest)."""

    ray: RayReport
    photos_given: int
    features_per_photo_median: int
    fragments_first_pass: int
    merge: MergeReport | None
    other_fragments: list[tuple[int, int]]  # (photos, points) of each model but the map's
    # models no photo links to the map, joined through their own GCPs (gcp_join.py)
    joined_by_gcps: list[GcpJoin] = field(default_factory=list)

    def to_json(self) -> dict:
        return {
            "ray": self.ray.to_json(),
            "photos_given": self.photos_given,
            "features_per_photo_median": self.features_per_photo_median,
            "fragments_first_pass": self.fragments_first_pass,
            "merge": self.merge.to_json() if self.merge else None,
            "other_fragments": [{"photos": n, "points": p} for n, p in self.other_fragments],
            "joined_by_gcps": [j.to_json() for j in self.joined_by_gcps],
        }


PhotoArg = str | os.PathLike | Photo


def resolve_photos(
    photos: str | os.PathLike | Sequence[PhotoArg],
) -> list[tuple[str, Photo]]:
    """(name, photo) in capture order. A directory: its files in name order. A list: in the
    given order, paths named by file name, other photos (features.Photo) by their `name`;
    names must be unique (they are the map's keys) and plain file names."""
    if isinstance(photos, str | os.PathLike):
        p = Path(photos)
        if not p.is_dir():
            raise BuildError(f"photo directory not found: {p}")
        items: list[tuple[str, Photo]] = list(list_photos(p))  # Path is a Photo
    else:
        items = [_named(x) for x in photos]
    names = [n for n, _ in items]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise BuildError(f"photo names must be unique; repeated: {', '.join(dupes[:5])}")
    if not items:
        raise BuildError("no photos given")
    return items


def _named(photo: PhotoArg) -> tuple[str, Photo]:
    if isinstance(photo, str | os.PathLike):
        photo = Path(photo)
    name = photo.name
    # the name is a file name in the staging directory (stage_images)
    if not name or name in (".", "..") or "/" in name:
        raise BuildError(f"not a photo's file name: {name!r} ({photo_label(photo)})")
    return name, photo


def stage_images(photos: Sequence[tuple[str, Photo]], image_dir: Path) -> None:
    """Every photo under its map name in one directory of this machine, where COLMAP reads
    them (colours) on the node running the mapper: a path is linked, any other photo
    (from an object store) written there from its bytes."""
    image_dir.mkdir(parents=True, exist_ok=True)
    for name, photo in photos:
        dest = image_dir / name
        if dest.exists():
            continue
        if isinstance(photo, os.PathLike):
            try:
                dest.symlink_to(Path(photo).resolve())
                continue
            except OSError:
                pass
        tmp = dest.with_name(f".{name}.part")
        tmp.write_bytes(photo.read_bytes())
        os.replace(tmp, dest)


@dataclass
class ImageSet:
    """Photos to match, in one index space: a pair (i, j) indexes these lists."""

    names: list[str]
    features: list[ImageFeatures]
    image_ids: list[int]  # in the database
    cameras: list  # pycolmap cameras, one per photo
    similarity: np.ndarray | None = None  # retrieval scores between the photos
    # how far apart photos i and j were taken in the walk (None: unknown); default |i - j|
    capture_gap: Callable[[int, int], int | None] | None = None


def match_and_store(
    db,
    pairs: Sequence[tuple[int, int]],
    images: ImageSet,
    options: MatchOptions,
    step: Callable[[int], None] | None,
) -> tuple[list[PairResult], int]:
    """Match and verify (Ray), then write (driver)."""
    if not pairs:
        return [], 0
    results = match_pairs(
        pairs,
        [f.keypoints for f in images.features],
        [f.descriptors for f in images.features],
        images.cameras,
        options,
        progress=step,
        capture_gap=images.capture_gap,
    )
    return results, write_to_database(db, images.image_ids, results, options, images.capture_gap)


def prepare_out_dir(out_dir: str | os.PathLike) -> tuple[Path, Path]:
    out = Path(out_dir)
    if out.exists() and any(out.iterdir()):
        raise BuildError(f"output directory is not empty: {out}")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.building."))
    return out, tmp


@contextmanager
def workspace(out_dir: str | os.PathLike, prefix: str) -> Iterator[Workspace]:
    """`out_dir` must not exist or be empty. On leaving, the database is closed, the
    scratch directory removed, and so is the bundle if write_bundle did not complete it."""
    out, tmp = prepare_out_dir(out_dir)
    ws = Workspace(out, tmp, Path(tempfile.mkdtemp(prefix=prefix)))
    try:
        yield ws
    finally:
        ws.close_database()
        shutil.rmtree(ws.work, ignore_errors=True)
        if ws.tmp.exists():
            shutil.rmtree(ws.tmp, ignore_errors=True)


def merge_fragments(
    models: list,
    ws: Workspace,
    images: ImageSet,
    matched: set[tuple[int, int]],
    options: BuildOptions,
    timer: Timer,
) -> tuple[list, MergeReport]:
    """Re-match across fragment boundaries, join the fragments the matches place
    (point_join.py) and continue the largest model (merge.py), until every photo of
    `images` is in it or `options.merge_rounds` are done. `matched`: the pairs matched so
    far, updated."""
    # COLMAP lets models overlap (max_model_overlap): one whose photos are in the main model
    # already is no fragment
    models = _drop_covered(models)
    n = models[0].num_reg_images() if models else 0
    report = MergeReport(len(models), len(models), n, n, pairs_added=0, verified_added=0, rounds=0)
    for rnd in range(options.merge_rounds):
        main = registered_names(models[0])
        if len(models) <= 1 and set(images.names) <= main:
            break
        pairs = boundary_pairs(
            images.names, main, images.similarity, matched, window=options.pairs.boundary_window
        )
        report.rounds = rnd + 1
        with timer.stage("merging"):
            step = timer.counter("merging", len(pairs))
            results, verified = match_and_store(ws.db, pairs, images, options.match, step)
            matched.update(pairs)
            report.pairs_added += len(pairs)
            report.verified_added += verified
            models, joined = join_by_points(ws.db, models, options.point_join)
            report.joined_by_points += [j.to_json() for j in joined]
            # Continuing the model costs a global bundle adjustment; it is only worth it
            # when a fragment was joined (to adjust across the seam) or some outside photo
            # now has a link strong enough to register from.
            strong = options.mapper.abs_pose_min_num_inliers
            if not joined and not _links_out(results, images.names, main, strong):
                break
            before = models[0].num_reg_images()
            new_models = continue_model(models[0], ws, ws.work / f"merge{rnd}", options.mapper)
        if new_models and new_models[0].num_reg_images() >= before:
            models = _drop_covered(_with_fragments(new_models, models[1:]))
        if models[0].num_reg_images() == before and verified == 0 and not joined:
            break
    report.fragments_after = len(models)
    report.registered_after = models[0].num_reg_images()
    return models, report


def _with_fragments(new_models: list, fragments: list) -> list:
    """The continued mapper's models and the fragments it did not take in: the mapper
    returns the model it continued and the models it could start anew from the photos
    left, so a fragment it neither absorbed nor rebuilt would otherwise be lost."""
    known = set().union(*(registered_names(m) for m in new_models))
    left = []
    for m in fragments:
        names = registered_names(m)
        if len(names - known) >= max(2, len(names) // 2):
            left.append(m)
    return [*new_models, *sorted(left, key=lambda m: m.num_reg_images(), reverse=True)]


def _links_out(results: list[PairResult], names: list[str], main: set[str], strong: int) -> bool:
    """Whether some verified pair this strong links a photo of `main` to one outside it."""
    return any(
        r.num_inliers >= strong and ((names[r.i] in main) != (names[r.j] in main)) for r in results
    )


def continue_model(rec, ws: Workspace, root: Path, options: MapperOptions) -> list:
    """The incremental mapper continuing `rec` with the database's other photos (root/input:
    the model it starts from, root/out: what it writes)."""
    write_model(rec, root / "input")
    return run_mapper(ws.db_path, ws.image_dir, root / "out", options, root / "input")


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
    photos: str | os.PathLike | Sequence[PhotoArg],
    out_dir: str | os.PathLike,
    gcp: str | os.PathLike | None = None,
    options: BuildOptions | None = None,
    progress: ProgressFn | None = None,
) -> BuildSummary:
    """Build a map bundle in `out_dir` (must not exist or be empty) from photos in capture
    order (a directory, or a list of paths or features.Photo objects: the Ray tasks read
    each where they run), optionally geo-referenced with a GCP CSV. Raises BuildError (and
    GCPError, a ValueError) on unusable input; unreadable photos are reported, not fatal."""
    options = options or BuildOptions()
    items = resolve_photos(photos)
    gcps: list[GCP] | None = read_gcp_csv(gcp) if gcp else None  # bad CSV fails early
    timer = Timer(progress)
    with (
        workspace(out_dir, "indoornav-build-") as ws,
        parallel.session() as ray_info,
        parallel.track_nodes() as tasks_by_node,
    ):
        ext = _extract(items, options, timer)
        images, groups = _add_photos(ws, ext.features, items, options.camera)
        retrieval, images.similarity = _learn_retrieval(images, timer)
        matched = _match(ws, images, options, timer)
        models = _map(ws, images, matched, options, timer)
        first_pass = len(models)
        models, merge = _merge(models, ws, images, matched, options, timer)
        with timer.stage("georeferencing"):
            models, joined = join_by_gcps(models, gcps, options.georef.gcp_inlier_threshold_m)
            geo = georeference(models[0], gcps, options.georef)
        ray = RayReport(
            ray_info.address or "local", ray_info.num_cpus, tasks_by_node, parallel.node_names()
        )
        report = BuildReport(
            ray=ray,
            photos_given=len(items),
            features_per_photo_median=int(np.median([len(f.keypoints) for f in ext.features])),
            fragments_first_pass=first_pass,
            merge=merge,
            other_fragments=[(m.num_reg_images(), m.num_points3D()) for m in models[1:]],
            joined_by_gcps=joined,
        )
        contents = BundleContents(
            kind="build",
            models=models,
            georef=geo,
            camera_groups=groups,
            photos=[n for n, _ in items],
            failed={f.name for f in ext.failures},
            failures=ext.failures,
            retrieval=retrieval,
            pairs_matched=len(matched.pairs),
            pairs_verified=matched.verified,
            report=report,
            gcp=gcp,
            options=options,
            warnings=list(geo.warnings) + [gcp_join_warning(j) for j in joined],
            timer=timer,
        )
        return write_bundle(contents, ws)


def _extract(
    items: list[tuple[str, Photo]], options: BuildOptions, timer: Timer
) -> ExtractionResult:
    with timer.stage("features"):
        ext = extract_features(
            items, options.features, progress=timer.counter("features", len(items))
        )
    if len(ext.features) < 2:
        raise BuildError(
            f"only {len(ext.features)} of {len(items)} photos could be read: "
            + "; ".join(f"{f.name}: {f.reason}" for f in ext.failures[:5])
        )
    return ext


def _add_photos(
    ws: Workspace,
    features: list[ImageFeatures],
    items: list[tuple[str, Photo]],
    camera: dbm.CameraSpec | None,
) -> tuple[ImageSet, dict[tuple, int]]:
    """Staged for COLMAP (the photos with features), and in the bundle's database (one
    camera per EXIF group)."""
    stage_images(featured_photos(items, features), ws.image_dir)
    db = ws.open_database()
    image_ids, groups = dbm.add_images(db, features, camera)
    cameras = dbm.cameras_by_image(db, image_ids)
    return ImageSet([f.name for f in features], features, image_ids, cameras), groups


def featured_photos(
    items: list[tuple[str, Photo]], features: list[ImageFeatures]
) -> list[tuple[str, Photo]]:
    """The photos that have features (those worth staging for the mapper)."""
    have = {f.name for f in features}
    return [(n, p) for n, p in items if n in have]


def _learn_retrieval(images: ImageSet, timer: Timer) -> tuple[RetrievalIndex, np.ndarray]:
    """The map's own vocabulary, every photo's vector, and their similarities."""
    with timer.stage("retrieval"):
        descriptors = [f.descriptors for f in images.features]
        retrieval = RetrievalIndex.learn(descriptors)
        retrieval.add(images.names, descriptors)
        return retrieval, retrieval.scores(retrieval.vectors)


@dataclass
class Matched:
    """The pairs of a build matched so far (merging adds to them)."""

    pairs: set[tuple[int, int]]
    verified: int  # how many of them were verified


def _match(ws: Workspace, images: ImageSet, options: BuildOptions, timer: Timer) -> Matched:
    """The pairs chosen (pairs.py), matched and verified."""
    with timer.stage("matching"):
        pairs = select_pairs(len(images.names), options.pairs, images.similarity)
        step = timer.counter("matching", len(pairs))
        _, verified = match_and_store(ws.db, pairs, images, options.match, step)
    return Matched(set(pairs), verified)


def _map(
    ws: Workspace, images: ImageSet, matched: Matched, options: BuildOptions, timer: Timer
) -> list:
    """The mapper's models, largest first; at least one."""
    with timer.stage("mapping"):
        models = run_mapper(ws.db_path, ws.image_dir, ws.work / "sparse", options.mapper)
    if not models:
        raise BuildError(
            f"no model could be built from {len(images.names)} photos "
            f"({matched.verified} of {len(matched.pairs)} pairs verified): too little overlap"
        )
    return models


def _merge(
    models: list,
    ws: Workspace,
    images: ImageSet,
    matched: Matched,
    options: BuildOptions,
    timer: Timer,
) -> tuple[list, MergeReport | None]:
    """Fragments joined and photos left out placed (merge_fragments), if there are any."""
    if not (
        options.merge_rounds > 0
        and (len(models) > 1 or models[0].num_reg_images() < len(images.names))
    ):
        return models, None
    models, report = merge_fragments(models, ws, images, matched.pairs, options, timer)
    matched.verified += report.verified_added
    return models, report
