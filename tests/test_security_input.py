"""Bad input, case by case (issue 9): each gets a clear 4xx with a message, never a 500,
and nothing else of the set is lost. The gateway runs in this process on a local store
and a real Redis (jobs are queued on a queue no worker reads); the workers' own check of
photos from the store runs through workers.handlers on the same Redis."""

from __future__ import annotations

import json

import badphotos as bp
import pytest
import redis

from contracts.queue import JobRecords
from contracts.settings import DEV_OPERATOR_TOKEN, DEV_UPLOAD_TOKEN
from contracts.storage import LocalStore
from workers import handlers

UP = {"Authorization": f"Bearer {DEV_UPLOAD_TOKEN}"}
OP = {"Authorization": f"Bearer {DEV_OPERATOR_TOKEN}"}


def _files(*photos, ctype="image/jpeg"):
    return [("photos", (name, data, ctype)) for name, data in photos]


def _upload(c, files, map_id="m", headers=UP, **kw):
    return c.post(f"/v1/maps/{map_id}/photosets", files=files, data={"mode": "build"},
                  headers=headers, **kw)  # fmt: skip


def _stored(tmp_path, map_id="m") -> list[str]:
    return sorted(p.name for p in (tmp_path / "home" / "maps" / map_id / "photos").rglob("*.*"))


BAD = {
    # name: (file name, bytes, part content type, status, words in the reason)
    "non-image": (
        "notes.jpg",
        b"just some text, not a photo",
        "image/jpeg",
        415,
        "not a JPEG or PNG",
    ),
    "non-image name": ("notes.txt", b"text", "text/plain", 415, "only JPEG and PNG"),
    "truncated": ("t.jpg", bp.truncated(), "image/jpeg", 400, "truncated"),
    "corrupt": ("c.jpg", bp.corrupt(), "image/jpeg", 400, "corrupt"),
    "0 bytes": ("z.jpg", b"", "image/jpeg", 400, "empty"),
    "bomb": ("bomb.png", bp.png_bomb(), "image/png", 413, "over the limit"),
    "bomb header": ("big.png", bp.png_header_only(100_000, 100_000), "image/png", 413, "pixels"),
    "wrong type": ("gif.jpg", bp.gif(), "image/jpeg", 415, "not a JPEG or PNG"),
    "jpeg named png": ("x.png", bp.jpeg(), "image/png", 415, "content is JPEG"),
    "declared text": ("d.jpg", bp.jpeg(), "text/plain", 415, "sent as 'text/plain'"),
    "traversal": ("../../etc/passwd.jpg", bp.jpeg(), "image/jpeg", 400, "plain file name"),
    "windows traversal": ("..\\..\\boot.jpg", bp.jpeg(), "image/jpeg", 400, "plain file name"),
    "absolute": ("/etc/x.jpg", bp.jpeg(), "image/jpeg", 400, "plain file name"),
    "dot file": (".hidden.jpg", bp.jpeg(), "image/jpeg", 400, "leading '.'"),
    # U+202E turns "gpj.exe" around on screen: a format character, refused like controls.
    "control chars": ("photo\u202egpj.exe.jpg", bp.jpeg(), "image/jpeg", 400, "printable"),
    "tiny": ("tiny.jpg", bp.jpeg(8, 8), "image/jpeg", 400, "too small"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_a_bad_photo_alone_is_a_clear_4xx_and_nothing_is_stored(inproc_app, tmp_path, case):
    name, data, ctype, status, words = BAD[case]
    with inproc_app() as c:
        r = _upload(c, [("photos", (name, data, ctype))])
    assert r.status_code == status, r.text
    assert words in r.json()["detail"] and "nothing was stored" in r.json()["detail"]
    assert _stored(tmp_path) == []


def test_a_bad_photo_costs_only_itself(inproc_app, tmp_path):
    """Every bad photo at once among good ones: each refused with its status and reason,
    the good ones stored and queued, nothing written outside the photo set's folder."""
    good = [(f"{i:04d}.jpg", bp.jpeg(seed=i)) for i in range(3)]
    bad = [(n, d, t) for n, d, t, _, _ in BAD.values()]
    files = _files(*good) + [("photos", x) for x in bad]
    with inproc_app() as c:
        r = _upload(c, files)
        assert r.status_code == 202, r.text
        body = r.json()
        job = c.get(body["job_url"], headers=UP).json()
    assert body["photos"] == 3
    refused = {x["name"]: x for x in body["refused"]}
    assert len(refused) == len(BAD)
    for name, _, _, status, words in BAD.values():
        shown = name.encode("unicode_escape").decode("ascii")
        assert refused[shown]["status"] == status and words in refused[shown]["reason"], shown
    assert _stored(tmp_path) == ["0000.jpg", "0001.jpg", "0002.jpg"]
    # Every file the upload wrote is below maps/m/: no name reached a path.
    home = tmp_path / "home"
    written = [p.relative_to(home).as_posix() for p in home.rglob("*") if p.is_file()]
    assert written and all(w.startswith("maps/m/") for w in written), written
    assert (
        not (tmp_path / "etc").exists() and not (home.parent.parent / "etc" / "passwd.jpg").exists()
    )
    assert job["state"] == "queued"
    manifest = json.loads(
        (home / "maps" / "m" / "photosets" / body["photoset_id"] / "manifest.json").read_text()
    )
    assert len(manifest["refused"]) == len(BAD)  # the job will report them


def test_garbage_exif_is_no_reason_to_refuse_a_photo(inproc_app, tmp_path):
    """A broken or absurd EXIF block: the pixels are fine, so the photo is taken, with
    a warning; the pipeline ignores what it cannot read there."""
    with inproc_app() as c:
        r = _upload(c, _files(("g.jpg", bp.garbage_exif(1)), ("a.jpg", bp.absurd_exif())))
    assert r.status_code == 202, r.text
    assert r.json()["refused"] == []
    assert any("a.jpg: EXIF 35 mm focal length 65535" in w for w in r.json()["warnings"])
    assert _stored(tmp_path) == ["a.jpg", "g.jpg"]


def test_oversized_uploads_are_413_before_they_are_read(inproc_app, tmp_path):
    with inproc_app(MAX_UPLOAD_BYTES=str(300_000), MAX_PHOTO_BYTES=str(60_000)) as c:
        big = [(f"{i}.jpg", bp.jpeg(320, 240, i, quality=95)) for i in range(12)]
        r = _upload(c, _files(*big))
        assert r.status_code == 413 and "over the limit of 300000 bytes" in r.json()["detail"]
        # Without a Content-Length (chunked), the count stops at the limit too.
        body = b"".join(d for _, d in big)

        def chunks():
            boundary = b"--xyz"
            for name, data in big:
                yield (boundary + b'\r\nContent-Disposition: form-data; name="photos"; '
                       b'filename="' + name.encode() + b'"\r\nContent-Type: image/jpeg\r\n\r\n')  # fmt: skip
                yield data + b"\r\n"
            yield boundary + b"--\r\n"

        r = c.post("/v1/maps/m/photosets", content=chunks(), headers={
            **UP, "Content-Type": "multipart/form-data; boundary=xyz"})  # fmt: skip
        assert len(body) > 300_000
        assert r.status_code == 413 and "300000" in r.json()["detail"], r.text
        # One photo over the per-photo limit is refused alone.
        r = _upload(
            c, _files(("big.jpg", bp.jpeg(640, 480, quality=95)), ("ok.jpg", bp.jpeg(64, 48)))
        )
        assert r.status_code == 202, r.text
        assert [(x["name"], x["status"]) for x in r.json()["refused"]] == [("big.jpg", 413)]
        # Query photos and JSON bodies have their own limits.
        r = c.post(
            "/v1/maps/m/localize", files={"image": ("q.jpg", b"\xff" * 30_000_000, "image/jpeg")}
        )
        assert r.status_code == 413 and "limit" in r.json()["detail"]
        r = c.post(
            "/v1/maps/m/route",
            content=b"[" * 2_000_000,
            headers={"Content-Type": "application/json"},
        )
        assert r.status_code == 413
    assert _stored(tmp_path) == ["ok.jpg"]


def test_wrong_content_types(inproc_app):
    with inproc_app() as c:
        r = c.post("/v1/maps/m/photosets", json={"photos": []}, headers=UP)
        assert r.status_code == 415 and "multipart/form-data" in r.json()["detail"]
        r = c.post("/v1/maps/m/localize", content=bp.jpeg(), headers={"Content-Type": "image/jpeg"})
        assert r.status_code == 415 and "multipart/form-data" in r.json()["detail"]
        r = c.post("/v1/maps/m/route", content=b"from=a&to=b",
                   headers={"Content-Type": "application/x-www-form-urlencoded"})  # fmt: skip
        assert r.status_code == 415 and "application/json" in r.json()["detail"]
        r = c.post("/v1/maps/m/pois", content=b"{}", headers={**OP, "Content-Type": "text/plain"})
        assert r.status_code == 415
        r = c.post("/v1/maps/m/localize", files={"image": ("q.gif", bp.gif(), "image/gif")})
        assert r.status_code == 415 and "image/jpeg" in r.json()["detail"]


@pytest.mark.parametrize("case", ["non-image", "truncated", "0 bytes", "bomb", "bomb header",
                                  "wrong type", "declared text"])  # fmt: skip
def test_localize_refuses_bad_photos_before_decoding(inproc_app, case):
    name, data, ctype, status, words = BAD[case]
    if case == "truncated":
        # The header is whole: the localiser's decoder finds the truncation (tested
        # against a real map in tests/test_reliability_fuzz.py); here the map is unknown.
        status, words = 404, "no published version"
    with inproc_app() as c:
        r = c.post("/v1/maps/nowhere/localize", files={"image": (name, data, ctype)})
    assert r.status_code == status, r.text
    assert words in r.json()["detail"]


@pytest.mark.parametrize("body,words", [
    (b'{"from": {"position": [NaN, 0, 1]}, "to": {"poi": "x"}}', "finite number"),
    (b'{"from": {"position": [Infinity, 0, 1]}, "to": {"poi": "x"}}', "finite number"),
    (b'{"from": {"position": [1e308, 0, 1]}, "to": {"poi": "x"}}', "less than or equal to 1000000"),
    (b'{"from": {"position": [2e6, 0, 1]}, "to": {"poi": "x"}}', "less than or equal"),
    (b'{"from": {"position": [1, 0, 1]}, "to": {"poi": "x"}, "heading_deg": NaN}', "finite"),
    (b'{"from": {"position": [1, 0]}, "to": {"poi": "x"}}', "Field required"),
    (b'{"from": {"position": ["a", 0, 1]}, "to": {"poi": "x"}}', "valid number"),
    (b'{"from": {"position": [1, 0, 1]}}', "Field required"),
    (b'{"from": ', "JSON decode error"),
    (b'[1, 2, 3]', "valid dictionary"),
    (b'{"from": {"poi": ""}, "to": {"poi": "x"}}', "at least 1 character"),
])  # fmt: skip
def test_malformed_json_and_coordinates(inproc_app, body, words):
    with inproc_app() as c:
        r = c.post("/v1/maps/m/route", content=body, headers={"Content-Type": "application/json"})
        assert r.status_code == 422, r.text
        assert words in r.text
        # The same checks guard an operator's POIs.
        poi = b'{"id": "p", "name": "P", "position": [NaN, 0, 0]}'
        r = c.post(
            "/v1/maps/m/pois", content=poi, headers={**OP, "Content-Type": "application/json"}
        )
        assert r.status_code == 422 and "finite number" in r.text


def test_unknown_and_invalid_ids(inproc_app):
    with inproc_app() as c:
        for method, url, hdr in [
            ("GET", "/v1/jobs/0123456789abcdef0123456789abcdef", UP),
            ("GET", "/v1/jobs/..%2F..%2Fetc", UP),
            ("POST", "/v1/jobs/nope/cancel", OP),
            ("POST", "/v1/jobs/nope/retry", OP),
            ("GET", "/v1/maps/nope", OP),
            ("DELETE", "/v1/maps/nope", OP),
            ("GET", "/v1/maps/nope/floorplan.geojson", {}),
            ("GET", "/v1/maps/nope/images/0123-0", {}),
            ("GET", "/v1/maps/nope/minimaps/0123", {}),
        ]:
            r = c.request(method, url, headers=hdr)
            assert r.status_code == 404, (url, r.text)
            assert r.json()["detail"], url
        r = c.post(
            "/v1/maps/nope/route", json={"from": {"position": [0, 0, 0]}, "to": {"poi": "x"}}
        )
        assert r.status_code == 404 and "nope" in r.json()["detail"]
        for bad in ["..", "a..b", "-x", "a" * 65, "a%20b", "%00"]:
            r = c.get(f"/v1/maps/{bad}", headers=OP)
            assert r.status_code in (400, 404), (bad, r.text)
            if r.status_code == 400:
                assert "invalid map id" in r.json()["detail"]
            r = _upload(c, _files(("a.jpg", bp.jpeg())), map_id=bad)
            assert r.status_code in (400, 404), (bad, r.text)
        r = _upload(c, _files(("a.jpg", bp.jpeg())), map_id="a..b")
        assert r.status_code == 400 and "invalid map id" in r.json()["detail"]


def test_gcp_files_are_checked(inproc_app, tmp_path):
    ok = _files(("a.jpg", bp.jpeg()))
    with inproc_app() as c:
        for gcp, words in [
            (b"image,x,y,z\na.jpg,nan,0,1\n", "line 2"),
            (b"image,x,y,z\na.jpg,inf,0,1\n", "line 2"),
            (b"\xff\xfe garbage", "UTF-8"),
            (b"image,x,y\n", "image,x,y,z"),
            (b"image,x,y,z\n" + b"a.jpg,1,2,3\n" * 200_000, "over the limit"),
        ]:
            r = _upload(c, ok + [("gcp", ("gcp.csv", gcp, "text/csv"))])
            assert r.status_code in (400, 413) and words in r.json()["detail"], r.text
    assert _stored(tmp_path) == []


def test_the_worker_skips_what_the_upload_would_refuse(redis_url, tmp_path):
    """Photos that reach the store some other way (damaged there, or from before the
    checks): the worker's download step skips each with its reason, decodes no bomb,
    and keeps the good ones."""
    store = LocalStore(tmp_path / "store")
    photos = {"good.jpg": bp.jpeg(seed=3), "bomb.png": bp.png_bomb(), "t.jpg": bp.truncated(),
              "z.jpg": b"", "text.jpg": b"hello", "exif.jpg": bp.garbage_exif(2)}  # fmt: skip
    keys = []
    for name, data in photos.items():
        keys.append(f"maps/w/photos/s/{name}")
        store.put_bytes(keys[-1], data)
    records = JobRecords(redis.Redis.from_url(redis_url, decode_responses=True))
    job = records.create("build", "w")
    ctx = handlers.JobContext(records=records, job_id=job.job_id)
    good, skipped = handlers.fetch_photos(store, keys, tmp_path / "dl", ctx, 0.0, 0.1)
    assert sorted(p.name for p in good) == ["exif.jpg", "good.jpg"]
    why = {s["name"]: s["reason"] for s in skipped}
    assert "over the limit of 60000000 pixels" in why["bomb.png"]
    assert "truncated" in why["t.jpg"] and "empty" in why["z.jpg"]
    assert "not a JPEG or PNG" in why["text.jpg"]
    log = records.get(job.job_id).log
    assert sum(line.split(" ", 1)[1].startswith("skipped ") for line in log) == 4, log
