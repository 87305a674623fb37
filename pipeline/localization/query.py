"""The query photo: decode, focal-length prior from EXIF, resize, SIFT.

Keypoints are returned in the original photo's pixel frame (COLMAP convention: the centre
of the top-left pixel is (0.5, 0.5), so scaling by the resize factor is exact), and the
descriptors in COLMAP's uint8 quantisation, so they compare directly with the map's.
"""

from __future__ import annotations

import io
import threading
from dataclasses import dataclass

import numpy as np
import pycolmap
from PIL import Image, UnidentifiedImageError

from pipeline import exif

# Long side the query is resized to before SIFT. 1280 px keeps enough fine texture for
# centimetre poses and runs SIFT (first octave 0) in ~0.15 s on one core.
DEFAULT_MAX_SIDE = 1280
DEFAULT_MAX_FEATURES = 4096
# A plausible phone camera: horizontal field of view of 25..110 degrees, i.e. a focal
# length of 0.35..2.25 times the long side. Outside that, a focal estimate is a failure
# of the estimator (the study's "wrong focal length" photos), not a real lens.
MIN_FOCAL_RATIO = 0.35
MAX_FOCAL_RATIO = 2.25
MAX_PIXELS = 60_000_000


class BadImage(ValueError):
    """The bytes are not a photo we can read."""


@dataclass(frozen=True)
class FocalPrior:
    focal_px: float | None  # in pixels of the original photo; None when EXIF has none
    source: str  # "exif_35mm" | "exif_focal_plane" | "none" (pipeline.exif.focal_px)
    make: str | None = None
    model: str | None = None
    focal_mm: float | None = None


@dataclass
class QueryFeatures:
    width: int  # original photo size
    height: int
    keypoints: np.ndarray  # (n, 2) float64, original pixel frame
    descriptors: np.ndarray  # (n, 128) uint8
    prior: FocalPrior
    scale: float  # original / resized
    timings_ms: dict


def focal_plausible(focal_px: float, width: int, height: int) -> bool:
    r = focal_px / max(width, height)
    return MIN_FOCAL_RATIO <= r <= MAX_FOCAL_RATIO


def focal_prior_from_exif(img: Image.Image, width: int, height: int) -> FocalPrior:
    """Focal length in pixels of the `width` x `height` upright photo from its EXIF, read
    as mapping reads it (pipeline.exif.focal_px: FocalLengthIn35mmFilm over the 43.27 mm
    diagonal, as EXIF/CIPA define it and COLMAP reads it), and only if it is a plausible
    phone camera (`focal_plausible`)."""
    info = exif.read_exif(img)
    make, model = info.make or None, info.model or None
    f = exif.focal_px(info, width, height)
    if f is not None and focal_plausible(f.px, width, height):
        return FocalPrior(f.px, f.source, make, model, info.focal_length_mm)
    return FocalPrior(None, "none", make, model, info.focal_length_mm)


def decode(image_bytes: bytes) -> tuple[np.ndarray, FocalPrior]:
    """Bytes -> (grey uint8 image upright, EXIF focal prior). Raises BadImage."""
    if not image_bytes:
        raise BadImage("empty image")
    if exif.is_heif(image_bytes) and not exif.register_heif():
        raise BadImage(exif.HEIF_UNAVAILABLE)
    try:
        img = Image.open(io.BytesIO(image_bytes))
        if img.width * img.height > MAX_PIXELS:
            raise BadImage(f"image too large: {img.width}x{img.height}")
        prior_src = img
        # Phones store portrait shots as landscape pixels plus an orientation tag.
        img = exif.upright(img)
        grey = np.asarray(img.convert("L"))
    except BadImage:
        raise
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as exc:
        raise BadImage(f"not a readable JPEG, PNG or HEIC: {exc}") from exc
    h, w = grey.shape
    if min(w, h) < 64:
        raise BadImage(f"image too small: {w}x{h}")
    return grey, focal_prior_from_exif(prior_src, w, h)


class FeatureExtractor:
    """SIFT with COLMAP's extractor (the map's descriptors come from the same code).

    pycolmap's extractor is not documented as thread-safe: one per thread."""

    def __init__(
        self,
        max_side: int = DEFAULT_MAX_SIDE,
        max_features: int = DEFAULT_MAX_FEATURES,
        first_octave: int = 0,
        peak_threshold: float | None = None,
    ):
        self.max_side = max_side
        self.max_features = max_features
        self.first_octave = first_octave
        self.peak_threshold = peak_threshold
        self._local = threading.local()

    def _extractor(self):
        ext = getattr(self._local, "ext", None)
        if ext is None:
            opts = pycolmap.FeatureExtractionOptions()
            opts.num_threads = 1
            opts.max_image_size = self.max_side
            opts.sift.max_num_features = self.max_features
            # No upsampled first octave: it quadruples the cost for features finer than
            # the map's own, which were extracted from photos at least as large.
            opts.sift.first_octave = self.first_octave
            if self.peak_threshold is not None:
                opts.sift.peak_threshold = self.peak_threshold
            ext = pycolmap.FeatureExtractor.create(opts, pycolmap.Device.cpu)
            self._local.ext = ext
        return ext

    def __call__(self, image_bytes: bytes) -> QueryFeatures:
        import time

        import cv2

        t0 = time.perf_counter()
        grey, prior = decode(image_bytes)
        h, w = grey.shape
        t1 = time.perf_counter()
        scale = max(w, h) / self.max_side
        if scale > 1.0:
            small = cv2.resize(
                grey,
                (round(w / scale), round(h / scale)),
                interpolation=cv2.INTER_AREA,
            )
            scale_x, scale_y = w / small.shape[1], h / small.shape[0]
        else:
            small, scale_x, scale_y = grey, 1.0, 1.0
        t2 = time.perf_counter()
        kps, descs = self._extractor().extract_from_uint8_array(np.ascontiguousarray(small))
        kp = pycolmap.keypoints_to_matrix(kps)[:, :2].astype(np.float64)
        desc = np.asarray(descs.data, dtype=np.uint8)
        kp[:, 0] *= scale_x
        kp[:, 1] *= scale_y
        t3 = time.perf_counter()
        return QueryFeatures(
            width=w,
            height=h,
            keypoints=kp,
            descriptors=desc,
            prior=prior,
            scale=max(scale_x, scale_y),
            timings_ms={
                "decode": (t1 - t0) * 1e3,
                "resize": (t2 - t1) * 1e3,
                "sift": (t3 - t2) * 1e3,
            },
        )
