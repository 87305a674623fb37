"""Photos as phones take them (issue 17, part 2): large originals scaled once on upload,
HEIC, portrait photos stored sideways with an Orientation tag, two phones in one set, and
the web client's shrunk localisation photo with its focal length as a form field.

The unit side of pipeline/exif.py is tests/test_exif.py."""

from __future__ import annotations

import io

import numpy as np
import pytest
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
    img.save(buf, fmt, exif=exif_bytes, quality=90)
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


# --- a phone set: portrait photos stored sideways, two phones, HEIC -----------------------

# The second phone: a longer lens and fewer pixels. The centre 720x540 of a scene photo,
# scaled to 600x450, is what a camera at 628 x 600/720 = 523.3 px would have taken from the
# same pose (same principal point, same normalised distortion): 30 mm equivalent.
PHONE2_CROP, PHONE2_SIZE = (720, 540), (600, 450)
PHONE2_F = 628.0 * PHONE2_SIZE[0] / PHONE2_CROP[0]
TURNS = (6, 8, 3)  # the Orientation tags given to every third photo, in turn
HEIC_PHOTOS = ("0010", "0024")  # not GCP photos: those keep their names

# How each Orientation value stores an upright picture (decoders undo it).
STORE = {3: lambda a: np.rot90(a, 2), 6: lambda a: np.rot90(a, 1), 8: lambda a: np.rot90(a, -1)}


def _encode(rgb: np.ndarray, exif_bytes: bytes, fmt: str = "JPEG") -> bytes:
    buf = io.BytesIO()
    img = Image.fromarray(np.ascontiguousarray(rgb))
    if fmt == "HEIF":
        assert exif.register_heif()
        img.save(buf, "HEIF", quality=90, exif=exif_bytes, enc_params={"preset": "ultrafast"})
    else:
        img.save(buf, "JPEG", quality=95, exif=exif_bytes)
    return buf.getvalue()


def _phone2(rgb: np.ndarray) -> np.ndarray:
    h, w = rgb.shape[:2]
    cw, ch = PHONE2_CROP
    x0, y0 = (w - cw) // 2, (h - ch) // 2
    crop = Image.fromarray(rgb[y0 : y0 + ch, x0 : x0 + cw])
    return np.asarray(crop.resize(PHONE2_SIZE, Image.Resampling.LANCZOS))


def _phone_copy(src: bytes, orientation: int | None, phone2: bool, fmt: str = "JPEG") -> bytes:
    """The photo as another phone, or the same phone held another way, would store it."""
    im = Image.open(io.BytesIO(src))
    ex = im.getexif()
    rgb = np.asarray(exif.upright(im).convert("RGB"))
    if phone2:
        rgb = _phone2(rgb)
        ex[exif.MAKE], ex[exif.MODEL] = "OtherPhone", "Two"
        sub = ex.get_ifd(exif.EXIF_IFD)
        sub[exif.FOCAL_35MM] = round(exif.focal_35mm_from_px(PHONE2_F, *PHONE2_SIZE))
        sub.pop(exif.FOCAL_LENGTH, None)
    if orientation:
        rgb = STORE[orientation](rgb)
        ex[exif.ORIENTATION] = orientation
    return _encode(rgb, ex.tobytes(), fmt)


@pytest.fixture(scope="module")
def phone_set(small_scene, tmp_path_factory) -> dict:
    """The small scene's 46 photos as a set from two phones: odd ones from the second
    phone, every third one stored sideways or upside down with its Orientation tag, two
    as HEIC. Names keep their stem; `kinds` says what each became."""
    d = tmp_path_factory.mktemp("phones")
    kinds = {}
    for i, p in enumerate(sorted((small_scene / "images").glob("*.jpg"))):
        turn = TURNS[(i // 3) % 3] if i % 3 == 0 else None
        heic = p.stem in HEIC_PHOTOS
        name = p.stem + (".heic" if heic else ".jpg")
        (d / name).write_bytes(
            _phone_copy(p.read_bytes(), turn, phone2=i % 2 == 1, fmt="HEIF" if heic else "JPEG")
        )
        kinds[name] = {"stem": p.stem, "phone": 2 if i % 2 else 1, "turn": turn, "heic": heic}
    # What each decodes to upright is the original (or the second phone's view of it).
    for name in (n for n, k in kinds.items() if k["turn"] or k["heic"]):
        up = exif.upright(Image.open(d / name))
        assert up.size == ((800, 600) if kinds[name]["phone"] == 1 else PHONE2_SIZE), name
    return {"dir": d, "kinds": kinds, "gcp": small_scene / "ground_truth" / "gcp.csv"}


@pytest.fixture(scope="module")
def original_map(ray_running, small_scene, tmp_path_factory):
    from pipeline.mapping import build_map

    out = tmp_path_factory.mktemp("maps") / "originals"
    return build_map(small_scene / "images", out, gcp=small_scene / "ground_truth" / "gcp.csv")


@pytest.fixture(scope="module")
def phone_map(ray_running, phone_set, tmp_path_factory):
    from pipeline.mapping import build_map

    out = tmp_path_factory.mktemp("maps") / "phones"
    return build_map(phone_set["dir"], out, gcp=phone_set["gcp"])


def _truth(scene) -> dict[str, dict]:
    import json

    images = json.loads((scene / "ground_truth" / "images.json").read_text())
    return {d["name"].rsplit(".", 1)[0]: d for d in images}


def _rotation_error_deg(R: np.ndarray, R_true: np.ndarray) -> float:
    c = (np.trace(R @ R_true.T) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def _poses(summary) -> dict[str, tuple[np.ndarray, np.ndarray, int]]:
    """stem -> (camera centre, rotation cam_from_world, camera) of each registered photo."""
    from pipeline import mapbundle

    rec = mapbundle.load(summary.bundle_dir).reconstruction()
    out = {}
    for i in rec.reg_image_ids():
        im = rec.image(i)
        R = np.asarray(im.cam_from_world().rotation.matrix())
        out[im.name.rsplit(".", 1)[0]] = (np.asarray(im.projection_center()), R, im.camera_id)
    return out


def _errors(summary, scene) -> tuple[dict[str, float], dict[str, float]]:
    from pipeline.geometry import Pose

    truth = _truth(scene)
    centre, angle = {}, {}
    for stem, (c, R, _) in _poses(summary).items():
        t = truth[stem]
        centre[stem] = float(np.linalg.norm(c - np.array(t["position"])))
        angle[stem] = _rotation_error_deg(R, Pose.from_json(t["cam_from_world"]).R)
    return centre, angle


@pytest.mark.slow
def test_two_phones_register_in_one_model_with_a_camera_each(phone_map, original_map, phone_set):
    from pipeline import mapbundle

    s, kinds = phone_map, phone_set["kinds"]
    assert s.fragments == 1 and s.metric
    assert s.photos_registered >= min(len(kinds), original_map.photos_registered) - 1
    cams = mapbundle.load(s.bundle_dir).cameras
    assert len(cams) == 2, cams
    by_size = {(c["width"], c["height"]): c for c in cams}
    assert set(by_size) == {(800, 600), PHONE2_SIZE}  # upright: no 600x800 camera
    one, two = by_size[(800, 600)], by_size[PHONE2_SIZE]
    assert one["group"]["make"] == "IndoorNav" and two["group"]["make"] == "OtherPhone"
    assert two["group"]["focal_length_35mm"] == 30
    # Each phone's own focal length, refined by bundle adjustment from its own EXIF prior.
    print("cameras:", [(c["width"], c["height"], [round(p, 3) for p in c["params"]]) for c in cams])
    assert one["params"][0] == pytest.approx(628.0, rel=0.01)
    assert two["params"][0] == pytest.approx(PHONE2_F, rel=0.01)
    # Every photo registered with its own phone's camera, the sideways ones upright.
    for stem, (_, _, cam_id) in _poses(s).items():
        name = next(n for n, k in kinds.items() if k["stem"] == stem)
        want = one if kinds[name]["phone"] == 1 else two
        assert cam_id == want["camera_id"], name


@pytest.mark.slow
def test_sideways_and_heic_photos_build_like_the_originals(phone_map, original_map, phone_set,
                                                            small_scene):  # fmt: skip
    kinds = {k["stem"]: k for k in phone_set["kinds"].values()}
    c0, a0 = _errors(original_map, small_scene)
    c1, a1 = _errors(phone_map, small_scene)
    turned = [s for s, k in kinds.items() if k["turn"] or k["heic"]]
    assert set(turned) <= set(c1), sorted(set(turned) - set(c1))  # all registered
    for label, c, a in (("originals", c0, a0), ("phones", c1, a1)):
        print(f"{label}: {len(c)} registered, centre error median {np.median(list(c.values())):.4f} m"
              f" max {max(c.values()):.4f} m, rotation median {np.median(list(a.values())):.3f} deg")  # fmt: skip
    print(
        f"turned/HEIC photos: centre max {max(c1[s] for s in turned):.4f} m, "
        f"rotation max {max(a1[s] for s in turned):.3f} deg"
    )
    # As well placed as the originals: centres within a centimetre of their accuracy...
    assert np.median(list(c1.values())) <= np.median(list(c0.values())) + 0.01
    assert max(c1[s] for s in turned) <= max(max(c0.values()), 0.03) + 0.02
    # ...and turned the right way: a photo mapped sideways would be 90 degrees off.
    assert max(a1[s] for s in turned) < 1.0, {s: round(a1[s], 2) for s in turned}
    assert np.median(list(a1.values())) <= np.median(list(a0.values())) + 0.2


# --- localisation against the phone set's map ---------------------------------------------

LOC_VARIANTS = ("mapping", "novel", "lighting", "outside")


@pytest.fixture(scope="module")
def scene_queries(small_scene) -> list[dict]:
    import json

    qs = json.loads((small_scene / "ground_truth" / "queries.json").read_text())
    qs = [q for q in qs if q["variant"] in LOC_VARIANTS]
    for q in qs:
        q["bytes"] = (small_scene / "queries" / q["name"]).read_bytes()
    return qs


@pytest.fixture(scope="module")
def answers(original_map, phone_map, scene_queries) -> dict[str, dict[str, dict]]:
    """map -> query -> answer, for the scene's queries and copies of the positives stored
    sideways (each Orientation in turn), on the originals' map and the phone set's."""
    from pipeline.localization.localizer import Localizer, LocalizerConfig

    items = {q["name"]: q["bytes"] for q in scene_queries}
    for i, q in enumerate(q for q in scene_queries if q["positive"]):
        items[f"{q['name']}@{TURNS[i % 3]}"] = _phone_copy(q["bytes"], TURNS[i % 3], False)
    out = {}
    for label, s in (("originals", original_map), ("phones", phone_map)):
        with Localizer(s.bundle_dir, "v1", LocalizerConfig(workers=2)) as loc:
            out[label] = {k: loc.localize(b, k) for k, b in items.items()}
    return out


def _gap(a: dict, b: dict) -> float:
    return float(np.linalg.norm(np.subtract(a["position"], b["position"])))


@pytest.mark.slow
def test_queries_localise_on_the_phone_sets_map_like_on_the_originals(answers, scene_queries):
    orig, phones = answers["originals"], answers["phones"]
    for q in scene_queries:
        a, b = orig[q["name"]], phones[q["name"]]
        if not q["positive"]:
            assert not a["found"] and not b["found"], q["name"]
            continue
        truth = np.array(q["position"])
        print(
            q["name"],
            a["found"],
            b["found"],
            round(_gap(a, b), 4) if a["found"] and b["found"] else "",
        )
        if a["found"]:
            assert b["found"], (q["name"], b.get("reason"))
            assert _gap(a, b) < 0.03, (q["name"], _gap(a, b))
        if b["found"]:
            assert np.linalg.norm(np.array(b["position"]) - truth) < 0.10, q["name"]
    found = sum(phones[q["name"]]["found"] for q in scene_queries if q["positive"])
    assert found >= sum(orig[q["name"]]["found"] for q in scene_queries if q["positive"])


@pytest.mark.slow
def test_sideways_queries_localise_like_the_upright_ones(answers):
    for m in ("originals", "phones"):
        got = answers[m]
        for k, a in got.items():
            if "@" not in k:
                continue
            b = got[k.split("@")[0]]
            assert a["found"] == b["found"], (m, k, a.get("reason"), b.get("reason"))
            if a["found"]:
                print(m, k, f"{_gap(a, b) * 1000:.1f} mm")
                assert _gap(a, b) < 0.02, (m, k, _gap(a, b))
                assert abs((a["heading_deg"] - b["heading_deg"] + 180) % 360 - 180) < 0.5


# --- instruction photos from a map of sideways photos -------------------------------------


@pytest.mark.slow
def test_instruction_photos_are_drawn_upright(phone_map, phone_set, small_scene, tmp_path):
    """A route's instruction photo from a photo stored sideways: upright, the camera's
    size, and the same picture (path and all) as drawn on the original photo."""
    import json

    from pipeline.navigation.build import build_navigation
    from pipeline.navigation.service import Navigation, photos_from_dir

    assert build_navigation(tmp_path / "nav", source=phone_map.bundle_dir)["available"]
    nav = Navigation.load(tmp_path / "nav")
    cases = json.loads((small_scene / "ground_truth" / "routes.json").read_text())
    c = max(cases, key=lambda c: c["length_m"])
    nr = nav.route(c["from"], c["to"], heading_deg=0.0)
    kinds = phone_set["kinds"]
    turned = [v for v, n in enumerate(nav.views.names)
              if kinds[n]["turn"] and kinds[n]["phone"] == 1 and not kinds[n]["heic"]]  # fmt: skip
    assert {kinds[nav.views.names[v]]["turn"] for v in turned} == set(TURNS)
    as_stored = photos_from_dir(phone_set["dir"])
    originals = photos_from_dir(small_scene / "images")

    def turned_by_hand(name: str) -> bytes:  # the stored photo's pixels upright, no tag
        buf = io.BytesIO()
        exif.upright(Image.open(phone_set["dir"] / name)).save(buf, "PNG")
        return buf.getvalue()

    drawn = 0
    for v in turned:
        nr.photos[0] = v  # show instruction 0 on this photo
        a = Image.open(io.BytesIO(nav.instruction_image(nr, 0, as_stored)))
        u = Image.open(io.BytesIO(nav.instruction_image(nr, 0, turned_by_hand)))
        b = Image.open(io.BytesIO(nav.instruction_image(nr, 0, originals)))
        assert a.size == u.size == b.size == (800, 600)
        assert np.array_equal(np.asarray(a), np.asarray(u)), nav.views.names[v]
        # The original photo, drawn alike: only JPEG noise apart (the stored copy was
        # encoded once more). Drawn sideways and squeezed it would be tens of levels off.
        diff = np.abs(np.asarray(a, float) - np.asarray(b, float)).mean(axis=2)
        assert diff.mean() < 4.0, (nav.views.names[v], diff.mean())
        plain = np.asarray(Image.open(io.BytesIO(originals(nav.views.names[v]))).convert("RGB"))
        path = np.abs(np.asarray(b, float) - plain).max(axis=2) > 60
        drawn += int(path.sum() > 500)
        if path.sum() > 500:  # the path is where it is on the original, not rotated away
            assert diff[path].mean() < 10.0
    assert drawn >= 1  # at least one of them shows the path

    # A map built before mapping honoured the tag saw a photo as stored: its camera has the
    # stored shape, and the photo is still drawn as stored, not turned away from its pose.
    def tag_ignored(name: str) -> bytes:
        im = Image.open(small_scene / "images" / name)
        ex = im.getexif()
        ex[exif.ORIENTATION] = 6
        return _encode(np.asarray(im.convert("RGB")), ex.tobytes())

    old = Image.open(io.BytesIO(nav.instruction_image(nr, 0, tag_ignored)))
    diff = np.abs(np.asarray(old, float) - np.asarray(b, float)).mean()
    assert old.size == (800, 600) and diff < 4.0, diff


# --- the web client's shrunk localisation photo (web/src/photo.ts) --------------------------

# photo.ts's rule, reproduced: upright, long side at most QUERY_MAX_SIDE (JS Math.round),
# halving steps then the last one, JPEG at QUERY_JPEG_QUALITY without EXIF; the original's
# FocalLengthIn35mmFilm goes as the form field `focal_35mm`. A photo within the limit and
# KEEP_ORIGINAL_BYTES goes as taken. test_the_web_clients_rule_under_node checks the TS.
QUERY_MAX_SIDE, QUERY_JPEG_QUALITY, KEEP_ORIGINAL_BYTES = 1600, 0.9, 1_500_000


def _js_round(x: float) -> int:
    return int(np.floor(x + 0.5))


def fit_within(w: int, h: int, m: int = QUERY_MAX_SIDE) -> tuple[int, int]:
    s = min(1.0, m / max(w, h))
    return max(1, _js_round(w * s)), max(1, _js_round(h * s))


def client_query(data: bytes) -> tuple[bytes, dict]:
    """(bytes sent, form fields) as the web client sends a photo to /localize."""
    im = Image.open(io.BytesIO(data))
    img = exif.upright(im).convert("RGB")
    w, h = img.size
    if max(w, h) <= QUERY_MAX_SIDE and len(data) <= KEEP_ORIGINAL_BYTES:
        return data, {}
    tw, th = fit_within(w, h)
    while img.width >= 2 * tw and img.height >= 2 * th:
        img = img.resize((_js_round(img.width / 2), _js_round(img.height / 2)),
                         Image.Resampling.BILINEAR)  # fmt: skip
    img = img.resize((tw, th), Image.Resampling.BILINEAR)
    buf = io.BytesIO()
    img.save(buf, "JPEG", quality=round(QUERY_JPEG_QUALITY * 100))
    f35 = exif.read_exif(im).focal_length_35mm
    return buf.getvalue(), ({"focal_35mm": str(int(f35))} if f35 else {})


def _phone_original(query: bytes, turn: int | None) -> bytes:
    """A 12 MP-class phone original of a rendered query (4x its size, its EXIF focal
    length, stored sideways when `turn`)."""
    im = Image.open(io.BytesIO(query))
    ex = im.getexif()
    rgb = np.asarray(im.convert("RGB").resize((3200, 2400), Image.Resampling.LANCZOS))
    if turn:
        rgb = STORE[turn](rgb)
        ex[exif.ORIENTATION] = turn
    return _encode(rgb, ex.tobytes())


@pytest.mark.slow
def test_the_clients_shrunk_photo_localises_like_the_original(
    inproc_app, original_map, scene_queries, tmp_path
):
    """Through POST /localize: a phone original (EXIF focal length, one stored sideways)
    and the copy the client sends (1600 px, no EXIF, focal_35mm field) land within 2 cm of
    each other; so does a HEIC photo; without the field the copy has no focal prior."""
    from contracts import mapstore
    from contracts.storage import LocalStore

    positives = [q for q in scene_queries if q["positive"] and q["variant"] != "novel"]
    with inproc_app() as c:
        mapstore.publish(LocalStore(tmp_path / "home"), "lib", original_map.bundle_dir)

        def post(data: bytes, fields: dict, ctype: str = "image/jpeg") -> dict:
            r = c.post("/v1/maps/lib/localize", files={"image": ("q.jpg", data, ctype)},
                       data=fields)  # fmt: skip
            assert r.status_code == 200, r.text
            return r.json()

        compared = 0
        for i, q in enumerate(positives):
            original = _phone_original(q["bytes"], 6 if i == 0 else None)
            sent, fields = client_query(original)
            f35 = exif.read_exif(Image.open(io.BytesIO(q["bytes"]))).focal_length_35mm
            assert fields == {"focal_35mm": str(int(f35))}  # the render's tag, whatever it is
            assert Image.open(io.BytesIO(sent)).size == (1600, 1200)
            assert len(sent) < len(original) / 2
            a, b = post(original, {}), post(sent, fields)
            assert a["found"] == b["found"], (q["name"], a.get("reason"), b.get("reason"))
            if not a["found"]:
                continue
            compared += 1
            assert a["diagnostics"]["focal_prior"] == b["diagnostics"]["focal_prior"] == "exif_35mm"
            print(f"{q['name']}: original vs client copy {_gap(a, b) * 1000:.1f} mm")
            assert _gap(a, b) < 0.02, (q["name"], _gap(a, b))
            assert np.linalg.norm(np.array(b["position"]) - q["position"]) < 0.10
        assert compared >= len(positives) - 1
        # The field is what gives the copy its focal length.
        bare = post(client_query(_phone_original(positives[0]["bytes"], None))[0], {})
        assert bare["diagnostics"]["focal_prior"] == "none"
        # HEIC, as an iPhone sends it when the browser passes the file on as taken.
        q = positives[1]
        ex = Image.open(io.BytesIO(q["bytes"])).getexif().tobytes()
        rgb = np.asarray(Image.open(io.BytesIO(q["bytes"])).convert("RGB"))
        a, h = post(q["bytes"], {}), post(_encode(rgb, ex, "HEIF"), {}, "image/heic")
        assert a["found"] and h["found"], h.get("reason")
        assert h["diagnostics"]["focal_prior"] == "exif_35mm"
        assert _gap(a, h) < 0.02
        # A field that is not a focal length is refused, not guessed around.
        r = c.post("/v1/maps/lib/localize", files={"image": ("q.jpg", q["bytes"], "image/jpeg")},
                   data={"focal_35mm": "-3"})  # fmt: skip
        assert r.status_code == 422


def test_the_web_clients_rule_under_node(tmp_path, small_scene):
    """web/src/photo.ts itself (bundled by esbuild, run by Node): the size rule reproduced
    above, and the EXIF focal length it reads, in both byte orders."""
    import json
    import shutil
    import subprocess
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    esbuild, node = root / "web" / "node_modules" / ".bin" / "esbuild", shutil.which("node")
    if node is None or not esbuild.exists():
        pytest.skip("node or web/node_modules (npm ci in web/) is missing")
    subprocess.run([str(esbuild), str(root / "web" / "src" / "photo.ts"), "--bundle",
                    "--format=esm", f"--outfile={tmp_path / 'photo.mjs'}", "--log-level=warning"],
                   check=True)  # fmt: skip
    sizes = [(4032, 3024), (3024, 4032), (8064, 6048), (6000, 4000), (1601, 1201), (1000, 750),
             (4000, 2250), (3201, 2401), (2401, 1599)]  # fmt: skip
    le = Image.Exif()
    le.endian = "<"
    le.get_ifd(exif.EXIF_IFD)[exif.FOCAL_35MM] = 26
    files = {"scene": small_scene / "images" / "0000.jpg", "le": tmp_path / "le.jpg",
             "be": tmp_path / "be.jpg", "none": tmp_path / "none.jpg",
             "png": tmp_path / "p.png"}  # fmt: skip
    files["le"].write_bytes(_photo(64, 64, le.tobytes()))
    files["be"].write_bytes(_photo(64, 64, _tags(30, orientation=6)))
    files["none"].write_bytes(_photo(64, 64))
    files["png"].write_bytes(_photo(64, 64, fmt="PNG"))
    (tmp_path / "run.mjs").write_text(
        "import { readFileSync } from 'node:fs';\n"
        "import { fitWithin, exifFocal35mm, QUERY_MAX_SIDE, QUERY_JPEG_QUALITY } from './photo.mjs';\n"
        "const [sizes, files] = JSON.parse(process.argv[2]);\n"
        "const focal = {};\n"
        "for (const [k, p] of Object.entries(files)) focal[k] = await exifFocal35mm(new Blob([readFileSync(p)]));\n"
        "console.log(JSON.stringify({ max: QUERY_MAX_SIDE, q: QUERY_JPEG_QUALITY,\n"
        "  fit: sizes.map(([w, h]) => fitWithin(w, h)), focal }));\n"
    )
    arg = json.dumps([sizes, {k: str(p) for k, p in files.items()}])
    r = subprocess.run([node, str(tmp_path / "run.mjs"), arg], capture_output=True, text=True,
                       timeout=60, check=True)  # fmt: skip
    got = json.loads(r.stdout)
    assert (got["max"], got["q"]) == (QUERY_MAX_SIDE, QUERY_JPEG_QUALITY)
    assert [tuple(s) for s in got["fit"]] == [fit_within(w, h) for w, h in sizes]
    scene_f35 = exif.read_exif(Image.open(files["scene"])).focal_length_35mm
    assert got["focal"] == {"scene": scene_f35, "le": 26, "be": 30, "none": None, "png": None}
