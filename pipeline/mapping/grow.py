"""Grow: add a new photo set to an existing map without re-matching the old photos.

Selective matching, after the study, improved with retrieval:
- new photos with each other: windowed pairs + retrieval (as a build);
- new photos against the map: each new photo with its `k` most similar map photos (the
  map's own retrieval index), and every `rep_every`-th new photo (the representatives) with
  map photos spread evenly over the map's capture order, which catches a new set that
  starts somewhere retrieval ranks poorly.
Old photos are never matched with each other again: their matches are in the database.

Then the map's model is continued by the incremental mapper (register, triangulate, bundle
adjust) and put back in the map's frame: a similarity fitted on the old photos' camera
centres (before -> after) undoes any drift of the gauge, so an old map's coordinates stay
valid; new GCPs, if given, are then applied with the map's own.

A set that does not connect (no new photo with a verified pair to a map photo, or none
registered) raises GrowError and writes nothing: the map is left unchanged.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import mapbundle, parallel
from pipeline.mapping import database as dbm
from pipeline.mapping.assemble import (
    BuildSummary,
    BundleContents,
    ProgressFn,
    Timer,
    Workspace,
    write_bundle,
)
from pipeline.mapping.build import (
    BuildError,
    BuildOptions,
    ImageSet,
    PhotoArg,
    continue_model,
    featured_photos,
    match_and_store,
    merge_fragments,
    resolve_photos,
    stage_images,
    workspace,
)
from pipeline.mapping.features import (
    ExifCamera,
    ExtractionResult,
    ImageFeatures,
    Photo,
    PhotoFailure,
    extract_features,
)
from pipeline.mapping.gcp_join import gcp_join_warning, join_by_gcps
from pipeline.mapping.georef import (
    GCP,
    GeorefResult,
    Similarity,
    camera_centres,
    georeference,
    read_gcp_csv,
    umeyama,
)
from pipeline.mapping.mapper import registered_names
from pipeline.mapping.merge import MergeReport
from pipeline.mapping.pairs import retrieval_pairs, windowed_pairs
from pipeline.mapping.retrieval import RetrievalIndex

# refresh: (model in the map's frame, new photo names) -> (retired photos, report)
RetireFn = Callable[[Any, set[str]], tuple[dict[str, str], dict]]


class GrowError(BuildError):
    """The new photo set cannot be added (does not connect, or names clash)."""


@dataclass(frozen=True)
class GrowOptions:
    build: BuildOptions = field(default_factory=BuildOptions)
    k_map: int = 8  # map photos retrieved per new photo
    rep_every: int = 10  # every n-th new photo is a representative
    spread: int = 12  # map photos spread over the map, matched with each representative
    min_connect_inliers: int = 50  # a verified pair this strong links the set to the map


@dataclass
class GrowReport:
    """What a grow adds to report.json (assemble.write_bundle adds the rest)."""

    grown_from: str  # the map's version, or its directory when it has none
    photos_new: int
    pairs_new_map: int
    pairs_new_new: int
    new_photos_linked: int  # new photos with a strong verified pair to a map photo
    merge: MergeReport | None
    change: dict | None = None  # refresh: what change detection found and retired

    def to_json(self) -> dict:
        out = {
            "grown_from": self.grown_from,
            "photos_new": self.photos_new,
            "pairs_new_map": self.pairs_new_map,
            "pairs_new_new": self.pairs_new_new,
            "new_photos_linked": self.new_photos_linked,
            "merge": self.merge.to_json() if self.merge else None,
        }
        if self.change is not None:
            out["change"] = self.change
        return out


def _old_features(db, names_ids: list[tuple[str, int]]) -> list[ImageFeatures]:
    out = []
    for name, iid in names_ids:
        kp = np.asarray(db.read_keypoints(iid), np.float32)
        desc = np.asarray(db.read_descriptors(iid).data, np.uint8)
        out.append(ImageFeatures(name, "", ExifCamera(0, 0), kp, desc))
    return out


def _groups_from_cameras(cams: list[dict]) -> dict[tuple, int]:
    out = {}
    for c in cams:
        g = c["group"]
        key = (g["width"], g["height"], g["make"], g["model"], g["focal_length_35mm"])
        out[key] = c["camera_id"]
    return out


def grow_map(
    bundle_dir: str | os.PathLike,
    photos: str | os.PathLike | Sequence[PhotoArg],
    out_dir: str | os.PathLike,
    gcp: str | os.PathLike | None = None,
    options: GrowOptions | None = None,
    progress: ProgressFn | None = None,
    *,
    retire: RetireFn | None = None,
    kind: str | None = None,
) -> BuildSummary:
    """Write a new bundle in `out_dir`: the map of `bundle_dir` plus the new photos (as
    build_map takes them). `bundle_dir` is only read. `retire` (refresh): called with the
    model in the map's frame and the new photos' names, takes out of the model what the
    new photos contradict and returns (the retired photos with their reasons, its report
    for report.json). `kind`: what the version's manifest calls it (default "grow", or
    "refresh" with `retire`; merge_maps.py says "merge")."""
    options = options or GrowOptions()
    bo = options.build
    bundle = mapbundle.load(bundle_dir)
    items = resolve_photos(photos)
    _refuse_known_names(bundle, items)
    new_gcps: list[GCP] = read_gcp_csv(gcp) if gcp else []
    timer = Timer(progress)
    with workspace(out_dir, "indoornav-grow-") as ws:
        shutil.copyfile(bundle.database_path, ws.db_path)
        ws.open_database()
        _forget_retired_pairs(ws.db, {p["name"] for p in bundle.photos if p["state"] == "retired"})
        old_rec = bundle.reconstruction()
        old_centres = camera_centres(old_rec)
        with parallel.session():
            ext = _extract_new(items, bo, timer)
            new = ext.features
            existing = _groups_from_cameras(bundle.cameras)
            new_ids, groups = dbm.add_images(ws.db, new, bo.camera, existing=existing)
            # map photos, in capture order, that are registered: the matching partners
            reg_old = [p["name"] for p in bundle.photos if p["name"] in old_centres]
            sims = _retrieve(bundle, new, timer)
            joint = _joint_photos(ws.db, reg_old, new, new_ids, sims, options)
            verified, linked = _match_with_map(ws, joint, options, timer)
            models = _continue_map(ws, old_rec, featured_photos(items, new), bo, timer)
            models, merge = _merge_new(models, ws, joint, sims, bo, timer)
            verified += merge.verified_added if merge else 0
            warnings: list[str] = []
            with timer.stage("georeferencing"):
                geo = _back_to_map_frame(models[0], old_centres, bundle, new_gcps, bo, warnings)
                if geo.metric and len(models) > 1:  # models no photo links, placed by GCPs
                    gcps = _all_gcps(bundle, new_gcps)
                    models, joined = join_by_gcps(models, gcps, bo.georef.gcp_inlier_threshold_m)
                    warnings += [gcp_join_warning(j) for j in joined]
            # Photos an earlier refresh retired stay retired (they are in no model).
            retired = {p["name"]: p.get("reason", "retired") for p in bundle.photos
                       if p.get("state") == "retired"}  # fmt: skip
            change = None
            if retire is not None:
                with timer.stage("change_detection"):
                    now_retired, change = retire(models[0], {n for n, _ in items})
                retired.update(now_retired)
            report = _grow_report(bundle, len(items), joint, len(linked), merge)
            report.change = change
            contents = BundleContents(
                kind=kind or ("grow" if retire is None else "refresh"),
                retired=retired,
                models=models,
                georef=geo,
                camera_groups=groups,
                photos=[p["name"] for p in bundle.photos] + [n for n, _ in items],
                failed=_old_failed(bundle) | {f.name for f in ext.failures},
                failures=_old_failures(bundle) + ext.failures,
                retrieval=_grown_index(sims.index, new),
                pairs_matched=len(joint.pairs),
                pairs_verified=verified,
                report=report,
                gcp=_combined_gcp_csv(bundle, new_gcps, ws.work),
                options=bo,
                warnings=warnings,
                timer=timer,
            )
            summary = write_bundle(contents, ws)
            summary.registered_new = len(registered_names(models[0]) & {f.name for f in new})
            return summary


def _forget_retired_pairs(db, retired: set[str]) -> int:
    """Retired photos stay retired: their pairs leave the working database, so that no
    mapper places them again (their matches to the photos they were retired beside would
    bring the old state back; before this every retired photo of a refreshed map was
    registered again by the next grow). Returns how many pairs went."""
    import pycolmap

    ids = {im.image_id for im in db.read_all_images() if im.name in retired}
    if not ids:
        return 0
    pairs = {pycolmap.pair_id_to_image_pair(p)
             for p in db.read_two_view_geometries()[0] + db.read_all_matches()[0]}  # fmt: skip
    pairs = {(a, b) for a, b in pairs if a in ids or b in ids}
    for a, b in pairs:
        if db.exists_two_view_geometry(a, b):
            db.delete_two_view_geometry(a, b)
        if db.exists_matches(a, b):
            db.delete_matches(a, b)
    return len(pairs)


def _refuse_known_names(bundle: mapbundle.MapBundle, items: list[tuple[str, Photo]]) -> None:
    clash = sorted({p["name"] for p in bundle.photos} & {n for n, _ in items})
    if clash:
        raise GrowError(
            f"{len(clash)} photo names are already in the map ({', '.join(clash[:3])}...): "
            "rename the new photos"
        )


def _extract_new(
    items: list[tuple[str, Photo]], options: BuildOptions, timer: Timer
) -> ExtractionResult:
    with timer.stage("features"):
        ext = extract_features(
            items, options.features, progress=timer.counter("features", len(items))
        )
    if not ext.features:
        raise GrowError("none of the new photos could be read")
    return ext


@dataclass
class _Similarity:
    """Retrieval scores of the new photos, against the map's photos and each other."""

    index: RetrievalIndex  # the map's
    new_old: np.ndarray  # rows: new photos, columns: index.names
    new_new: np.ndarray


def _retrieve(bundle: mapbundle.MapBundle, new: list[ImageFeatures], timer: Timer) -> _Similarity:
    with timer.stage("retrieval"):
        index = bundle.retrieval()
        vectors = np.stack([index.describe(f.descriptors) for f in new])
        return _Similarity(index, vectors @ index.vectors.T, vectors @ vectors.T)


@dataclass
class _Joint:
    """The photos a grow matches, in one index space: the map photos taking part first
    (`n_old` of them), then every new photo; `pairs` index it."""

    images: ImageSet
    n_old: int
    pairs: list[tuple[int, int]]


def _walk_gap(n_old: int, i: int, j: int) -> int | None:
    # new photos know their walk order; a map photo's distance to them does not
    return abs(i - j) if i >= n_old and j >= n_old else None


def _joint_photos(
    db,
    reg_old: list[str],
    new: list[ImageFeatures],
    new_ids: list[int],
    sims: _Similarity,
    options: GrowOptions,
) -> _Joint:
    """The map photos worth matching with the new ones (cross pairs), and every pair:
    new-map and new-new (windowed + retrieval, as a build); never map-map. Map photos no
    model placed yet are partners too (the map's retrieval index keeps them), so photos
    taken in between can pull a fragmented map together."""
    id_by_name = {im.name: im.image_id for im in db.read_all_images()}
    col = {n: k for k, n in enumerate(sims.index.names)}
    cross = {
        (n, a) for n, a in _cross_pairs(sims, reg_old, options) if n in id_by_name and n in col
    }
    old_list = list(dict.fromkeys(n for n, _ in sorted(cross)))
    feats = _old_features(db, [(n, id_by_name[n]) for n in old_list]) + new
    ids = [id_by_name[n] for n in old_list] + new_ids
    M = len(old_list)
    images = ImageSet(
        old_list + [f.name for f in new],
        feats,
        ids,
        dbm.cameras_by_image(db, ids),
        capture_gap=partial(_walk_gap, M),
    )
    opos = {n: k for k, n in enumerate(old_list)}
    pairs = {(opos[n], M + a) for n, a in cross}
    bp = options.build.pairs
    nn = windowed_pairs(len(new), bp.window) | retrieval_pairs(
        sims.new_new, bp.retrieval_k, exclude_within=bp.window
    )
    pairs |= {(M + i, M + j) for i, j in nn}
    return _Joint(images, M, sorted(pairs))


def _cross_pairs(
    sims: _Similarity, reg_old: list[str], options: GrowOptions
) -> set[tuple[str, int]]:
    """(map photo, new photo index): each new photo with its `k_map` most similar map photos,
    every `rep_every`-th with `spread` map photos spread over the map's capture order."""
    names = sims.index.names
    cross: set[tuple[str, int]] = set()
    for a in range(len(sims.new_old)):
        for c in np.argsort(-sims.new_old[a])[: options.k_map]:
            cross.add((names[c], a))
    if reg_old:
        n_spread = min(options.spread, len(reg_old))
        spread = [reg_old[int(k)] for k in np.linspace(0, len(reg_old) - 1, n_spread)]
        for a in range(0, len(sims.new_old), max(1, options.rep_every)):
            for n in spread:
                cross.add((n, a))
    return cross


def _match_with_map(
    ws: Workspace, joint: _Joint, options: GrowOptions, timer: Timer
) -> tuple[int, set[int]]:
    """Matched and verified: (how many verified, the new photos linked to the map)."""
    with timer.stage("matching"):
        step = timer.counter("matching", len(joint.pairs))
        results, verified = match_and_store(
            ws.db, joint.pairs, joint.images, options.build.match, step
        )
    M = joint.n_old
    linked = {
        r.j - M for r in results if r.i < M <= r.j and r.num_inliers >= options.min_connect_inliers
    }
    if not linked:
        raise GrowError(
            "the new photo set does not connect to the map: none of its "
            f"{len(joint.images.names) - M} photos shares {options.min_connect_inliers}+ "
            "verified matches with the map's photos; the map is unchanged"
        )
    return verified, linked


def _continue_map(
    ws: Workspace, old_rec, new: list[tuple[str, Photo]], options: BuildOptions, timer: Timer
) -> list:
    """The map's model continued with the new photos (those with features); some of them
    registered."""
    with timer.stage("mapping"):
        stage_images(new, ws.image_dir)
        models = continue_model(old_rec, ws, ws.work, options.mapper)
    if not models or not (registered_names(models[0]) & {n for n, _ in new}):
        raise GrowError(
            f"none of the {len(new)} new photos could be registered in the map "
            "(they match it only weakly); the map is unchanged"
        )
    return models


def _merge_new(
    models: list,
    ws: Workspace,
    joint: _Joint,
    sims: _Similarity,
    options: BuildOptions,
    timer: Timer,
) -> tuple[list, MergeReport | None]:
    """The new photos that did not register get a boundary re-match, like a build."""
    new_names = set(joint.images.names[joint.n_old :])
    if options.merge_rounds <= 0 or new_names <= registered_names(models[0]):
        return models, None
    images = replace(joint.images, similarity=_joint_similarity(joint, sims))
    return merge_fragments(models, ws, images, set(joint.pairs), options, timer)


def _joint_similarity(joint: _Joint, sims: _Similarity) -> np.ndarray:
    """Retrieval scores in the joint index space; -inf between two map photos."""
    n, M = len(joint.images.names), joint.n_old
    col = {name: k for k, name in enumerate(sims.index.names)}
    sim = np.full((n, n), -np.inf, np.float32)
    for k, name in enumerate(joint.images.names[:M]):
        if name in col:
            sim[M:, k] = sims.new_old[:, col[name]]
            sim[k, M:] = sims.new_old[:, col[name]]
    sim[M:, M:] = sims.new_new
    return sim


def _grown_index(index: RetrievalIndex, new: list[ImageFeatures]) -> RetrievalIndex:
    """The map's retrieval index with the new photos added (its vocabulary kept)."""
    full = RetrievalIndex(index.words, list(index.names), index.vectors)
    full.add([f.name for f in new], [f.descriptors for f in new])
    return full


def _old_failed(bundle: mapbundle.MapBundle) -> set[str]:
    return {p["name"] for p in bundle.photos if p["state"] == "failed"}


def _old_failures(bundle: mapbundle.MapBundle) -> list[PhotoFailure]:
    """The map's failures but the unregistered photos: those may register now."""
    return [
        PhotoFailure(f["name"], f["reason"])
        for f in bundle.failures
        if not f["reason"].startswith("unregistered")
    ]


def _grow_report(
    bundle: mapbundle.MapBundle,
    photos_new: int,
    joint: _Joint,
    linked: int,
    merge: MergeReport | None,
) -> GrowReport:
    M = joint.n_old
    return GrowReport(
        grown_from=bundle.manifest.get("version") or os.fspath(bundle.root),
        photos_new=photos_new,
        pairs_new_map=sum(1 for i, j in joint.pairs if i < M <= j),
        pairs_new_new=sum(1 for i, j in joint.pairs if i >= M),
        new_photos_linked=linked,
        merge=merge,
    )


def _back_to_map_frame(
    rec,
    old_centres: dict[str, np.ndarray],
    bundle: mapbundle.MapBundle,
    new_gcps: list[GCP],
    options: BuildOptions,
    warnings: list[str],
) -> GeorefResult:
    now = camera_centres(rec)
    common = [n for n in old_centres if n in now]
    if len(common) >= 3:
        T = umeyama(np.array([now[n] for n in common]), np.array([old_centres[n] for n in common]))
        rec.transform(T.to_pycolmap())
    else:
        T = Similarity(1.0, np.eye(3), np.zeros(3))
        warnings.append("fewer than 3 old photos kept their registration: frame not restored")
    old_geo = bundle.report.get("georeferencing", {})
    # New GCPs, or a map that was not metric while it has GCPs (too few of their photos
    # were placed: a sparse first upload), are applied now; a metric map keeps its frame.
    if new_gcps or (not bundle.metric and bundle.gcp_path):
        return georeference(rec, _all_gcps(bundle, new_gcps), options.georef)
    return GeorefResult(
        metric=bundle.metric,
        method=f"kept ({old_geo.get('method', 'unknown')})",
        transform=T,
        gcp_used=list(old_geo.get("gcp_used", [])),
        gcp_rejected=list(old_geo.get("gcp_rejected", [])),
        warnings=[],
    )


def _all_gcps(bundle: mapbundle.MapBundle, new_gcps: list[GCP]) -> list[GCP]:
    """The map's GCPs with the new ones (a new one replaces an old one of its photo)."""
    old = read_gcp_csv(bundle.gcp_path) if bundle.gcp_path else []
    names = {g.name for g in new_gcps}
    return [g for g in old if g.name not in names] + new_gcps


def _combined_gcp_csv(bundle: mapbundle.MapBundle, new_gcps: list[GCP], work: Path) -> Path | None:
    if not new_gcps:
        return bundle.gcp_path
    rows = _all_gcps(bundle, new_gcps)
    p = work / "gcp.csv"
    p.write_text(
        "image,x,y,z\n" + "".join(f"{g.name},{g.xyz[0]},{g.xyz[1]},{g.xyz[2]}\n" for g in rows)
    )
    return p
