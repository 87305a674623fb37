"""Evidence that the rendered scene is real enough: plain pycolmap reconstructs it, and the
reconstruction agrees with the ground truth. The same calls on a real photo set for
comparison."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from pipeline.mapping.georef import umeyama

DATASETS = Path(__file__).resolve().parents[2] / "shared" / "datasets"

pytestmark = pytest.mark.slow


def _plain_reconstruction(images: Path, work: Path, camera_model: str, camera_params: str = ""):
    db = work / "database.db"
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    reader.camera_params = camera_params
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.sift.max_num_features = 3000
    pycolmap.extract_features(
        db,
        images,
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader,
        extraction_options=extraction,
    )
    pycolmap.match_exhaustive(db)
    models = pycolmap.incremental_mapping(db, images, work / "sparse")
    assert models, "pycolmap built no model"
    return max(models.values(), key=lambda r: r.num_reg_images())


def test_small_scene_reconstructs_into_one_model(small_scene, tmp_path):
    truth = {
        im["name"]: np.array(im["position"])
        for im in json.loads((small_scene / "ground_truth" / "images.json").read_text())
    }
    meta = json.loads((small_scene / "ground_truth" / "scene.json").read_text())
    rec = _plain_reconstruction(small_scene / "images", tmp_path, "SIMPLE_RADIAL")
    ratio = rec.num_reg_images() / len(truth)
    print(
        f"small scene: {rec.num_reg_images()}/{len(truth)} registered ({ratio:.1%}), {rec.num_points3D()} points"
    )
    assert ratio >= 0.90
    # The reconstruction matches the ground truth up to a similarity: the poses and the
    # intrinsics written beside the photos are the ones the photos were rendered with.
    names = [im.name for im in rec.images.values()]
    est = np.array([rec.images[i].projection_center() for i in rec.images])
    gt = np.array([truth[n] for n in names])
    T = umeyama(est, gt)
    err = np.linalg.norm(T.apply(est) - gt, axis=1)
    print(
        f"camera centre error after alignment: median {np.median(err) * 100:.2f} cm, max {err.max() * 100:.2f} cm"
    )
    assert np.median(err) < 0.03 and np.percentile(err, 95) < 0.10
    cam = next(iter(rec.cameras.values()))
    assert cam.params[0] == pytest.approx(meta["camera"]["params"][0], rel=0.02)


@pytest.mark.skipif(
    not (DATASETS / "tum-fr3-office" / "rgb").is_dir(),
    reason="../shared/datasets/tum-fr3-office is absent",
)
def test_tum_office_reconstructs_into_one_model(tmp_path):
    images = DATASETS / "tum-fr3-office" / "rgb"
    n = len(list(images.glob("*.png")))
    # The dataset's calibrated intrinsics (its README), as a phone's EXIF would give a prior.
    rec = _plain_reconstruction(images, tmp_path, "PINHOLE", "535.4,539.2,320.1,247.6")
    print(f"tum-fr3-office: {rec.num_reg_images()}/{n} registered, {rec.num_points3D()} points")
    assert rec.num_reg_images() / n >= 0.90
