"""Contributors: the resumable upload session of the API (services/api/uploads.py) and the
mobile client's contributor mode (web/src/contribute.ts).

The API tests run the gateway in this process on a local store and a real Redis (jobs are
queued on a queue no worker reads): an idempotent PUT, the listing a resumed client reads,
photos sent in parts, a bad photo refused with its reason, nothing acknowledged that is not
stored, and a commit that queues one job of the stored photos as a photo-set upload does.

The browser test (marked slow) runs the contributor flow in headless Chromium at a phone's
size against the real services (svc_stack): rendered photos fed to the capture input as
camera files, an upload cut off and the page reloaded part-way and resumed, the job's
progress, and the feedback screen. Screenshots go to tests/artifacts/contribute/.
"""

from __future__ import annotations

import io
import json
import time
from pathlib import Path

import badphotos as bp
import numpy as np
import pytest

from contracts import mapstore
from contracts.queue import JobQueue, QueueUnavailable
from contracts.settings import DEV_OPERATOR_TOKEN, DEV_UPLOAD_TOKEN
from contracts.storage import LocalStore, StorageError

UP = {"Authorization": f"Bearer {DEV_UPLOAD_TOKEN}"}
OP = {"Authorization": f"Bearer {DEV_OPERATOR_TOKEN}"}
JPEG = {**UP, "Content-Type": "image/jpeg"}


def _open(c, map_id: str = "m") -> dict:
    r = c.post(f"/v1/maps/{map_id}/uploads", headers=UP)
    assert r.status_code == 201, r.text
    return r.json()


def _put(c, session: dict, name: str, data: bytes, headers=None, **kw):
    return c.put(f"{session['upload_url']}/photos/{name}", content=data,
                 headers=JPEG if headers is None else headers, **kw)  # fmt: skip


def _store(tmp_path) -> LocalStore:
    return LocalStore(tmp_path / "home")


# --- the API: a resumable session ------------------------------------------------------


def test_a_photo_sent_again_is_a_no_op_and_the_listing_says_what_is_stored(inproc_app):
    photos = {f"{i:04d}.jpg": bp.jpeg(seed=i) for i in range(3)}
    with inproc_app() as c:
        s = _open(c)
        assert s["upload_url"] == f"/v1/maps/m/uploads/{s['upload_id']}"
        assert s["part_bytes"] > 0 and s["max_photo_bytes"] >= s["part_bytes"]
        first = _put(c, s, "0000.jpg", photos["0000.jpg"])
        assert first.status_code == 201, first.text
        assert first.json()["stored"] is True and first.json()["already"] is False
        # The same photo again (its answer was lost, the page reloaded): 200, nothing new.
        again = _put(c, s, "0000.jpg", photos["0000.jpg"])
        assert again.status_code == 200 and again.json()["already"] is True, again.text
        # Another photo under a stored name is not silently dropped.
        other = _put(c, s, "0000.jpg", photos["0001.jpg"])
        assert other.status_code == 409 and "another photo" in other.json()["detail"]
        assert _put(c, s, "0002.jpg", photos["0002.jpg"]).status_code == 201
        listing = c.get(s["upload_url"], headers=UP).json()
        assert listing["state"] == "open"
        assert listing["photos"] == ["0000.jpg", "0002.jpg"]  # a resumed client sends 0001
        assert listing["partial"] == [] and listing["refused"] == []
        assert _put(c, s, "0001.jpg", photos["0001.jpg"]).status_code == 201
        assert c.get(s["upload_url"], headers=UP).json()["photos"] == sorted(photos)


def test_a_large_photo_goes_in_parts_and_resumes_where_it_stopped(inproc_app, small_scene):
    """Bodies over INDOORNAV_MAX_BODY_BYTES are refused before they are read (the Guard):
    the session says so (`part_bytes`) and takes the photo in parts, in order; the listing
    gives the bytes received, and a part sent again is a no-op."""
    data = (small_scene / "images" / "0000.jpg").read_bytes()
    part = 40_000
    assert len(data) > 2 * part
    chunks = [(a, data[a : a + part]) for a in range(0, len(data), part)]

    def send(c, s, a, chunk):
        rng = f"bytes {a}-{a + len(chunk) - 1}/{len(data)}"
        return _put(c, s, "big.jpg", chunk, headers={**JPEG, "Content-Range": rng})

    with inproc_app(MAX_BODY_BYTES=str(part)) as c:
        s = _open(c)
        assert s["part_bytes"] == part
        assert _put(c, s, "big.jpg", data).status_code == 413  # whole: over the limit
        r = send(c, s, *chunks[0])
        assert r.status_code == 202 and r.json() == {
            "name": "big.jpg", "stored": False, "received": part, "total": len(data),
            "already": False, "warnings": [],
        }  # fmt: skip
        # A gap: refused, with where to go on from.
        gap = send(c, s, *chunks[2])
        assert gap.status_code == 409 and gap.json()["received"] == part, gap.text
        # The connection dropped here; the client asks what arrived and goes on from it.
        listing = c.get(s["upload_url"], headers=UP).json()
        assert listing["photos"] == [] and listing["partial"] == [
            {"name": "big.jpg", "received": part}
        ]
        assert send(c, s, *chunks[0]).json()["received"] == part  # sent again: no-op
        for a, chunk in chunks[1:-1]:
            assert send(c, s, a, chunk).status_code == 202
        last = send(c, s, *chunks[-1])
        assert last.status_code == 201 and last.json()["stored"] is True, last.text
        listing = c.get(s["upload_url"], headers=UP).json()
        assert listing["photos"] == ["big.jpg"] and listing["partial"] == []
        assert send(c, s, *chunks[0]).status_code == 200  # already stored
        r = c.post(f"{s['upload_url']}/commit", json={"mode": "build"}, headers=UP)
        assert r.status_code == 202, r.text


def test_a_bad_photo_is_refused_with_its_reason_and_reported_by_the_job(
    inproc_app, redis_url, tmp_path
):
    with inproc_app() as c:
        s = _open(c)
        assert _put(c, s, "0000.jpg", bp.jpeg(seed=1)).status_code == 201
        cases = {
            "c.jpg": (bp.corrupt(), JPEG, 400, "corrupt"),
            "t.jpg": (bp.truncated(), JPEG, 400, "truncated"),
            "notes.txt": (b"text", JPEG, 415, "only JPEG and PNG"),
            "gif.jpg": (bp.gif(), JPEG, 415, "not a JPEG or PNG"),
            "tiny.jpg": (bp.jpeg(8, 8), JPEG, 400, "too small"),
            "d.jpg": (bp.jpeg(), {**UP, "Content-Type": "text/plain"}, 415, "text/plain"),
            ".hidden.jpg": (bp.jpeg(), JPEG, 400, "leading '.'"),
        }
        for name, (data, headers, status, words) in cases.items():
            r = _put(c, s, name, data, headers=headers)
            assert r.status_code == status, (name, r.text)
            assert words in r.json()["detail"], (name, r.text)
        listing = c.get(s["upload_url"], headers=UP).json()
        assert listing["photos"] == ["0000.jpg"]
        refused = {r["name"]: r for r in listing["refused"]}
        assert set(refused) == set(cases)
        assert refused["c.jpg"]["status"] == 400 and "corrupt" in refused["c.jpg"]["reason"]
        # Sent again, right this time: no longer refused.
        assert _put(c, s, "t.jpg", bp.jpeg(seed=2)).status_code == 201
        r = c.post(f"{s['upload_url']}/commit", json={"mode": "build"}, headers=UP)
        assert r.status_code == 202, r.text
        answer = r.json()
        assert answer["photos"] == 2
        assert {x["name"] for x in answer["refused"]} == set(cases) - {"t.jpg"}
        job = c.get(answer["job_url"], headers=UP).json()
        assert job["state"] == "queued" and job["kind"] == "build"
    from contracts.queue import JobRecords
    from contracts.settings import Settings

    body = JobRecords.from_settings(Settings(redis_url=redis_url)).message(answer["job_id"])
    assert {x["name"] for x in body["refused"]} == set(cases) - {"t.jpg"}
    assert [k.rsplit("/", 1)[1] for k in body["photo_keys"]] == ["0000.jpg", "t.jpg"]


def test_nothing_is_acknowledged_that_is_not_stored(inproc_app, tmp_path, monkeypatch):
    """The store fails as the photo is written: 503, not listed; a part likewise. The same
    photo sent again once the store is back is stored."""
    real = LocalStore.put_bytes
    down = {"on": True}

    def flaky(self, key, data):
        if down["on"] and "/uploads/" in key and ("/photos/" in key or "/parts/" in key):
            raise StorageError("disk on fire")
        return real(self, key, data)

    monkeypatch.setattr(LocalStore, "put_bytes", flaky)
    data = bp.jpeg(640, 480, seed=3)
    with inproc_app(MAX_BODY_BYTES="20000") as c:
        s = _open(c)
        small = bp.jpeg(64, 48, seed=4)
        r = _put(c, s, "a.jpg", small)
        assert r.status_code == 503 and "Retry-After" in r.headers, r.text
        rng = f"bytes 0-19999/{len(data)}"
        r = _put(c, s, "b.jpg", data[:20000], headers={**JPEG, "Content-Range": rng})
        assert r.status_code == 503, r.text
        listing = c.get(s["upload_url"], headers=UP).json()
        assert listing["photos"] == [] and listing["partial"] == []
        # Nothing stored: a commit queues nothing.
        r = c.post(f"{s['upload_url']}/commit", json={"mode": "build"}, headers=UP)
        assert r.status_code == 400 and "nothing was queued" in r.json()["detail"]
        down["on"] = False
        assert _put(c, s, "a.jpg", small).status_code == 201
        assert c.get(s["upload_url"], headers=UP).json()["photos"] == ["a.jpg"]


def test_commit_queues_one_job_of_the_stored_photos(inproc_app, tmp_path, monkeypatch):
    photos = {f"{i:04d}.jpg": bp.jpeg(seed=i) for i in range(4)}
    store = _store(tmp_path)
    with inproc_app() as c:
        # Who may: the upload token (contributor); the public, nobody else.
        assert c.post("/v1/maps/q1/uploads").status_code == 401
        assert c.post("/v1/maps/q1/uploads", headers={"X-API-Key": "nope"}).status_code == 401
        s = _open(c, "q1")
        assert c.get(s["upload_url"]).status_code == 401
        assert c.put(f"{s['upload_url']}/photos/x.jpg", content=b"x").status_code == 401
        assert c.get("/v1/maps/q1/uploads/" + "0" * 32, headers=UP).status_code == 404
        assert c.get("/v1/maps/q1/uploads/not-an-id", headers=UP).status_code == 404
        # An empty session commits nothing; a grow needs a published map.
        r = c.post(f"{s['upload_url']}/commit", json={"mode": "build"}, headers=UP)
        assert r.status_code == 400, r.text
        for name in reversed(photos):  # sent in any order: the set is in name order
            assert _put(c, s, name, photos[name]).status_code == 201
        for mode in ("grow", "refresh"):
            r = c.post(f"{s['upload_url']}/commit", json={"mode": mode}, headers=UP)
            assert r.status_code == 409 and f"no published version to {mode}" in r.json()["detail"]
        bad_gcp = {"mode": "build", "gcp": "name,x\n"}
        r = c.post(f"{s['upload_url']}/commit", json=bad_gcp, headers=UP)
        assert r.status_code == 400 and "image,x,y,z" in r.json()["detail"]

        # The queue is down once: 503, nothing queued, the commit can be made again.
        real_submit = JobQueue.submit

        def down(self, *a, **kw):
            raise QueueUnavailable("redis is down")

        monkeypatch.setattr(JobQueue, "submit", down)
        r = c.post(f"{s['upload_url']}/commit", json={"mode": "build"}, headers=UP)
        assert r.status_code == 503 and "nothing was queued" in r.json()["detail"]
        assert mapstore.photo_keys(store, "q1") == []  # the photo set was taken back
        assert c.get(s["upload_url"], headers=UP).json()["state"] == "open"
        monkeypatch.setattr(JobQueue, "submit", real_submit)

        gcp = "image,x,y,z\n0000.jpg,1,1.5,2\n"
        r = c.post(f"{s['upload_url']}/commit", json={"mode": "build", "gcp": gcp}, headers=UP)
        assert r.status_code == 202, r.text
        answer = r.json()
        assert answer["upload_id"] == s["upload_id"] and answer["photos"] == 4
        assert answer["job_url"] == f"/v1/jobs/{answer['job_id']}"
        # Committed again (its answer was lost): the same job, no second one.
        again = c.post(f"{s['upload_url']}/commit", json={"mode": "build"}, headers=UP)
        assert again.status_code == 202 and again.json() == answer
        job = c.get(answer["job_url"], headers=UP).json()
        assert job["state"] == "queued" and job["kind"] == "build" and job["map_id"] == "q1"
        jobs = c.get("/v1/jobs?map=q1", headers=OP).json()["jobs"]
        assert [j["job_id"] for j in jobs] == [answer["job_id"]]
        # The photo set as a photo-set upload stores it, byte for byte, with its manifest.
        keys = mapstore.photo_keys(store, "q1")
        assert [k.rsplit("/", 1)[1] for k in keys] == sorted(photos)
        assert {mapstore.photoset_of(k) for k in keys} == {answer["photoset_id"]}
        for k in keys:
            assert store.get_bytes(k) == photos[k.rsplit("/", 1)[1]]
        manifest = json.loads(
            store.get_bytes(mapstore.Keys("q1").photoset(answer["photoset_id"], "manifest.json"))
        )
        assert manifest["job_id"] == answer["job_id"] and manifest["photo_keys"] == keys
        assert store.get_bytes(manifest["gcp_key"]).decode() == gcp
        # The staged copies are gone; the session says it was committed, and to which job.
        uk = mapstore.UploadKeys("q1", s["upload_id"])
        assert list(store.list(uk.photos)) == []
        listing = c.get(s["upload_url"], headers=UP).json()
        assert listing["state"] == "committed" and listing["job_id"] == answer["job_id"]
        assert listing["photos"] == sorted(photos)
        # No more photos into a committed session; its feedback waits for the job.
        r = _put(c, s, "0009.jpg", bp.jpeg(seed=9))
        assert r.status_code == 409 and "committed" in r.json()["detail"]
        r = c.get(f"{s['upload_url']}/feedback", headers=UP)
        assert r.status_code == 409 and "queued" in r.json()["detail"]
        # The map's statistics count the photo set once; the session is no photo set.
        m = c.get("/v1/maps/q1", headers=UP).json()
        assert m["photos_uploaded"] == 4 and m["photosets"] == [answer["photoset_id"]]


def test_a_commit_that_died_after_queueing_is_finished_by_the_next(inproc_app, tmp_path):
    """A claim whose job is queued (its committer died before recording it): the next
    commit answers that job instead of queueing a second; a fresh claim with no job
    makes it wait (409, Retry-After)."""
    store = _store(tmp_path)
    with inproc_app() as c:
        s = _open(c, "q2")
        assert _put(c, s, "0000.jpg", bp.jpeg(seed=1)).status_code == 201
        claim = {"state": "committing", "job_id": "f" * 32, "at": time.time(), "mode": "build"}
        assert mapstore.put_upload_commit(store, "q2", s["upload_id"], claim, None)
        r = c.post(f"{s['upload_url']}/commit", json={"mode": "build"}, headers=UP)
        assert r.status_code == 409 and r.headers["Retry-After"] == "5", r.text
        # The claim is old: taken over, with its job id.
        rec, tag = mapstore.upload_commit(store, "q2", s["upload_id"])
        old = {**rec, "at": time.time() - 3600}
        assert mapstore.put_upload_commit(store, "q2", s["upload_id"], old, tag)
        r = c.post(f"{s['upload_url']}/commit", json={"mode": "build"}, headers=UP)
        assert r.status_code == 202 and r.json()["job_id"] == "f" * 32, r.text
        # Now as if that committer died after queueing: the record says "committing".
        rec, tag = mapstore.upload_commit(store, "q2", s["upload_id"])
        answer = rec["answer"]
        dying = {"state": "committing", "job_id": rec["job_id"], "at": time.time(), "mode": "build"}
        assert mapstore.put_upload_commit(store, "q2", s["upload_id"], dying, tag)
        r = c.post(f"{s['upload_url']}/commit", json={"mode": "build"}, headers=UP)
        assert r.status_code == 202, r.text
        assert r.json()["job_id"] == answer["job_id"] and r.json()["photos"] == 1
        assert c.get(s["upload_url"], headers=UP).json()["state"] == "committed"
        assert len(c.get("/v1/jobs?map=q2", headers=OP).json()["jobs"]) == 1


# --- the feedback's reasoning, on a made-up map ----------------------------------------


def test_feedback_finds_thin_areas_and_places_photos_that_did_not_join():
    from shapely.geometry import Point, box, mapping

    from services.api import uploads

    # A 10 m x 6 m room photographed on a loop 1.5 m from the walls, looking ahead; the
    # right half of the loop's far side was never walked.
    loop = [(x, 1.5, 0.0) for x in np.arange(1.5, 8.6, 0.7)] + [
        (8.5, 1.5 + z, 90.0) for z in np.arange(0.7, 3.1, 0.7)
    ] + [(x, 4.5, 180.0) for x in np.arange(4.0, 1.4, -0.7)]  # fmt: skip
    names = [f"{i:04d}.jpg" for i in range(len(loop))]
    room = box(0, 0, 10, 6)
    cov = {
        "names": names,
        "centres": np.array([[x, 1.5, z] for x, z, _ in loop]),
        "headings": np.array([h for _, _, h in loop]),
        "plan": {
            "boundary": [mapping(room)["coordinates"]],
            "walkable": [],
            "obstacle": [],
            "unknown": [],
        },  # fmt: skip
        "walkable": room.buffer(-0.3),
        "unknown_m2": 3.0,
    }
    picture, spots = uploads._thin_areas(cov)
    assert picture["cell_m"] == 0.5 and len(picture["values"]) == 12
    assert len(picture["values"][0]) == 20 and picture["values"][0][0] == -1  # off the floor
    # Looking one way only: seen from one or two directions nearly everywhere.
    assert picture["median_directions"] <= 2 and picture["thin_share"] > 0.5
    # The first spot: the unwalked right half of the far side, no photo nearby.
    assert spots[0]["never"] and spots[0]["x"] > 5 and spots[0]["z"] > 3.5, spots
    assert 1 < len(spots) <= 4
    for i, a in enumerate(spots):
        assert room.buffer(-0.3).contains(Point(a["x"], a["z"]))
        for b in spots[:i]:
            assert np.hypot(a["x"] - b["x"], a["z"] - b["z"]) >= 2.0

    # This upload's photos: 3 in the middle did not join; they lie between their
    # neighbours in capture order.
    mine = names[5:12]
    joined = set(mine) - {names[7], names[8], names[9]}
    cams = {n: (c[0], c[2]) for n, c in zip(names, cov["centres"], strict=True) if n in joined}
    runs = uploads._not_joined_runs(mine, joined, cams)
    assert len(runs) == 1 and runs[0]["count"] == 3 and runs[0]["first"] == names[7]
    mid = (np.array(cams[names[6]]) + np.array(cams[names[10]])) / 2
    assert np.allclose([runs[0]["x"], runs[0]["z"]], mid, atol=0.01)
    thin = (runs + spots)[:4]
    for i, a in enumerate(thin, 1):
        a["marker"] = i
    advice = uploads._advice(thin, runs, picture, cov["unknown_m2"], len(joined))
    assert "Marker 1: 3 photos" in advice[0] and "did not join" in advice[0]
    assert "Marker 2: no photo was taken near here" in advice[1]
    assert any("walk the loop the other way" in t for t in advice)
    assert any("hatched area" in t for t in advice)
    assert uploads._advice([], [], None, 0.0, 5) == [
        "The map is well covered around your photos: nothing more is needed here."
    ]


# --- the contributor flow in a phone's browser -----------------------------------------

CHROMIUM = "/usr/bin/chromium"
FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--no-first-run",
]  # fmt: skip
SHOTS = Path(__file__).parent / "artifacts" / "contribute"
WEB_DIST = Path(__file__).resolve().parents[1] / "web" / "dist"
PHONE = {"width": 360, "height": 740}
CONTRIB_MAP = "contrib"


# Every visible control and its accessible name (as tests/test_mobile.py checks them).
_NAMES_JS = """() => [...document.querySelectorAll('button, input, select, [tabindex="0"]')]
  .filter(el => !el.closest('[hidden]'))
  .map(el => ({id: el.id, name: (el.getAttribute('aria-label') || (el.labels && [...el.labels]
      .map(l => l.textContent).join(' ')) || el.textContent || '').trim()}))"""


@pytest.fixture(scope="module")
def contrib_browser():
    sync_api = pytest.importorskip("playwright.sync_api")
    if not Path(CHROMIUM).exists():
        pytest.skip("Debian's chromium is not installed")
    if not (WEB_DIST / "index.html").exists():
        pytest.fail("web/dist is not built: run scripts/setup.sh (npm ci && npm run build in web/)")
    SHOTS.mkdir(parents=True, exist_ok=True)
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        yield b
        b.close()


@pytest.fixture(scope="module")
def contrib_map(svc_stack, svc_built_map, tmp_path_factory) -> str:
    """The small scene's map published again as its own map, for a contributor to grow
    (the session's other tests keep theirs as it was)."""
    store = svc_stack.store()
    base = mapstore.fetch(store, svc_built_map["map_id"], None, tmp_path_factory.mktemp("c") / "b")
    mapstore.publish(store, CONTRIB_MAP, base, expected=None)
    return CONTRIB_MAP


def _darker(data: bytes, k: float = 0.15) -> bytes:
    from PIL import Image

    im = Image.open(io.BytesIO(data)).convert("RGB").point(lambda v: int(v * k))
    buf = io.BytesIO()
    im.save(buf, "JPEG", quality=90)
    return buf.getvalue()


def _files(items: list[tuple[str, bytes]]) -> list[dict]:
    return [{"name": n, "mimeType": "image/jpeg", "buffer": b} for n, b in items]


@pytest.mark.slow
def test_contributor_captures_uploads_through_a_cut_and_a_reload_and_sees_feedback(
    contrib_browser, svc_stack, contrib_map, small_scene
):
    base, m = svc_stack.base_url, contrib_map
    token = svc_stack.upload_headers["Authorization"].split()[1]
    walk = sorted((small_scene / "images").glob("*.jpg"))
    q = small_scene / "queries"
    ctx = contrib_browser.new_context(viewport=PHONE, device_scale_factor=2, is_mobile=True,
                                      has_touch=True)  # fmt: skip
    page = ctx.new_page()
    page.set_default_timeout(60_000)
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    shot = lambda name: page.screenshot(path=SHOTS / f"{name}.png", full_page=True)  # noqa: E731

    page.goto(f"{base}/app/?map={m}&contribute#token={token}")
    page.wait_for_selector("#screen-contribute:not([hidden])")
    assert page.evaluate("() => navigator.serviceWorker.ready.then(r => !!r.active)")
    # The map is published: the photos are added to it.
    page.wait_for_function(
        "() => /has a map/.test(document.getElementById('c-mode-note').textContent)"
    )
    assert page.is_checked("input[name='c-mode'][value='grow']")
    assert page.is_hidden("#c-token-field")  # the token came with the link
    shot("01_start")
    page.click("#c-start")
    page.wait_for_selector("#screen-capture:not([hidden])")
    assert "Loop one way" in page.inner_text("#h-capture")

    # Step 1: photos of the loop, fed to the camera input as the phone's camera gives them.
    loop1 = [(f"IMG_{i:04d}.jpg", walk[i].read_bytes()) for i in range(10, 24)]
    page.set_input_files("#c-photos", files=_files(loop1))
    page.wait_for_function(
        f"() => document.getElementById('c-count').dataset.total === '{len(loop1)}'"
    )
    assert page.get_attribute("#c-phases li:nth-child(1)", "data-count") == str(len(loop1))
    assert page.is_hidden("#c-hints"), page.inner_text("#c-hints")  # a good walk: no hints
    shot("02_capture_loop")
    # Then a dark photo, a blurred one, a jump (too far a turn) and a file that is no photo.
    odd = [
        ("IMG_0100.jpg", _darker(walk[24].read_bytes())),
        ("IMG_0101.jpg", (q / "q007_blur.jpg").read_bytes()),
        ("IMG_0102.jpg", walk[40].read_bytes()),
        ("IMG_0103.jpg", b"\xff\xd8\xff\xe0 not really a photo"),
    ]
    page.set_input_files("#c-photos", files=_files(odd))
    n1 = len(loop1) + len(odd)
    page.wait_for_function(f"() => document.getElementById('c-count').dataset.total === '{n1}'")
    hints = set((page.get_attribute("#c-hints", "data-hints") or "").split())
    assert {"dark", "blurred", "turn", "unreadable"} <= hints, page.inner_text("#c-hints")
    text = page.inner_text("#c-hints")
    assert "Too dark" in text and "Blurred" in text and "Turn more slowly" in text
    assert "flagged" in page.inner_text("#c-count")
    shot("03_capture_hints")
    assert [c for c in page.evaluate(_NAMES_JS) if not c["name"]] == []  # every control named

    # Step 2: back the other way (the same loop walked backwards here), and an outside photo.
    page.click("#c-next")
    page.wait_for_function(
        "() => /Back the other way/.test(document.getElementById('h-capture').textContent)"
    )
    loop2 = [
        (f"IMG_{200 + k:04d}.jpg", walk[i].read_bytes()) for k, i in enumerate(range(45, 29, -1))
    ]
    loop2.append(("IMG_0300.jpg", (q / "q015_outside.jpg").read_bytes()))
    page.set_input_files("#c-photos", files=_files(loop2))
    total = n1 + len(loop2)
    page.wait_for_function(f"() => document.getElementById('c-count').dataset.total === '{total}'")
    assert page.get_attribute("#c-phases li:nth-child(2)", "data-count") == str(len(loop2))
    shot("04_capture_back")

    # Upload, with the connection cut after a few photos.
    puts: list[tuple[str, int]] = []
    page.on("response", lambda r: puts.append((r.url.rsplit("/", 1)[1], r.status))
            if r.request.method == "PUT" else None)  # fmt: skip
    passed = {"n": 0}

    def cut(route):
        if passed["n"] < 6:
            passed["n"] += 1
            route.continue_()
        else:
            route.abort("internetdisconnected")

    page.route("**/uploads/*/photos/*", cut)
    page.click("#c-upload")
    page.wait_for_selector("#u-problem:not([hidden])", timeout=60_000)
    assert "6 of" in page.inner_text("#u-problem"), page.inner_text("#u-problem")
    assert page.get_attribute("#u-text", "data-stored") == "6"
    shot("05_upload_cut")

    # The phone goes offline and the page is opened again meanwhile: the app shell comes
    # from the service worker's cache, the photos and the session from IndexedDB.
    ctx.set_offline(True)
    page.reload()
    page.wait_for_selector("#screen-upload:not([hidden])")
    page.wait_for_selector("#u-problem:not([hidden])", timeout=60_000)
    assert "You are offline" in page.inner_text("#u-problem-text")
    assert page.get_attribute("#u-text", "data-stored") == "6"
    assert page.get_attribute("#u-text", "data-total") == str(total)
    shot("06_upload_reloaded_offline")
    # The connection is back: the upload goes on by itself (the browser's "online").
    page.unroute("**/uploads/*/photos/*")
    ctx.set_offline(False)

    # The rest goes up (only the rest), the job is queued and its progress shown.
    page.wait_for_selector("#u-job:not([hidden])", timeout=120_000)
    page.wait_for_function("() => document.getElementById('j-text').dataset.state === 'running'",
                           timeout=300_000)  # fmt: skip
    page.wait_for_function("() => document.getElementById('j-progress').value > 0.05",
                           timeout=300_000)  # fmt: skip
    shot("07_job_progress")
    stored_answers = [n for n, s in puts if s in (200, 201)]
    assert len(stored_answers) == len(set(stored_answers)), puts  # none sent twice
    assert not [n for n, s in puts if s == 200], puts  # never a photo the server had

    # The feedback.
    page.wait_for_selector("#screen-feedback:not([hidden])", timeout=900_000)
    page.wait_for_function("() => document.getElementById('f-coverage').dataset.drawn")
    summary = page.get_attribute("#f-summary", "data-state"), page.inner_text("#f-summary")
    assert summary[0] == "succeeded", summary
    joined = int(page.get_attribute("#f-summary", "data-joined"))
    sent = int(page.get_attribute("#f-summary", "data-sent"))
    assert sent == total and joined >= len(loop1) + len(loop2) - 4, summary
    drawn = page.get_attribute("#f-coverage", "data-drawn")
    assert "cameras" in drawn and "markers" in drawn, drawn
    assert int(page.get_attribute("#f-coverage", "data-mine")) == joined
    missing = page.inner_text("#f-missing")
    assert "refused when uploaded" in missing, missing  # the file that was no photo
    assert page.locator("#f-next li").count() >= 1
    assert "Marker 1" in page.inner_text("#f-next")
    assert [c for c in page.evaluate(_NAMES_JS) if not c["name"]] == []
    page.locator("#f-coverage").screenshot(path=SHOTS / "08_feedback_coverage.png")
    shot("08_feedback")
    assert errors == []

    # Finish: nothing of the photos is left on the phone.
    page.click("#f-done")
    page.wait_for_selector("#screen-contribute:not([hidden])")
    left = page.evaluate(
        """() => new Promise((ok, fail) => { const r = indexedDB.open('indoornav-contribute');
             r.onsuccess = () => { const tx = r.result.transaction(['runs', 'photos']);
               const a = tx.objectStore('runs').count(), b = tx.objectStore('photos').count();
               tx.oncomplete = () => ok([a.result, b.result]); }; r.onerror = fail; })"""
    )
    assert left == [0, 0]
    shot("09_finished")
    ctx.close()
