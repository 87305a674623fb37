"""What a photo's EXIF says about its camera, read one way everywhere: mapping
(pipeline/mapping), localisation (pipeline/localization/query.py), uploads
(services/api/app.py) and the scene generator, which writes the tags this reads.

Orientation. Phones store a portrait shot as landscape pixels plus an Orientation tag
(0x0112). Every consumer decodes the photo upright (`upright`): the mapper's intrinsics,
poses and keypoints, the localiser's query and the instruction photos drawn from the map
all live in that upright frame. (A HEIF decoder applies the container's rotation itself and
reports Orientation 1, so `upright` is then a no-op.)

Focal length in pixels (`focal_px`), in this order, as COLMAP does
(src/colmap/sensor/bitmap.cc, Bitmap::ExifFocalLength):

1. FocalLengthIn35mmFilm (0xA405). The EXIF/CIPA definition (CIPA DC-008, and the CIPA
   guideline it refers to) scales the lens' focal length by the ratio of the diagonals of a
   36 x 24 mm frame (43.27 mm) and of the sensor's image area, so in pixels
   f_px = f35 / 43.27 mm x the photo's diagonal in pixels. On 3:2 sensors this equals
   "36 mm across the long side"; on the 4:3 sensors of phones that reading is 4% short
   (a 4032x3024 photo at 26 mm: 3028 px by the diagonal, 2912 px by the long side; the
   phone's lens, 4.2 mm on a 5.6 mm wide sensor, is 3025 px). It does not change when a
   photo is scaled or turned upright, which is why uploads and the web client keep it.
2. FocalLength (0x920A) times FocalPlaneXResolution (0xA20E) in pixels per
   FocalPlaneResolutionUnit (0xA210: inch, cm, and COLMAP's mm and um). Relative to the
   pixels the camera wrote: a photo scaled later must scale it too (`adjust_after_resize`).
   COLMAP's last resort, a sensor width looked up by make and model, is not used here.

A value outside PLAUSIBLE_FOCAL_35MM (as a 35 mm equivalent) is EXIF garbage (0, 1 mm,
65535 mm), not a prior.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass

from PIL import Image, ImageOps, TiffImagePlugin

ORIENTATION = 0x0112
MAKE = 0x010F
MODEL = 0x0110
EXIF_IFD = 0x8769
FOCAL_LENGTH = 0x920A
FOCAL_35MM = 0xA405
FOCAL_PLANE_X_RES = 0xA20E
FOCAL_PLANE_Y_RES = 0xA20F
FOCAL_PLANE_UNIT = 0xA210
PIXEL_X_DIMENSION = 0xA002
PIXEL_Y_DIMENSION = 0xA003

# Diagonal of a 35 mm film frame (36 x 24 mm): the "35 mm equivalent" is defined by it.
FILM_DIAGONAL_MM = math.hypot(36.0, 24.0)
# 35 mm equivalent focal lengths a phone or compact camera can have (mm): from an
# ultra-wide lens to a long zoom.
PLAUSIBLE_FOCAL_35MM = (8.0, 400.0)
# Millimetres per FocalPlaneResolutionUnit (2 inch, 3 cm; 4 mm and 5 um as COLMAP reads).
_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}
# An image area narrower or wider than this (mm) says the focal plane tags are garbage.
_SENSOR_WIDTH_MM = (1.0, 60.0)


@dataclass(frozen=True)
class ExifInfo:
    """The camera tags of one photo; missing or unreadable tags are None / "" / 1."""

    orientation: int = 1
    make: str = ""
    model: str = ""
    focal_length_mm: float | None = None
    focal_length_35mm: float | None = None
    # Pixels per mm on the focal plane (FocalPlaneXResolution in its unit), in the pixel
    # grid the camera wrote.
    focal_plane_px_per_mm: float | None = None


@dataclass(frozen=True)
class Focal:
    px: float  # in pixels of the photo as decoded (upright)
    source: str  # "exif_35mm" | "exif_focal_plane"


def _number(v) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError, ZeroDivisionError, OverflowError):
        return None
    return f if math.isfinite(f) and f > 0 else None


def _text(v) -> str:
    if isinstance(v, bytes):
        v = v.decode("utf-8", "replace")
    return str(v or "").strip("\x00 ")


def read_exif(img: Image.Image) -> ExifInfo:
    """The camera tags of an opened image. Never raises: a damaged EXIF block is no reason
    to refuse a photo whose pixels are fine."""
    try:
        exif = img.getexif()
        sub = exif.get_ifd(EXIF_IFD) if exif else {}
        orientation = exif.get(ORIENTATION, 1) if exif else 1
        orientation = int(orientation) if orientation in range(1, 9) else 1
        make, model = _text(exif.get(MAKE)), _text(exif.get(MODEL))
        ppmm = None
        res = _number(sub.get(FOCAL_PLANE_X_RES))
        unit = sub.get(FOCAL_PLANE_UNIT)
        if res is not None and unit in _UNIT_MM:
            ppmm = res / _UNIT_MM[unit]
        return ExifInfo(
            orientation,
            make,
            model,
            _number(sub.get(FOCAL_LENGTH)),
            _number(sub.get(FOCAL_35MM)),
            ppmm,
        )
    except Exception:  # Pillow raises many types on a damaged EXIF block
        return ExifInfo()


def focal_px_from_35mm(f35: float, width: int, height: int) -> float:
    """The EXIF/CIPA reading: 35 mm equivalent over the 43.27 mm diagonal, in pixels."""
    return f35 * math.hypot(width, height) / FILM_DIAGONAL_MM


def focal_35mm_from_px(focal_px: float, width: int, height: int) -> float:
    """The inverse: the 35 mm equivalent a camera of `focal_px` pixels writes."""
    return focal_px * FILM_DIAGONAL_MM / math.hypot(width, height)


def plausible_35mm(f35: float | None) -> bool:
    return f35 is not None and PLAUSIBLE_FOCAL_35MM[0] <= f35 <= PLAUSIBLE_FOCAL_35MM[1]


def focal_px(info: ExifInfo, width: int, height: int) -> Focal | None:
    """Focal length in pixels of a `width` x `height` (upright) photo from its EXIF, or
    None when the EXIF has no plausible one (see the module's docstring)."""
    if plausible_35mm(info.focal_length_35mm):
        return Focal(focal_px_from_35mm(info.focal_length_35mm, width, height), "exif_35mm")
    ppmm, f_mm = info.focal_plane_px_per_mm, info.focal_length_mm
    if ppmm and f_mm:
        # The camera's pixel rows run along the long side whatever the orientation.
        sensor_mm = max(width, height) / ppmm
        f = f_mm * ppmm
        if _SENSOR_WIDTH_MM[0] <= sensor_mm <= _SENSOR_WIDTH_MM[1] and plausible_35mm(
            focal_35mm_from_px(f, width, height)
        ):
            return Focal(f, "exif_focal_plane")
    return None


def upright(img: Image.Image) -> Image.Image:
    """The image turned as its Orientation tag says (the tag removed from the copy's EXIF),
    or the image itself when there is nothing to turn or the EXIF cannot be read."""
    try:
        return ImageOps.exif_transpose(img)
    except Exception:  # a damaged EXIF block: the pixels as stored
        return img


def upright_size(width: int, height: int, orientation: int) -> tuple[int, int]:
    """Size after `upright`: orientations 5-8 swap width and height."""
    return (height, width) if orientation in (5, 6, 7, 8) else (width, height)


# --- HEIF/HEIC ---------------------------------------------------------------------------

HEIF_BRANDS = {b"heic", b"heix", b"heim", b"heis", b"hevc", b"hevx", b"hevm", b"hevs",
               b"mif1", b"msf1"}  # fmt: skip
HEIF_UNAVAILABLE = (
    "HEIC/HEIF photos cannot be decoded here (pillow-heif is not installed): send JPEG or "
    "PNG (on an iPhone: Settings > Camera > Formats > Most Compatible)"
)
_heif: bool | None = None


def is_heif(data: bytes) -> bool:
    """An ISO base media file whose brand is HEIF's (AVIF is not)."""
    return len(data) >= 12 and data[4:8] == b"ftyp" and data[8:12] in HEIF_BRANDS


def register_heif() -> bool:
    """Teach Pillow to open HEIC/HEIF (pillow-heif), once per process; False when
    pillow-heif is not installed."""
    global _heif
    if _heif is None:
        try:
            import pillow_heif

            pillow_heif.register_heif_opener()
            _heif = True
        except ImportError:
            _heif = False
    return _heif


# --- rewriting a photo -------------------------------------------------------------------


def adjust_after_resize(exif: Image.Exif, scale: float, size: tuple[int, int]) -> Image.Exif:
    """The EXIF of a photo turned upright and scaled by `scale` to `size`, kept true to the
    new pixels: Orientation 1, the focal plane resolutions scaled (swapped when turned),
    PixelX/YDimension the new size. FocalLength and its 35 mm equivalent do not change."""
    turned = exif.get(ORIENTATION) in (5, 6, 7, 8)
    if ORIENTATION in exif:
        exif[ORIENTATION] = 1
    sub = exif.get_ifd(EXIF_IFD)
    xr, yr = sub.get(FOCAL_PLANE_X_RES), sub.get(FOCAL_PLANE_Y_RES)
    if turned:
        xr, yr = yr, xr
    for tag, v in ((FOCAL_PLANE_X_RES, xr), (FOCAL_PLANE_Y_RES, yr)):
        n = _number(v)
        if n is not None:
            sub[tag] = TiffImagePlugin.IFDRational(round(n * scale * 1000), 1000)
        else:
            sub.pop(tag, None)
    if PIXEL_X_DIMENSION in sub or PIXEL_Y_DIMENSION in sub:
        sub[PIXEL_X_DIMENSION], sub[PIXEL_Y_DIMENSION] = size
    return exif


def shrink_photo(data: bytes, max_long_side: int, quality: int = 92) -> tuple[bytes, str] | None:
    """A photo whose long side is over `max_long_side` (or that is HEIF, which the store
    does not keep), decoded upright, scaled to fit (area averaging) and encoded again with
    its EXIF kept true (`adjust_after_resize`): (bytes, "JPEG" | "PNG"). PNG stays PNG,
    JPEG and HEIF become JPEG. None when the photo is fine as it is (`max_long_side` 0
    keeps every size). Raises what Pillow raises on a photo it cannot decode."""
    heif = is_heif(data)
    if heif:
        register_heif()
    with Image.open(io.BytesIO(data)) as im:
        w, h = im.size
        if not heif and (max_long_side <= 0 or max(w, h) <= max_long_side):
            return None
        fmt = "PNG" if im.format == "PNG" else "JPEG"
        try:
            exif = im.getexif()
        except Exception:  # a damaged EXIF block: the photo goes on without it
            exif = Image.Exif()
        orientation = read_exif(im).orientation
        icc = im.info.get("icc_profile")
        s = 1.0 if max_long_side <= 0 else min(1.0, max_long_side / max(w, h))
        if im.format == "JPEG" and s < 0.5:
            # libjpeg decodes at 1/2, 1/4 or 1/8 scale directly, never below the request:
            # a 48 MP photo is decoded at a quarter of the cost.
            im.draft(im.mode, (math.ceil(w * s), math.ceil(h * s)))
        im.load()
        img = upright(im)
    uw, uh = upright_size(w, h, orientation)
    size = (max(1, round(uw * s)), max(1, round(uh * s)))
    if img.size != size:
        img = img.resize(size, Image.Resampling.BOX)
    try:
        exif_bytes = adjust_after_resize(exif, size[0] / uw, size).tobytes()
    except Exception:  # tags Pillow cannot write back: the photo goes on without EXIF
        exif_bytes = b""
    if fmt == "JPEG" and img.mode not in ("RGB", "L"):
        img = img.convert("RGB")
    out = io.BytesIO()
    kw: dict = {"quality": quality} if fmt == "JPEG" else {}
    if icc:
        kw["icc_profile"] = icc
    img.save(out, fmt, exif=exif_bytes, **kw)
    return out.getvalue(), fmt


def _jpeg_segments(data: bytes) -> list[tuple[int, int, int]]:
    """(marker, start, end) of the segments before the scan of a JPEG."""
    segs, i = [], 2
    while i + 4 <= len(data) and data[i] == 0xFF:
        marker = data[i + 1]
        if marker == 0xDA:  # start of scan: the entropy-coded data follows
            break
        end = i + 2 + int.from_bytes(data[i + 2 : i + 4], "big")
        segs.append((marker, i, end))
        i = end
    return segs


def with_focal_35mm(data: bytes, focal_35mm: float) -> bytes:
    """The photo with FocalLengthIn35mmFilm set to `focal_35mm` (whole mm, as the tag
    holds it). A JPEG keeps its pixels byte for byte (only its Exif APP1 segment is written);
    other formats are encoded again as PNG (lossless) with the EXIF. Raises what Pillow
    raises on bytes it cannot open."""
    f35 = max(1, min(65535, round(focal_35mm)))
    if is_heif(data):
        register_heif()
    with Image.open(io.BytesIO(data)) as im:
        try:
            exif = im.getexif()
            exif.get_ifd(EXIF_IFD)[FOCAL_35MM] = f35
            payload = exif.tobytes()  # b"Exif\0\0" + TIFF
        except Exception:  # tags Pillow cannot read or write back
            payload = b""
        if not payload or len(payload) + 2 > 0xFFFF:
            # A new block with what matters here: the orientation and the focal length.
            exif = Image.Exif()
            if (o := read_exif(im).orientation) != 1:
                exif[ORIENTATION] = o
            exif.get_ifd(EXIF_IFD)[FOCAL_35MM] = f35
            payload = exif.tobytes()
        if im.format != "JPEG":
            im.load()
            out = io.BytesIO()
            im.save(out, "PNG", exif=payload)
            return out.getvalue()
    app1 = b"\xff\xe1" + (len(payload) + 2).to_bytes(2, "big") + payload
    segs = _jpeg_segments(data)
    for marker, start, end in segs:
        if marker == 0xE1 and data[start + 4 : start + 10] == b"Exif\x00\x00":
            return data[:start] + app1 + data[end:]
    # No EXIF yet: after SOI and a JFIF APP0, where readers look for it.
    at = segs[0][2] if segs and segs[0][0] == 0xE0 else 2
    return data[:at] + app1 + data[at:]
