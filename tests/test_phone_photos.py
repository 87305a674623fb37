"""Photos as phones take them (issue 17, part 2): large originals scaled once on upload,
HEIC, portrait photos stored sideways with an Orientation tag, two phones in one set, and
the web client's shrunk localisation photo with its focal length as a form field.

The unit side of pipeline/exif.py is tests/test_exif.py."""

from __future__ import annotations

import io

import numpy as np
from PIL import Image

from contracts.settings import DEV_UPLOAD_TOKEN
from pipeline import exif

UP = {"Authorization": f"Bearer {DEV_UPLOAD_TOKEN}"}


def _tags(f35: int | None = None, orientation: int | None = None, **more: float) -> bytes:
    ex = Image.Exif()
    if orientation is not None:
        ex[exif.ORIENTATION] = orientation
    sub = ex.get_ifd(exif.EXIF_IFD)
    if f35 is not None:
        sub[exif.FOCAL_35MM] = f35
    for tag, v in more.items():
        sub[getattr(exif, tag.upper())] = v
    return ex.tobytes()


def _photo(w: int, h: int, exif_bytes: bytes = b"", fmt: str = "JPEG", seed: int = 0) -> bytes:
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 255, (h // 32, w // 32, 3), dtype=np.uint8)
    img = Image.fromarray(small).resize((w, h), Image.Resampling.BILINEAR)
    buf = io.BytesIO()
    img.save(buf, fmt, exif=exif_bytes or None, quality=90)
    return buf.getvalue()


def _stored(tmp_path, map_id: str = "m") -> dict[str, bytes]:
    root = tmp_path / "home" / "maps" / map_id / "photos"
    return {p.name: p.read_bytes() for p in root.rglob("*") if p.is_file()}


# --- uploads: large originals scaled once, HEIC stored as JPEG ---------------------------


def test_large_originals_are_stored_scaled_upright_with_their_focal_length(inproc_app, tmp_path):
    portrait = _photo(4032, 3024, _tags(26, orientation=6, pixel_x_dimension=4032,
                                        pixel_y_dimension=3024))  # fmt: skip
    landscape = _photo(6000, 4000, _tags(24), seed=1)  # 24 MP, 3:2
    png = _photo(2400, 1600, _tags(35), fmt="PNG", seed=2)
    small = _photo(1600, 1200, _tags(26, orientation=8), seed=3)
    files = [("photos", (n, d, "image/png" if n.endswith(".png") else "image/jpeg"))
             for n, d in [("p.jpg", portrait), ("l.jpg", landscape), ("g.png", png),
                          ("s.jpg", small)]]  # fmt: skip
    with inproc_app() as c:
        r = c.post("/v1/maps/m/photosets", files=files, data={"mode": "build"}, headers=UP)
    assert r.status_code == 202, r.text
    notes = r.json()["warnings"]
    assert "p.jpg: stored as JPEG, 4032x3024 scaled to a long side of 2048 px" in notes
    assert "l.jpg: stored as JPEG, 6000x4000 scaled to a long side of 2048 px" in notes
    stored = _stored(tmp_path)
    assert sorted(stored) == ["g.png", "l.jpg", "p.jpg", "s.jpg"]
    expect = {"p.jpg": ("JPEG", (1536, 2048), 26), "l.jpg": ("JPEG", (2048, 1365), 24),
              "g.png": ("PNG", (2048, 1365), 35)}  # fmt: skip
    for name, (fmt, size, f35) in expect.items():
        im = Image.open(io.BytesIO(stored[name]))
        info = exif.read_exif(im)
        assert (im.format, im.size, info.orientation) == (fmt, size, 1), name
        assert info.focal_length_35mm == f35  # scale-free: the same lens in the new pixels
        assert exif.upright(im).size == size
    sub = Image.open(io.BytesIO(stored["p.jpg"])).getexif().get_ifd(exif.EXIF_IFD)
    assert (sub[exif.PIXEL_X_DIMENSION], sub[exif.PIXEL_Y_DIMENSION]) == (1536, 2048)
    # Within the limit: byte for byte, its Orientation tag kept (mapping honours it).
    assert stored["s.jpg"] == small
    # The stored portrait is the original turned upright and averaged.
    ref = exif.upright(Image.open(io.BytesIO(portrait))).convert("L")
    ref = ref.resize((1536, 2048), Image.Resampling.BOX)
    got = Image.open(io.BytesIO(stored["p.jpg"])).convert("L")
    assert np.abs(np.asarray(got, float) - np.asarray(ref, float)).mean() < 2.0


def test_the_limit_is_a_setting(inproc_app, tmp_path):
    big = _photo(4032, 3024, _tags(26))
    with inproc_app(MAX_PHOTO_LONG_SIDE="0") as c:
        r = c.post("/v1/maps/m/photosets", files=[("photos", ("a.jpg", big, "image/jpeg"))],
                   data={"mode": "build"}, headers=UP)  # fmt: skip
    assert r.status_code == 202 and r.json()["warnings"] == []
    assert _stored(tmp_path)["a.jpg"] == big


def _heic(w: int, h: int, exif_bytes: bytes = b"", seed: int = 0) -> bytes:
    assert exif.register_heif(), "pillow-heif is a dependency (pyproject.toml)"
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 255, (h // 32, w // 32, 3), dtype=np.uint8)
    img = Image.fromarray(small).resize((w, h), Image.Resampling.BILINEAR)
    buf = io.BytesIO()
    # x265's fastest preset: a 5 MP photo in seconds, not half a minute.
    img.save(buf, "HEIF", quality=80, exif=exif_bytes or None, enc_params={"preset": "ultrafast"})
    return buf.getvalue()


def test_a_heic_photo_is_accepted_and_stored_as_jpeg(inproc_app, tmp_path):
    data = _heic(2560, 1920, _tags(26, orientation=6))
    with inproc_app() as c:
        r = c.post("/v1/maps/m/photosets", files=[("photos", ("IMG_0001.HEIC", data, "image/heic"))],
                   data={"mode": "build"}, headers=UP)  # fmt: skip
    assert r.status_code == 202, r.text
    assert r.json()["warnings"] == [
        "IMG_0001.HEIC: converted from HEIC to JPEG, 1920x2560 scaled to a long side of 2048 px"
    ]
    stored = _stored(tmp_path)["IMG_0001.HEIC"]  # its name kept: a GCP file may refer to it
    im = Image.open(io.BytesIO(stored))
    assert (im.format, im.size) == ("JPEG", (1536, 2048))
    assert exif.read_exif(im).focal_length_35mm == 26


def test_heic_refused_with_the_reason_when_it_cannot_be_decoded(inproc_app, tmp_path, monkeypatch):
    data = _heic(640, 480)
    monkeypatch.setattr(exif, "_heif", False)  # as without pillow-heif
    with inproc_app() as c:
        r = c.post("/v1/maps/m/photosets", files=[("photos", ("a.heic", data, "image/heic"))],
                   data={"mode": "build"}, headers=UP)  # fmt: skip
    assert r.status_code == 415
    assert "pillow-heif is not installed" in r.json()["detail"]
    assert "send JPEG or PNG" in r.json()["detail"]
    assert _stored(tmp_path) == {}
