"""The COLMAP database of a map: cameras, photos, keypoints, descriptors, matches.

Written only from the driver. Photos that agree on size and EXIF camera share one camera
(one phone = one set of intrinsics refined by bundle adjustment); every photo gets a
trivial rig and frame, as COLMAP 4 expects.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass

from pipeline import exif
from pipeline.mapping.features import ExifCamera, ImageFeatures

# COLMAP's guess when a photo says nothing about its lens (ImageReaderOptions default).
DEFAULT_FOCAL_FACTOR = 1.2
# The 35 mm equivalent's definition and the plausible range live in pipeline/exif.py.
FILM_DIAGONAL_MM = exif.FILM_DIAGONAL_MM
PLAUSIBLE_FOCAL_35MM = exif.PLAUSIBLE_FOCAL_35MM


@dataclass(frozen=True)
class CameraSpec:
    """Known intrinsics, overriding EXIF (e.g. a calibrated camera): COLMAP model name and
    its parameters in original pixels."""

    model: str
    params: tuple[float, ...]


def focal_prior(cam: ExifCamera) -> tuple[float, bool]:
    """Focal length in pixels and whether it is a real prior (EXIF) or a guess: the one
    EXIF reading of pipeline/exif.py, on the photo as the mapper sees it (upright). An EXIF
    value outside PLAUSIBLE_FOCAL_35MM is ignored: as a prior it would hold the camera's
    focal length near an impossible value."""
    info = exif.ExifInfo(
        focal_length_mm=cam.focal_length_mm,
        focal_length_35mm=cam.focal_length_35mm,
        focal_plane_px_per_mm=cam.focal_plane_px_per_mm,
    )
    f = exif.focal_px(info, cam.width, cam.height)
    if f is not None:
        return f.px, True
    return DEFAULT_FOCAL_FACTOR * max(cam.width, cam.height), False


def make_camera(cam: ExifCamera, spec: CameraSpec | None = None):
    import pycolmap

    if spec is not None:
        c = pycolmap.Camera.create_from_model_name(0, spec.model, 1.0, cam.width, cam.height)
        c.params = list(spec.params)
        c.has_prior_focal_length = True
        return c
    f, prior = focal_prior(cam)
    c = pycolmap.Camera.create_from_model_id(
        0, pycolmap.CameraModelId.SIMPLE_RADIAL, f, cam.width, cam.height
    )
    c.has_prior_focal_length = prior
    return c


def add_images(
    database,
    features: Sequence[ImageFeatures],
    spec: CameraSpec | None = None,
    existing: dict[tuple, int] | None = None,
) -> tuple[list[int], dict[tuple, int]]:
    """Add photos with their features; returns their image ids (in order) and the camera id
    of each EXIF group. `existing` maps groups to camera ids already in the database, so a
    grown map keeps one camera per phone."""
    import pycolmap

    groups = dict(existing or {})
    ids: list[int] = []
    with pycolmap.DatabaseTransaction(database):
        for f in features:
            key = f.camera.group_key
            if key not in groups:
                cam = make_camera(f.camera, spec)
                cid = database.write_camera(cam)
                cam.camera_id = cid
                rig = pycolmap.Rig()
                rig.add_ref_sensor(cam.sensor_id)
                database.write_rig(rig)
                groups[key] = cid
            cid = groups[key]
            cam = database.read_camera(cid)
            rig = database.read_rig_with_sensor(cam.sensor_id)
            iid = database.write_image(pycolmap.Image(name=f.name, camera_id=cid))
            frame = pycolmap.Frame()
            frame.rig_id = rig.rig_id
            data = pycolmap.data_t()
            data.sensor_id = cam.sensor_id
            data.id = iid
            frame.add_data_id(data)
            database.write_frame(frame)
            database.write_keypoints(iid, f.keypoints)
            database.write_descriptors(
                iid, pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT, f.descriptors)
            )
            ids.append(iid)
    return ids, groups


def open_database(path: str | os.PathLike):
    import pycolmap

    return pycolmap.Database.open(os.fspath(path))


def cameras_by_image(database, image_ids: Sequence[int]) -> list:
    cams = {c.camera_id: c for c in database.read_all_cameras()}
    images = {im.image_id: im for im in database.read_all_images()}
    return [cams[images[i].camera_id] for i in image_ids]
