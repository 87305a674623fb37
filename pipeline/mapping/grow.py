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
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from pipeline import mapbundle, parallel
from pipeline.mapping import database as dbm
from pipeline.mapping.assemble import (
    BuildSummary,
    BundleContents,
    ProgressFn,
    Timer,
    write_bundle,
)
from pipeline.mapping.build import (
    BuildError,
    BuildOptions,
    ImageSet,
    continue_model,
    match_and_store,
    merge_fragments,
    resolve_photos,
    stage_images,
    workspace,
)
from pipeline.mapping.features import ExifCamera, ImageFeatures, PhotoFailure, extract_features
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

    def to_json(self) -> dict:
        return {
            "grown_from": self.grown_from,
            "photos_new": self.photos_new,
            "pairs_new_map": self.pairs_new_map,
            "pairs_new_new": self.pairs_new_new,
            "new_photos_linked": self.new_photos_linked,
            "merge": self.merge.to_json() if self.merge else None,
        }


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
    photos: str | os.PathLike | Sequence[str | os.PathLike],
    out_dir: str | os.PathLike,
    gcp: str | os.PathLike | None = None,
    options: GrowOptions | None = None,
    progress: ProgressFn | None = None,
) -> BuildSummary:
    """Write a new bundle in `out_dir`: the map of `bundle_dir` plus the new photos.
    `bundle_dir` is only read."""
    options = options or GrowOptions()
    bo = options.build
    bundle = mapbundle.load(bundle_dir)
    items = resolve_photos(photos)
    old_names = [p["name"] for p in bundle.photos]
    clash = sorted(set(old_names) & {n for n, _ in items})
    if clash:
        raise GrowError(
            f"{len(clash)} photo names are already in the map ({', '.join(clash[:3])}...): "
            "rename the new photos"
        )
    new_gcps: list[GCP] = read_gcp_csv(gcp) if gcp else []
    timer = Timer(progress)
    warnings: list[str] = []
    with workspace(out_dir, "indoornav-grow-") as ws:
        work = ws.work
        shutil.copyfile(bundle.database_path, ws.db_path)
        db = ws.open_database()
        old_rec = bundle.reconstruction()
        old_centres = camera_centres(old_rec)
        with parallel.session():
            with timer.stage("features"):
                ext = extract_features(
                    items, bo.features, progress=timer.counter("features", len(items))
                )
            new = ext.features
            if not new:
                raise GrowError("none of the new photos could be read")
            groups = _groups_from_cameras(bundle.cameras)
            new_ids, groups = dbm.add_images(db, new, bo.camera, existing=groups)

            # map photos, in capture order, that are registered: the matching partners
            id_by_name = {im.name: im.image_id for im in db.read_all_images()}
            reg_old = [n for n in old_names if n in old_centres]
            with timer.stage("retrieval"):
                ridx = bundle.retrieval()
                new_vecs = np.stack([ridx.describe(f.descriptors) for f in new])
                sim_new_old = new_vecs @ ridx.vectors.T  # rows: new, cols: ridx.names
                sim_new_new = new_vecs @ new_vecs.T
            col = {n: k for k, n in enumerate(ridx.names)}

            # local index space: [old candidates..., new...]
            old_pick: dict[str, None] = {}
            cross: set[tuple[str, int]] = set()  # (old name, new index)
            for a in range(len(new)):
                top = np.argsort(-sim_new_old[a])[: options.k_map]
                for c in top:
                    cross.add((ridx.names[c], a))
            if reg_old:
                spread = [
                    reg_old[int(k)]
                    for k in np.linspace(0, len(reg_old) - 1, min(options.spread, len(reg_old)))
                ]
                for a in range(0, len(new), max(1, options.rep_every)):
                    for n in spread:
                        cross.add((n, a))
            cross = {(n, a) for n, a in cross if n in id_by_name and n in col}
            for n, _ in sorted(cross):
                old_pick[n] = None
            old_list = list(old_pick)
            old_feats = _old_features(db, [(n, id_by_name[n]) for n in old_list])
            feats = old_feats + new
            ids = [id_by_name[n] for n in old_list] + new_ids
            cams = dbm.cameras_by_image(db, ids)
            M = len(old_list)
            opos = {n: k for k, n in enumerate(old_list)}
            pairs = {(opos[n], M + a) for n, a in cross}
            nn = windowed_pairs(len(new), bo.pairs.window) | retrieval_pairs(
                sim_new_new, bo.pairs.retrieval_k, exclude_within=bo.pairs.window
            )
            pairs |= {(M + i, M + j) for i, j in nn}
            pairs = sorted(pairs)

            def capture_gap(i: int, j: int) -> int | None:
                # new photos know their walk order; a map photo's distance to them does not
                return abs(i - j) if i >= M and j >= M else None

            all_names = old_list + [f.name for f in new]
            images = ImageSet(all_names, feats, ids, cams, capture_gap=capture_gap)
            with timer.stage("matching"):
                step = timer.counter("matching", len(pairs))
                results, verified = match_and_store(db, pairs, images, bo.match, step)
            linked = {
                r.j - M
                for r in results
                if r.i < M <= r.j and r.num_inliers >= options.min_connect_inliers
            }
            if not linked:
                raise GrowError(
                    f"the new photo set does not connect to the map: none of its {len(new)} "
                    f"photos shares {options.min_connect_inliers}+ verified matches with the "
                    "map's photos; the map is unchanged"
                )

            with timer.stage("mapping"):
                stage_images(new, ws.image_dir)
                models = continue_model(old_rec, ws, work, bo.mapper)
            new_names = {f.name for f in new}
            if not models or not (registered_names(models[0]) & new_names):
                raise GrowError(
                    f"none of the {len(new)} new photos could be registered in the map "
                    "(they match it only weakly); the map is unchanged"
                )
            if bo.merge_rounds > 0 and not new_names <= registered_names(models[0]):
                # the new photos that did not register get a boundary re-match, like a build
                sim = np.full((len(all_names), len(all_names)), -np.inf, np.float32)
                for n, k in opos.items():
                    if n in col:
                        sim[M:, k] = sim_new_old[:, col[n]]
                        sim[k, M:] = sim_new_old[:, col[n]]
                sim[M:, M:] = sim_new_new
                models, merge_report = merge_fragments(
                    models, ws, replace(images, similarity=sim), set(pairs), bo, timer
                )
                verified += merge_report.verified_added
            else:
                merge_report = None
            rec = models[0]

            with timer.stage("georeferencing"):
                geo = _back_to_map_frame(rec, old_centres, bundle, new_gcps, bo, warnings)

            # retrieval index of the grown map: old vectors kept, new ones added
            full = RetrievalIndex(ridx.words, list(ridx.names), ridx.vectors)
            full.add([f.name for f in new], [f.descriptors for f in new])
            old_failed = {p["name"] for p in bundle.photos if p["state"] == "failed"}
            old_failures = [
                PhotoFailure(f["name"], f["reason"])
                for f in bundle.failures
                if not f["reason"].startswith("unregistered")
            ]
            report = GrowReport(
                grown_from=bundle.manifest.get("version") or os.fspath(bundle.root),
                photos_new=len(items),
                pairs_new_map=sum(1 for i, j in pairs if i < M <= j),
                pairs_new_new=sum(1 for i, j in pairs if i >= M),
                new_photos_linked=len(linked),
                merge=merge_report,
            )
            contents = BundleContents(
                kind="grow",
                models=models,
                georef=geo,
                camera_groups=groups,
                photos=[p["name"] for p in bundle.photos] + [n for n, _ in items],
                failed=old_failed | {f.name for f in ext.failures},
                failures=old_failures + ext.failures,
                retrieval=full,
                pairs_matched=len(pairs),
                pairs_verified=verified,
                report=report,
                gcp=_combined_gcp_csv(bundle, new_gcps, work),
                options=bo,
                warnings=warnings,
                timer=timer,
            )
            summary = write_bundle(contents, ws)
            summary.registered_new = len(registered_names(rec) & new_names)
            return summary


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
    if new_gcps:
        old = read_gcp_csv(bundle.gcp_path) if bundle.gcp_path else []
        names = {g.name for g in new_gcps}
        return georeference(rec, [g for g in old if g.name not in names] + new_gcps, options.georef)
    return GeorefResult(
        metric=bundle.metric,
        method=f"kept ({old_geo.get('method', 'unknown')})",
        transform=T,
        gcp_used=list(old_geo.get("gcp_used", [])),
        gcp_rejected=list(old_geo.get("gcp_rejected", [])),
        warnings=[],
    )


def _combined_gcp_csv(bundle: mapbundle.MapBundle, new_gcps: list[GCP], work: Path) -> Path | None:
    if not new_gcps:
        return bundle.gcp_path
    old = read_gcp_csv(bundle.gcp_path) if bundle.gcp_path else []
    names = {g.name for g in new_gcps}
    rows = [g for g in old if g.name not in names] + new_gcps
    p = work / "gcp.csv"
    p.write_text(
        "image,x,y,z\n" + "".join(f"{g.name},{g.xyz[0]},{g.xyz[1]},{g.xyz[2]}\n" for g in rows)
    )
    return p
