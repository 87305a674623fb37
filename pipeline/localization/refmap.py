"""A plain pycolmap reconstruction laid out like a map bundle.

The mapping step (pipeline/mapping, docs/map_bundle.md) owns real map bundles. This module
exists so that localisation can be developed, tested and benchmarked on photo sets that the
mapping step is not given (the virtual-gallery sample, a small rendered scene in a test
fixture): extract SIFT, match exhaustively, reconstruct incrementally, align the model to
known camera centres (GCPs) with a similarity, then build the localisation index.

Layout written (the same as a bundle): `model/` (COLMAP binary, aligned), `database.db`
(keypoints and descriptors), `index/` (see index.py).
"""

from __future__ import annotations

import csv
import json
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from pipeline.geometry import Pose


@dataclass(frozen=True)
class RefMapReport:
    bundle_dir: Path
    images_given: int
    images_registered: int
    points3D: int
    gcp_used: int
    gcp_rmse_m: float | None


def read_gcp_csv(path: str | Path) -> dict[str, np.ndarray]:
    with open(path, newline="") as f:
        return {
            row["image"]: np.array([float(row["x"]), float(row["y"]), float(row["z"])])
            for row in csv.DictReader(f)
        }


def build_reference_map(
    images_dir: str | Path,
    bundle_dir: str | Path,
    gcp: dict[str, np.ndarray] | None = None,
    image_names: list[str] | None = None,
    camera_model: str = "SIMPLE_RADIAL",
    camera_params: str = "",
    max_image_size: int = 1600,
    max_num_features: int = 8192,
    known_poses: dict[str, Pose] | None = None,
    sequential_overlap: int = 0,
) -> RefMapReport:
    """Build (or reuse, when `model/` already exists) a reference map in `bundle_dir`.

    With `known_poses` (cam_from_world per image name) the points are triangulated from those
    poses instead of reconstructed incrementally: small sets with short baselines, like
    virtual-gallery's, do not initialise an incremental reconstruction reliably.
    `sequential_overlap` > 0 matches each photo with that many following ones (capture
    order) instead of every pair: the tests' fixture map, where time counts."""
    images_dir, bundle_dir = Path(images_dir), Path(bundle_dir)
    model_dir = bundle_dir / "model"
    if (model_dir / "images.bin").exists():
        rec = pycolmap.Reconstruction(model_dir)
        n_given = len(image_names) if image_names else rec.num_images()
        return RefMapReport(bundle_dir, n_given, rec.num_reg_images(), rec.num_points3D(), 0, None)

    work = bundle_dir / ".refmap_work"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    db_path = work / "database.db"
    names = image_names or sorted(
        p.relative_to(images_dir).as_posix()
        for p in images_dir.rglob("*")
        if p.suffix.lower() in (".jpg", ".jpeg", ".png")
    )
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    reader.camera_params = camera_params
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = max_image_size
    extraction.sift.max_num_features = max_num_features
    pycolmap.extract_features(
        db_path,
        images_dir,
        image_names=names,
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader,
        extraction_options=extraction,
        device=pycolmap.Device.cpu,
    )
    if sequential_overlap > 0:
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = sequential_overlap
        pairing.loop_detection = False
        pycolmap.match_sequential(db_path, pairing_options=pairing, device=pycolmap.Device.cpu)
    else:
        pycolmap.match_exhaustive(db_path, device=pycolmap.Device.cpu)
    if known_poses is not None:
        rec = _triangulate_known(db_path, images_dir, work / "tri", known_poses)
        return _finish(rec, bundle_dir, model_dir, db_path, work, len(names), None, 0, metric=True)
    opts = pycolmap.IncrementalPipelineOptions()
    # One model is what a localisation map needs; a fragment would only be noise here.
    opts.multiple_models = False
    opts.random_seed = 0
    if camera_params:
        opts.ba_refine_focal_length = False
        opts.ba_refine_extra_params = False
    recs = pycolmap.incremental_mapping(db_path, images_dir, work / "sparse", opts)
    if not recs:
        raise RuntimeError(f"reconstruction of {images_dir} failed: no model")
    rec = max(recs.values(), key=lambda r: r.num_reg_images())

    rmse = None
    used = 0
    if gcp:
        reg = {rec.image(i).name: rec.image(i) for i in rec.reg_image_ids()}
        common = [n for n in gcp if n in reg]
        if len(common) < 3:
            raise RuntimeError(f"only {len(common)} GCP images registered; need 3")
        src = np.array([reg[n].projection_center() for n in common])
        tgt = np.array([gcp[n] for n in common])
        sim = pycolmap.estimate_sim3d(src, tgt)
        if sim is None:
            raise RuntimeError("GCP alignment failed")
        rec.transform(sim)
        aligned = np.array([rec.find_image_with_name(n).projection_center() for n in common])
        rmse = float(np.sqrt(np.mean(np.sum((aligned - tgt) ** 2, axis=1))))
        used = len(common)

    return _finish(rec, bundle_dir, model_dir, db_path, work, len(names), rmse, used)


def _triangulate_known(
    db_path: Path, images_dir: Path, out: Path, poses: dict[str, Pose]
) -> pycolmap.Reconstruction:
    rec = pycolmap.Reconstruction()
    with pycolmap.Database.open(db_path) as db:
        for cam in db.read_all_cameras():
            rec.add_camera_with_trivial_rig(cam)
        for img in db.read_all_images():
            if img.name not in poses:
                continue
            kps = db.read_keypoints(img.image_id)[:, :2].astype(np.float64)
            new = pycolmap.Image(img.name, kps, img.camera_id, img.image_id)
            p = poses[img.name]
            rig = pycolmap.Rigid3d(np.hstack([p.R, p.t.reshape(3, 1)]))
            rec.add_image_with_trivial_frame(new, rig)
    out.mkdir(parents=True, exist_ok=True)
    return pycolmap.triangulate_points(rec, db_path, images_dir, out)


def _finish(
    rec: pycolmap.Reconstruction,
    bundle_dir: Path,
    model_dir: Path,
    db_path: Path,
    work: Path,
    n_given: int,
    rmse: float | None,
    used: int,
    metric: bool = False,
) -> RefMapReport:
    model_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp_model = bundle_dir / ".model.tmp"
    shutil.rmtree(tmp_model, ignore_errors=True)
    tmp_model.mkdir()
    rec.write_binary(str(tmp_model))
    shutil.move(str(db_path), bundle_dir / "database.db")
    # The manifest and stats a bundle carries (docs/map_bundle.md), so that the reference
    # map can be published to a store and read by `indoornav localize` like a real one.
    stats = {
        "photos_given": n_given,
        "photos_registered": rec.num_reg_images(),
        "points": rec.num_points3D(),
        "fragments": 1,
        "mean_reprojection_error_px": round(float(rec.compute_mean_reprojection_error()), 4),
        "metric": metric or used > 0,
    }
    (bundle_dir / "stats.json").write_text(json.dumps(stats, indent=1))
    tmp_model.rename(model_dir)
    (bundle_dir / "manifest.json").write_text(
        json.dumps({"schema": "indoornav-map/1", "built_by": "pipeline.localization.refmap"})
    )
    shutil.rmtree(work, ignore_errors=True)
    print(
        f"refmap: {rec.num_reg_images()}/{n_given} registered, {rec.num_points3D()} points"
        + (f", GCP rmse {rmse:.3f} m" if rmse is not None else ""),
        file=sys.stderr,
    )
    return RefMapReport(bundle_dir, n_given, rec.num_reg_images(), rec.num_points3D(), used, rmse)
