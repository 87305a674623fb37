"""Is this a photo we can use? Checked from the bytes, cheaply, before anything decodes
it in full: format by content (not by name), size from the header against a pixel limit
(a 20000x20000 PNG is a few hundred KB and decodes to over a gigabyte), then a decode
at reduced scale, which reads every byte of a JPEG and so finds a truncated or corrupt
one. A broken EXIF block is not a reason to refuse a photo: its pixels are fine, and the
pipeline ignores what it cannot read there (the check says so in `warnings`).

HEIC/HEIF (phones' default format) is accepted when pillow-heif is installed (it is a
dependency), and refused with a message saying what to send instead when it is not.

Used by the services (uploads, /localize) and by the workers (photos from the store).
"""

from __future__ import annotations

import io
import math
import warnings
from dataclasses import dataclass, field
from typing import Literal

from PIL import Image, UnidentifiedImageError

from pipeline import exif

JPEG_MAGIC = b"\xff\xd8\xff"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
MIN_SIDE = 16

# Why a photo is refused; services map each to an HTTP status.
Problem = Literal["empty", "not_image", "wrong_type", "too_many_pixels", "too_small", "corrupt"]

Format = Literal["JPEG", "PNG", "HEIF"]


class PhotoRejected(ValueError):
    def __init__(self, problem: Problem, message: str):
        super().__init__(message)
        self.problem = problem
        self.message = message


@dataclass
class PhotoInfo:
    format: Format
    width: int
    height: int
    warnings: list[str] = field(default_factory=list)


def sniff(data: bytes) -> Format | None:
    """The format the bytes say they are, from their first bytes only."""
    if data.startswith(JPEG_MAGIC):
        return "JPEG"
    if data.startswith(PNG_MAGIC):
        return "PNG"
    if exif.is_heif(data):
        return "HEIF"
    return None


def _exif_warnings(im: Image.Image) -> list[str]:
    try:
        ex = im.getexif()
        sub = ex.get_ifd(exif.EXIF_IFD) if ex else {}
        f35 = sub.get(exif.FOCAL_35MM) if sub else None
    except Exception as exc:  # Pillow raises many types on a damaged EXIF block
        return [f"EXIF unreadable, ignored ({type(exc).__name__})"]
    if f35 is not None:
        try:
            v = float(f35)
        except (TypeError, ValueError, ZeroDivisionError):
            v = math.nan
        # What pipeline.exif ignores as no prior (mapping and localisation alike).
        if not exif.plausible_35mm(v if math.isfinite(v) else None):
            return [f"EXIF 35 mm focal length {f35!r} is not plausible, ignored"]
    return []


def inspect_photo(
    data: bytes,
    *,
    max_pixels: int,
    expect: Format | None = None,
    decode: bool = True,
) -> PhotoInfo:
    """Check a photo's bytes; raises PhotoRejected with the reason, else returns its
    format, size and warnings. `expect` is the format the file name announces; with
    `decode=False` only the header is read (the caller decodes it itself, later)."""
    if not data:
        raise PhotoRejected("empty", "empty file (0 bytes)")
    kind = sniff(data)
    if kind is None:
        raise PhotoRejected("not_image", "not a JPEG or PNG photo (by its content), nor HEIC")
    if kind == "HEIF" and not exif.register_heif():
        raise PhotoRejected("not_image", exif.HEIF_UNAVAILABLE)
    if expect is not None and kind != expect:
        raise PhotoRejected("wrong_type", f"the name says {expect} but the content is {kind}")
    with warnings.catch_warnings():
        # Pillow warns about corrupt EXIF and large images; both are handled here.
        warnings.simplefilter("ignore")
        try:
            im = Image.open(io.BytesIO(data))
        except Image.DecompressionBombError as exc:  # Pillow's own limit, above ours
            raise PhotoRejected(
                "too_many_pixels", f"over the limit of {max_pixels} pixels ({exc})"
            ) from None
        except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as exc:
            raise PhotoRejected("corrupt", f"unreadable {kind} header ({exc})") from None
        with im:
            w, h = im.size
            if w * h > max_pixels:
                raise PhotoRejected(
                    "too_many_pixels",
                    f"{w}x{h} is {w * h} pixels, over the limit of {max_pixels} pixels",
                )
            if min(w, h) < MIN_SIDE:
                raise PhotoRejected("too_small", f"{w}x{h} is too small (at least {MIN_SIDE} px)")
            notes = _exif_warnings(im)
            if decode:
                try:
                    if kind == "JPEG":
                        # 1/8 scale: the whole entropy-coded stream is still read.
                        im.draft("L", (max(1, w // 8), max(1, h // 8)))
                    im.load()
                except Exception as exc:  # truncated, broken data stream, bad tables, ...
                    raise PhotoRejected(
                        "corrupt", f"truncated or corrupt {kind} ({type(exc).__name__}: {exc})"
                    ) from None
    return PhotoInfo(kind, w, h, notes)
