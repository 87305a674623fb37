"""Photos, good and bad, made in memory for the input tests (tests/test_security_*.py,
tests/test_reliability_*.py). Each bad one is what a phone, a broken upload or an
attacker may send."""

from __future__ import annotations

import io
import random
import struct
import zlib
from functools import lru_cache

import numpy as np
from PIL import Image


def _noise(w: int, h: int, seed: int) -> Image.Image:
    """Grey Gaussian noise drawn from `seed`: the same bytes every run (PIL's effect_noise
    draws from the C library's rand(), and a corrupt() of it was accepted 37 times in 300)."""
    rng = np.random.default_rng(seed)
    g = np.clip(rng.normal(128, 30 + seed % 50, (h, w)), 0, 255).astype(np.uint8)
    return Image.fromarray(g).convert("RGB")


def jpeg(w: int = 320, h: int = 240, seed: int = 0, quality: int = 85, exif: bytes = b"") -> bytes:
    buf = io.BytesIO()
    _noise(w, h, seed).save(buf, "JPEG", quality=quality, exif=exif)
    return buf.getvalue()


def png(w: int = 320, h: int = 240, seed: int = 0) -> bytes:
    buf = io.BytesIO()
    _noise(w, h, seed).save(buf, "PNG")
    return buf.getvalue()


def truncated(data: bytes | None = None, keep: float = 0.6) -> bytes:
    data = data or jpeg()
    return data[: int(len(data) * keep)]


def corrupt(data: bytes | None = None, seed: int = 1) -> bytes:
    """A JPEG with bytes flipped inside its entropy-coded data (header intact)."""
    data = bytearray(data or jpeg(640, 480))
    rng = random.Random(seed)
    start = len(data) // 3
    for _ in range(200):
        data[rng.randrange(start, len(data) - 2)] ^= 0xFF
    return bytes(data)


def _png_chunk(kind: bytes, body: bytes) -> bytes:
    return (
        struct.pack(">I", len(body))
        + kind
        + body
        + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)
    )


@lru_cache
def png_bomb(w: int = 20000, h: int = 20000) -> bytes:
    """A valid greyscale PNG of w x h black pixels: a few hundred KB that decode to
    w*h bytes (400 MB for 20000x20000)."""
    row = b"\x00" * (w + 1)  # filter byte + pixels
    comp = zlib.compressobj(9)
    idat = b"".join(comp.compress(row) for _ in range(h)) + comp.flush()
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + _png_chunk(b"IHDR", ihdr)
        + _png_chunk(b"IDAT", idat)
        + _png_chunk(b"IEND", b"")
    )


def png_header_only(w: int, h: int) -> bytes:
    """A PNG claiming w x h whose pixel data is a few bytes of nothing."""
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + _png_chunk(b"IHDR", ihdr)
        + _png_chunk(b"IDAT", zlib.compress(b"\x00" * 64))
        + _png_chunk(b"IEND", b"")
    )


def garbage_exif(seed: int = 0) -> bytes:
    """A good JPEG whose APP1 EXIF block is random bytes after a valid TIFF header."""
    rng = random.Random(seed)
    payload = b"Exif\x00\x00II*\x00\x08\x00\x00\x00" + bytes(rng.randrange(256) for _ in range(400))
    base = jpeg(320, 240, seed)
    seg = b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload
    return base[:2] + seg + base[2:]


def absurd_exif() -> bytes:
    """A good JPEG whose EXIF is well-formed but says nonsense (focal 65535 mm, an
    orientation that does not exist)."""
    e = Image.Exif()
    e[0x0112] = 9
    ifd = e.get_ifd(0x8769)
    ifd[0xA405] = 65535
    ifd[0x920A] = 1e9
    return jpeg(320, 240, 7, exif=e.tobytes())


def gif() -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", (64, 64), (10, 200, 30)).save(buf, "GIF")
    return buf.getvalue()
