"""SIFT features through pycolmap, extracted as Ray tasks over chunks of photos.

A photo is a path or any picklable object with a `name` and `read_bytes() -> bytes`
(`Photo`; `pathlib.Path` is one): a task reads the bytes where it runs, so photos in an
object store (contracts.photos.StorePhoto) need no filesystem shared between the nodes.
It is decoded once, turned upright (EXIF Orientation), converted to grey, shrunk so its
long side is at most `max_long_side`, and described by at most `max_num_features` SIFT
features. Keypoints are scaled back to the original pixel grid, so the database, the model
and every consumer (localisation, instruction photos) see coordinates of the photo as
uploaded, upright. A photo that cannot be decoded is
returned as a `PhotoFailure` with the reason: it is reported and skipped, never fatal.
"""

from __future__ import annotations

import io
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from pipeline import exif, parallel


class Photo(Protocol):
    """A photo wherever it is: `pathlib.Path`, or e.g. contracts.photos.StorePhoto. It
    must pickle (it is sent to Ray tasks); `str(photo)` names where it is read from."""

    @property
    def name(self) -> str: ...

    def read_bytes(self) -> bytes: ...


def photo_label(photo: Photo) -> str:
    """Where a photo is read from, for ImageFeatures.path and messages: a path, or the
    object's own `str` (a StorePhoto's key)."""
    return os.fspath(photo) if isinstance(photo, os.PathLike) else str(photo)


@dataclass(frozen=True)
class FeatureOptions:
    # Matching time grows with the square of the feature count. 2048 at <= 1024 px keeps a
    # pair at ~25 ms on one idle core (measured on the TUM photos). The sweep on full-1's
    # first 75 photos (bench_mapping.py --parts features): 1024 features registered 73/75,
    # 2048 all 75 in 54 s, 4096 all 75 in 67 s with nothing gained.
    max_long_side: int = 1024
    max_num_features: int = 2048
    # SIFT's default peak threshold drops weak features in low-texture rooms; a lower one
    # keeps enough features on plain walls.
    peak_threshold: float = 0.004


@dataclass(frozen=True)
class ExifCamera:
    """What the photo says about its camera; photos agreeing on all of it share a camera."""

    width: int
    height: int
    make: str = ""
    model: str = ""
    focal_length_mm: float | None = None
    focal_length_35mm: float | None = None
    focal_plane_px_per_mm: float | None = None  # FocalPlaneXResolution (pipeline.exif)

    @property
    def group_key(self) -> tuple:
        return (self.width, self.height, self.make, self.model, self.focal_length_35mm)


@dataclass
class ImageFeatures:
    name: str
    path: str  # where the photo was read from (photo_label): a path or a store key
    camera: ExifCamera
    keypoints: np.ndarray  # (N, 4) float32: x, y, scale, orientation in original pixels
    descriptors: np.ndarray  # (N, 128) uint8, RootSIFT scaled like COLMAP's
    extract_size: tuple[int, int] = (0, 0)  # (w, h) the photo was described at


@dataclass(frozen=True)
class PhotoFailure:
    name: str
    reason: str  # "corrupt: ...", "unreadable: ...", "too few features: ...", "unregistered"

    def to_json(self) -> dict:
        return {"name": self.name, "reason": self.reason}


@dataclass
class ExtractionResult:
    features: list[ImageFeatures] = field(default_factory=list)
    failures: list[PhotoFailure] = field(default_factory=list)


MIN_FEATURES = 50  # fewer than this cannot register; reported instead of silently kept


def load_gray(data: bytes, max_long_side: int) -> tuple[np.ndarray, ExifCamera]:
    """Decode a photo's bytes upright (its EXIF Orientation applied, pipeline.exif, as
    localisation decodes a query); raises OSError/ValueError with the decoder's reason if
    it cannot. The camera's size is the upright photo's: a portrait shot stored sideways is
    a portrait camera, not a landscape one lying on its side."""
    from PIL import Image

    if exif.is_heif(data):
        exif.register_heif()
    with Image.open(io.BytesIO(data)) as img:
        img.load()  # decode now: a truncated file fails here, not later in a C++ reader
        info = exif.read_exif(img)  # malformed EXIF must not make a good photo fail
        up = exif.upright(img)
        w, h = up.size
        gray = up.convert("L")
    long_side = max(w, h)
    if long_side > max_long_side:
        s = max_long_side / long_side
        gray = gray.resize(
            (max(1, round(w * s)), max(1, round(h * s))), Image.Resampling.BOX
        )  # BOX = area averaging: no aliasing, like cv2.INTER_AREA
    arr = np.ascontiguousarray(np.asarray(gray, dtype=np.uint8))
    cam = ExifCamera(
        w, h, info.make, info.model, info.focal_length_mm, info.focal_length_35mm,
        info.focal_plane_px_per_mm,
    )  # fmt: skip
    return arr, cam


def _extractor(options: FeatureOptions):
    import pycolmap

    o = pycolmap.FeatureExtractionOptions()
    o.num_threads = 1  # one Ray task per core; parallelism comes from the tasks
    o.max_image_size = -1  # we resize ourselves, keeping EXIF and the original size
    o.sift.max_num_features = options.max_num_features
    o.sift.peak_threshold = options.peak_threshold
    return pycolmap.FeatureExtractor.create(o, pycolmap.Device.cpu)


def _read(name: str, photo: Photo) -> bytes | PhotoFailure:
    """The photo's bytes, or why this one photo cannot be read (no such file, no such key:
    a KeyError, as the store's NotFound is). Any other error, such as an unreachable
    store, fails the task: Ray runs it again, then the job retries; a photo is never
    dropped from a build because the store blinked."""
    try:
        return photo.read_bytes()
    except OSError as exc:
        return PhotoFailure(name, f"unreadable: {exc.strerror or exc}")
    except KeyError as exc:
        return PhotoFailure(name, f"unreadable: {type(exc).__name__}: {exc}")


def extract_chunk(
    items: list[tuple[str, Photo]], options: FeatureOptions
) -> list[ImageFeatures | PhotoFailure]:
    """Ray task body: features of (name, photo) photos, each read where the task runs."""
    import pycolmap

    extractor = _extractor(options)
    out: list[ImageFeatures | PhotoFailure] = []
    for name, photo in items:
        data = _read(name, photo)
        if isinstance(data, PhotoFailure):
            out.append(data)
            continue
        try:
            gray, cam = load_gray(data, options.max_long_side)
        except Exception as exc:  # PIL raises many types for a damaged file
            out.append(PhotoFailure(name, f"corrupt: {type(exc).__name__}: {exc}"))
            continue
        kps, descs = extractor.extract_from_uint8_array(gray)
        kp = np.asarray(pycolmap.keypoints_to_matrix(kps), dtype=np.float32).copy()
        desc = np.ascontiguousarray(np.asarray(descs.data, dtype=np.uint8))
        if len(kp) > options.max_num_features:
            # SIFT gives a keypoint up to two orientations, so the count can pass the
            # budget; keep the largest scales, which repeat best between views.
            keep = np.sort(np.argsort(-kp[:, 2])[: options.max_num_features])
            kp, desc = kp[keep], desc[keep]
        if len(kp) < MIN_FEATURES:
            out.append(PhotoFailure(name, f"too few features: {len(kp)} < {MIN_FEATURES}"))
            continue
        h_s, w_s = gray.shape
        sx, sy = cam.width / w_s, cam.height / h_s
        # COLMAP keypoints live on a corner-origin grid (pixel centre at +0.5), so a pure
        # scale maps the shrunk photo's coordinates onto the original's.
        kp[:, 0] *= sx
        kp[:, 1] *= sy
        if kp.shape[1] >= 3:
            kp[:, 2] *= 0.5 * (sx + sy)
        out.append(ImageFeatures(name, photo_label(photo), cam, kp, desc, (w_s, h_s)))
    return out


def extract_features(
    photos: Sequence[tuple[str, Photo]],
    options: FeatureOptions,
    progress: Callable[[int], None] | None = None,
) -> ExtractionResult:
    """Features of every (name, photo), in the given order, as Ray tasks. A photo given
    as a `str` is a path."""
    items = [(n, Path(p) if isinstance(p, str) else p) for n, p in photos]
    n_chunks = parallel.num_chunks_for(len(items), min_chunk=4)
    chunks = parallel.chunked(items, n_chunks)
    results = parallel.map_chunks(
        extract_chunk, chunks, shared={"options": options}, progress=progress
    )
    res = ExtractionResult()
    for r in results:
        (res.failures if isinstance(r, PhotoFailure) else res.features).append(r)
    return res


def list_photos(photo_dir: str | os.PathLike) -> list[tuple[str, Path]]:
    """(name, path) of the photos in a directory, capture order = file-name order.
    Hidden files and non-files are skipped; every other file is tried (a photo with an
    odd extension is still a photo, and a non-photo is reported as corrupt)."""
    d = os.fspath(photo_dir)
    names = sorted(
        n for n in os.listdir(d) if not n.startswith(".") and os.path.isfile(os.path.join(d, n))
    )
    return [(n, Path(d, n)) for n in names]
