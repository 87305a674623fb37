"""pipeline/exif.py: the one EXIF reading of mapping, localisation, uploads and the scene
generator. Focal lengths on known 35 mm values (landscape and portrait), the focal plane
tags, garbage, orientation, scaling a photo with its EXIF kept true, writing the focal
length into a photo, and HEIC."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
from PIL import Image, ImageOps, TiffImagePlugin

from pipeline import exif
from pipeline.exif import ExifInfo, focal_px, focal_px_from_35mm


def tags(
    f35: float | None = None,
    orientation: int | None = None,
    f_mm: float | None = None,
    plane_res: float | None = None,
    plane_unit: int | None = None,
    make: str = "",
    model: str = "",
) -> bytes:
    ex = Image.Exif()
    if orientation is not None:
        ex[exif.ORIENTATION] = orientation
    if make:
        ex[exif.MAKE] = make
    if model:
        ex[exif.MODEL] = model
    sub = ex.get_ifd(exif.EXIF_IFD)
    if f35 is not None:
        sub[exif.FOCAL_35MM] = f35
    if f_mm is not None:
        sub[exif.FOCAL_LENGTH] = TiffImagePlugin.IFDRational(round(f_mm * 1000), 1000)
    if plane_res is not None:
        r = TiffImagePlugin.IFDRational(round(plane_res * 1000), 1000)
        sub[exif.FOCAL_PLANE_X_RES] = sub[exif.FOCAL_PLANE_Y_RES] = r
        sub[exif.FOCAL_PLANE_UNIT] = plane_unit
    return ex.tobytes()


def jpeg(w: int, h: int, exif_bytes: bytes = b"", fmt: str = "JPEG", seed: int = 0) -> bytes:
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 255, (max(1, h // 16), max(1, w // 16), 3), dtype=np.uint8)
    img = Image.fromarray(small).resize((w, h), Image.Resampling.BILINEAR)
    buf = io.BytesIO()
    img.save(buf, fmt, exif=exif_bytes, **({"quality": 90} if fmt == "JPEG" else {}))
    return buf.getvalue()


def opened(data: bytes) -> Image.Image:
    return Image.open(io.BytesIO(data))


# --- the focal length ---------------------------------------------------------------------


@pytest.mark.parametrize(
    ("w", "h", "f35", "expect"),
    [
        # A 12 MP phone, 26 mm equivalent: 26 / 43.27 x 5040 px (its 4.2 mm lens on a
        # 5.6 mm wide sensor is 3024 px; "36 mm across the long side" would say 2912).
        (4032, 3024, 26, 3028.66),
        (3024, 4032, 26, 3028.66),  # the same phone held upright
        # 3:2 (a 36x24 frame's own shape): the diagonal and the long side agree.
        (6000, 4000, 35, 5833.33),
        (4000, 6000, 35, 5833.33),
        # The rendered scenes' renders before the generator wrote by the diagonal.
        (800, 600, 28, 647.15),
    ],
)
def test_focal_from_known_35mm_values(w, h, f35, expect):
    assert focal_px_from_35mm(f35, w, h) == pytest.approx(expect, abs=0.01)
    f = focal_px(ExifInfo(focal_length_35mm=f35), w, h)
    assert f is not None and f.source == "exif_35mm"
    assert f.px == pytest.approx(expect, abs=0.01)
    assert exif.focal_35mm_from_px(expect, w, h) == pytest.approx(f35, abs=1e-3)
    # From the bytes of a photo, as the mapper and the localiser read them.
    assert focal_px(exif.read_exif(opened(jpeg(w, h, tags(f35)))), w, h).px == pytest.approx(
        expect, abs=0.01
    )


def test_portrait_photo_reads_the_same_focal_length_upright():
    """Stored landscape with Orientation 6, as phones store a portrait shot: upright it is
    3024x4032 and the focal length (a property of the lens) is unchanged."""
    data = jpeg(4032, 3024, tags(26, orientation=6))
    im = opened(data)
    info = exif.read_exif(im)
    assert info.orientation == 6
    up = exif.upright(im)
    assert up.size == (3024, 4032) == exif.upright_size(4032, 3024, 6)
    assert focal_px(info, *up.size).px == pytest.approx(3028.66, abs=0.01)


def test_focal_plane_resolution_when_there_is_no_35mm_value():
    # 4.2 mm lens, 5.6 mm sensor over 4032 px = 720 px/mm, in each unit EXIF allows.
    for res, unit in [(720 * 25.4, 2), (7200, 3), (720, 4), (0.72, 5)]:
        info = exif.read_exif(
            opened(jpeg(4032, 3024, tags(f_mm=4.2, plane_res=res, plane_unit=unit)))
        )
        f = focal_px(info, 4032, 3024)
        assert f is not None and f.source == "exif_focal_plane"
        assert f.px == pytest.approx(3024.0, rel=1e-3)
    # The 35 mm equivalent comes first, as in COLMAP.
    info = ExifInfo(focal_length_35mm=26, focal_length_mm=4.2, focal_plane_px_per_mm=720)
    assert focal_px(info, 4032, 3024).source == "exif_35mm"


@pytest.mark.parametrize("bad", [0, 1, 2, 7, 401, 65535])
def test_garbage_is_no_focal_length(bad):
    assert focal_px(ExifInfo(focal_length_35mm=bad), 800, 600) is None
    assert focal_px(exif.read_exif(opened(jpeg(800, 600, tags(bad)))), 800, 600) is None


def test_implausible_focal_plane_is_no_focal_length():
    # 4032 px at 72 px/mm is a 56 mm wide sensor with a 4.2 mm lens: a 4 mm equivalent.
    assert focal_px(ExifInfo(focal_length_mm=4.2, focal_plane_px_per_mm=72), 4032, 3024) is None
    # A sensor 4032 mm wide (1 px/mm): the tags of a resizer that knew nothing.
    assert focal_px(ExifInfo(focal_length_mm=3000, focal_plane_px_per_mm=1), 4032, 3024) is None
    # Unit 1 ("no absolute unit") says nothing in mm.
    info = exif.read_exif(opened(jpeg(400, 300, tags(f_mm=4.2, plane_res=720, plane_unit=1))))
    assert info.focal_plane_px_per_mm is None


@pytest.mark.filterwarnings("ignore:Corrupt EXIF data")
def test_make_model_and_damaged_exif():
    info = exif.read_exif(opened(jpeg(64, 48, tags(26, make="Acme\x00", model=" One "))))
    assert (info.make, info.model, info.focal_length_35mm) == ("Acme", "One", 26.0)
    assert exif.read_exif(opened(jpeg(64, 48))) == ExifInfo()
    # An EXIF block cut short: nothing is read, nothing raises.
    data = jpeg(64, 48, tags(26, make="Acme"))
    cut = bytearray(data)
    i = cut.find(b"Exif\x00\x00")
    cut[i + 10 : i + 30] = b"\xff" * 20
    im = opened(bytes(cut))
    assert isinstance(exif.read_exif(im), ExifInfo)
    assert exif.upright(im).size == (64, 48)


def test_mapping_localisation_and_the_generator_read_alike():
    """The 647 px / 622 px disagreement of issue 17 is gone: one reading everywhere, and
    the generator writes the tag that reading gives back as its true focal length."""
    from pipeline.localization.query import decode
    from pipeline.mapping.database import focal_prior
    from pipeline.mapping.features import ExifCamera
    from pipeline.scene import generate

    data = jpeg(800, 600, tags(28))
    _, prior = decode(data)
    f_map, is_prior = focal_prior(ExifCamera(800, 600, focal_length_35mm=28))
    assert is_prior and prior.source == "exif_35mm"
    assert prior.focal_px == pytest.approx(f_map) == pytest.approx(647.15, abs=0.01)

    cam = generate.CAMERA
    written = exif.read_exif(opened(jpeg(cam.width, cam.height, generate.exif_bytes(cam))))
    assert written.focal_length_35mm == generate.focal_35mm(cam) == 27
    back = focal_px(written, cam.width, cam.height).px
    assert back == pytest.approx(cam.f, rel=0.01)  # 624 px for 628: the tag's whole mm
    # Its FocalLength over the sensor width it states is the true focal length exactly.
    assert written.focal_length_mm * cam.width / generate.SENSOR_WIDTH_MM == pytest.approx(
        cam.f, abs=0.1
    )


# --- orientation --------------------------------------------------------------------------

# How each Orientation value stores an upright picture (its inverse is what decoders do).
STORE = {
    1: lambda a: a,
    2: np.fliplr,
    3: lambda a: np.rot90(a, 2),
    4: np.flipud,
    5: lambda a: np.transpose(a, (1, 0, 2)),
    6: lambda a: np.rot90(a, 1),
    7: lambda a: np.rot90(np.transpose(a, (1, 0, 2)), 2),
    8: lambda a: np.rot90(a, -1),
}


@pytest.mark.parametrize("orientation", range(1, 9))
def test_upright_undoes_every_orientation(orientation):
    up = np.zeros((30, 40, 3), np.uint8)
    up[:6, :4] = 255  # top-left marker
    up[-3:, 10:20] = 128
    stored = np.ascontiguousarray(STORE[orientation](up))
    buf = io.BytesIO()
    Image.fromarray(stored).save(buf, "PNG", exif=tags(26, orientation=orientation))
    im = opened(buf.getvalue())
    out = exif.upright(im)
    assert np.array_equal(np.asarray(out), up)
    assert out.size == exif.upright_size(*im.size, exif.read_exif(im).orientation)
    assert exif.read_exif(out).orientation == 1  # the copy's tag no longer turns it


# --- scaling on upload --------------------------------------------------------------------


def test_shrink_keeps_exif_true_to_the_new_pixels():
    data = jpeg(4032, 3024, tags(26, orientation=6, f_mm=4.2, plane_res=720, plane_unit=4,
                                 make="Acme", model="One"))  # fmt: skip
    before = opened(data)
    f_before = focal_px(exif.read_exif(before), 3024, 4032).px
    out, fmt = exif.shrink_photo(data, 2048)
    im = opened(out)
    info = exif.read_exif(im)
    assert fmt == "JPEG" and im.format == "JPEG"
    assert im.size == (1536, 2048)  # upright, long side at the limit
    assert info.orientation == 1 and (info.make, info.model) == ("Acme", "One")
    assert info.focal_length_35mm == 26 and info.focal_length_mm == pytest.approx(4.2)
    assert info.focal_plane_px_per_mm == pytest.approx(720 * 2048 / 4032, rel=1e-4)
    # The same lens in the new pixels, by either tag.
    assert focal_px(info, *im.size).px == pytest.approx(f_before * 2048 / 4032, rel=1e-6)
    plane = ExifInfo(focal_length_mm=4.2, focal_plane_px_per_mm=info.focal_plane_px_per_mm)
    assert focal_px(plane, *im.size).px == pytest.approx(3024 * 2048 / 4032, rel=1e-3)
    # The pixels are the original's, turned and averaged.
    ref = ImageOps.exif_transpose(before).convert("L").resize((1536, 2048), Image.Resampling.BOX)
    diff = np.abs(np.asarray(im.convert("L"), float) - np.asarray(ref, float))
    assert diff.mean() < 2.0


def test_shrink_leaves_small_photos_and_keeps_png_png():
    assert exif.shrink_photo(jpeg(2048, 1536, tags(26, orientation=6)), 2048) is None
    assert exif.shrink_photo(jpeg(4032, 3024), 0) is None  # 0: every size as uploaded
    out, fmt = exif.shrink_photo(jpeg(1200, 400, tags(30), fmt="PNG"), 600)
    im = opened(out)
    assert (fmt, im.format, im.size) == ("PNG", "PNG", (600, 200))
    assert exif.read_exif(im).focal_length_35mm == 30


def test_shrink_decodes_large_jpegs_at_reduced_scale():
    """A 48 MP photo is decoded by libjpeg at 1/2 or 1/4 scale, then averaged to size."""
    data = jpeg(8064, 6048, tags(24))
    out, _ = exif.shrink_photo(data, 1600)
    im = opened(out)
    assert im.size == (1600, 1200)
    assert focal_px(exif.read_exif(im), *im.size).px == pytest.approx(
        focal_px_from_35mm(24, 1600, 1200)
    )


# --- the focal length written into a photo (/localize's focal_35mm field) --------------------


def _scan(data: bytes) -> bytes:
    return data[data.index(b"\xff\xda") :]


def test_with_focal_keeps_jpeg_pixels_byte_for_byte():
    plain = jpeg(640, 480)  # no EXIF, as a canvas writes it
    out = exif.with_focal_35mm(plain, 26)
    assert _scan(out) == _scan(plain)
    info = exif.read_exif(opened(out))
    assert info.focal_length_35mm == 26 and info.orientation == 1
    assert np.array_equal(np.asarray(opened(out)), np.asarray(opened(plain)))
    # A photo with EXIF: the tag is replaced, the rest (orientation, make) kept.
    tagged = jpeg(640, 480, tags(40, orientation=8, make="Acme"))
    info = exif.read_exif(opened(exif.with_focal_35mm(tagged, 26.4)))
    assert (info.focal_length_35mm, info.orientation, info.make) == (26, 8, "Acme")
    assert _scan(exif.with_focal_35mm(tagged, 26)) == _scan(tagged)
    # PNG: encoded again, losslessly, with the tag.
    png = jpeg(64, 48, fmt="PNG")
    out = exif.with_focal_35mm(png, 26)
    assert opened(out).format == "PNG" and exif.read_exif(opened(out)).focal_length_35mm == 26
    assert np.array_equal(np.asarray(opened(out)), np.asarray(opened(png)))


# --- HEIC ---------------------------------------------------------------------------------


def heic(w: int = 640, h: int = 480, exif_bytes: bytes = b"") -> bytes:
    assert exif.register_heif(), "pillow-heif is a dependency (pyproject.toml)"
    rng = np.random.default_rng(3)
    small = rng.integers(0, 255, (h // 16, w // 16, 3), dtype=np.uint8)
    img = Image.fromarray(small).resize((w, h), Image.Resampling.BILINEAR)
    buf = io.BytesIO()
    img.save(buf, "HEIF", quality=90, exif=exif_bytes or None)
    return buf.getvalue()


def test_heic_is_read_like_a_jpeg():
    from pipeline.imagecheck import inspect_photo, sniff
    from pipeline.localization.query import decode

    data = heic(640, 480, tags(26, orientation=6))
    assert exif.is_heif(data) and sniff(data) == "HEIF"
    info = inspect_photo(data, max_pixels=60_000_000, expect="HEIF")
    assert (info.format, info.warnings) == ("HEIF", [])
    # libheif turns it upright itself and reports Orientation 1; the focal length stays.
    grey, prior = decode(data)
    assert grey.shape == (640, 480)
    assert prior.focal_px == pytest.approx(focal_px_from_35mm(26, 480, 640))
    out, fmt = exif.shrink_photo(data, 2048)  # the store keeps JPEG
    im = opened(out)
    assert (fmt, im.format, im.size) == ("JPEG", "JPEG", (480, 640))
    assert exif.read_exif(im).focal_length_35mm == 26


def test_heic_refused_with_the_reason_without_pillow_heif(monkeypatch):
    from pipeline.imagecheck import PhotoRejected, inspect_photo
    from pipeline.localization.query import BadImage, decode

    data = heic()
    monkeypatch.setattr(exif, "_heif", False)  # as if pillow-heif were not installed
    with pytest.raises(PhotoRejected) as e:
        inspect_photo(data, max_pixels=60_000_000)
    assert e.value.problem == "not_image" and "HEIC" in e.value.message
    assert "send JPEG or PNG" in e.value.message
    with pytest.raises(BadImage, match="pillow-heif is not installed"):
        decode(data)


def test_imagecheck_warns_about_what_the_pipeline_ignores():
    from pipeline.imagecheck import inspect_photo

    for bad in (65535, 2, 500):
        w = inspect_photo(jpeg(64, 48, tags(bad)), max_pixels=10**6).warnings
        assert w and f"EXIF 35 mm focal length {bad}" in w[0] and "ignored" in w[0]
    assert inspect_photo(jpeg(64, 48, tags(26)), max_pixels=10**6).warnings == []


def test_film_diagonal():
    assert math.isclose(exif.FILM_DIAGONAL_MM, 43.2666, abs_tol=1e-4)
