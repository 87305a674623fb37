"""The HTTP API on a real stack (Redis, S3 server, Celery worker, uvicorn): bad input gets
a clear 4xx, photos are stored before the 202, a failed job says why. The `api` client
is an operator's (the operator token); access itself: tests/test_security_access.py."""

from __future__ import annotations

import io

import httpx
import pytest
from PIL import Image

from contracts.storage import S3Store


def _jpeg(seed: int = 0) -> bytes:
    im = Image.effect_noise((64, 48), 40 + seed).convert("RGB")
    buf = io.BytesIO()
    im.save(buf, "JPEG")
    return buf.getvalue()


@pytest.fixture(scope="module")
def api(svc_stack):
    with httpx.Client(
        base_url=svc_stack.base_url, timeout=60, headers=svc_stack.operator_headers
    ) as c:
        yield c


def _store(svc_stack) -> S3Store:
    return svc_stack.store()


def test_upload_refuses_bad_input(svc_stack, api):
    ok = [("a.jpg", _jpeg())]
    r = svc_stack.upload("bad..id", ok)
    assert r.status_code == 400 and "invalid map id" in r.json()["detail"]
    r = svc_stack.upload("m1", [("notes.txt", b"hello")])
    assert r.status_code == 415 and "JPEG and PNG" in r.json()["detail"]
    r = svc_stack.upload("m1", [("a.jpg", b"\xff\xd8\xff\xe0 not a photo")])
    assert r.status_code == 400 and "a.jpg: unreadable JPEG" in r.json()["detail"]
    r = svc_stack.upload("m1", ok + ok)
    assert r.status_code == 400 and "duplicate" in r.json()["detail"]
    r = svc_stack.upload("m1", ok, gcp=b"name,x,y\nq,1,2\n")
    assert r.status_code == 400 and "image,x,y,z" in r.json()["detail"]
    r = svc_stack.upload("m1", ok, gcp=b"image,x,y,z\na.jpg,1,two,3\n")
    assert r.status_code == 400 and "line 2" in r.json()["detail"]
    for mode in ("grow", "refresh"):  # both start from a published version
        r = svc_stack.upload("never-built", ok, mode=mode)
        assert r.status_code == 409 and f"to {mode}: upload with mode=build" in r.json()["detail"]
    r = svc_stack.upload("never-built", ok, mode="rebuild")
    assert r.status_code == 422
    r = api.post("/v1/maps/m1/photosets", data={"mode": "build"})
    assert r.status_code == 415  # a form without files: not multipart/form-data
    r = api.post("/v1/maps/m1/photosets", files={"mode": (None, "build")})
    assert r.status_code == 422  # multipart, but no photos part at all
    assert not list(_store(svc_stack).list("maps/m1/"))  # nothing refused was stored


def test_bad_photos_are_refused_the_rest_stored_first(svc_stack, api):
    """One bad photo costs only itself: it is refused with its reason, the others are
    stored before the 202 and the job reports the refused one."""
    photos = [
        ("0001.jpg", _jpeg(3)),
        ("0002.jpg", b"\xff\xd8\xff truncated"),
        ("0003.jpg", _jpeg(4)),
    ]
    r = svc_stack.upload("mixed-set", photos)
    assert r.status_code == 202, r.text
    body = r.json()
    assert [(x["name"], x["status"]) for x in body["refused"]] == [("0002.jpg", 400)]
    assert body["photos"] == 2
    keys = list(_store(svc_stack).list(f"maps/mixed-set/photos/{body['photoset_id']}/"))
    assert [k.rsplit("/", 1)[1] for k in keys] == ["0001.jpg", "0003.jpg"]
    job = svc_stack.wait_job(body["job_id"], timeout=300)
    assert any("skipped 0002.jpg: refused at upload" in line for line in job["log"]), job["log"]
    # Two 64x48 noise photos make no map: the job fails, and says why.
    assert job["state"] == "failed" and job["error"], job


def test_failed_job_says_why(svc_stack, api):
    """Photos damaged in the store (past the upload's checks): the worker skips each with
    its reason and fails the job, saying why."""
    whole = _jpeg()
    job_id = svc_stack.submit_stored(
        "corrupt-only",
        {"0001.jpg": b"\xff\xd8\xff garbage", "0002.jpg": whole[: len(whole) * 3 // 4]},
    )
    job = svc_stack.wait_job(job_id, timeout=120)
    assert job["state"] == "failed"
    assert "no readable photo" in job["error"]
    assert any("skipped 0001.jpg" in line for line in job["log"])
    assert any("skipped 0002.jpg: truncated" in line for line in job["log"]), job["log"]
    listed = api.get("/v1/jobs", params={"map": "corrupt-only"}).json()["jobs"]
    assert [j["job_id"] for j in listed] == [job_id]


def test_unknown_things_are_404(api):
    assert api.get("/v1/jobs/nope").status_code == 404
    assert api.get("/v1/maps/nope").status_code == 404
    r = api.post("/v1/maps/nope/localize", files={"image": ("q.jpg", _jpeg(), "image/jpeg")})
    assert r.status_code == 404 and "no published version" in r.json()["detail"]
    assert api.get("/v1/maps/nope/floorplan.geojson").status_code == 404


def test_localize_refuses_non_photos(api):
    r = api.post("/v1/maps/nope/localize", files={"image": ("q.txt", b"hi", "text/plain")})
    assert r.status_code == 415
    r = api.post("/v1/maps/nope/localize", files={"image": ("q.jpg", b"", "image/jpeg")})
    assert r.status_code == 400
    assert api.post("/v1/maps/nope/localize").status_code == 415  # no multipart body


def test_route_body_is_checked(api):
    both = {"from": {"position": [1, 0, 1], "poi": "x"}, "to": {"poi": "y"}}
    r = api.post("/v1/maps/nope/route", json=both)
    assert r.status_code == 422 and "exactly one" in r.text
    r = api.post("/v1/maps/nope/route", json={"from": {"position": [1, 0]}, "to": {"poi": "y"}})
    assert r.status_code == 422


def test_operator_pois(svc_stack, api):
    assert svc_stack.upload("poi-map", [("a.jpg", _jpeg(1))]).status_code == 202
    poi = {"id": "desk", "name": "Help desk", "position": [1.5, 0.0, 2.0]}
    assert api.post("/v1/maps/poi-map/pois", json=poi).status_code == 201
    poi["name"] = "Front desk"  # same id: replaced
    assert api.post("/v1/maps/poi-map/pois", json=poi).status_code == 201
    pois = api.get("/v1/maps/poi-map/pois").json()["pois"]
    assert pois == [{**poi, "source": "operator"}]
    assert api.post("/v1/maps/nope/pois", json=poi).status_code == 404
    assert api.post("/v1/maps/poi-map/pois", json={**poi, "id": "a b"}).status_code == 422


def test_openapi_lists_the_design_endpoints(api):
    paths = api.get("/openapi.json").json()["paths"]
    for p in [
        "/v1/maps/{map_id}/photosets", "/v1/jobs/{job_id}", "/v1/maps/{map_id}",
        "/v1/maps/{map_id}/localize", "/v1/maps/{map_id}/route",
        "/v1/maps/{map_id}/images/{image_id}", "/v1/maps/{map_id}/minimaps/{minimap_id}",
        "/v1/maps/{map_id}/pois", "/v1/maps/{map_id}/floorplan.geojson",
        "/v1/maps/{map_id}/navmesh.obj", "/v1/maps/{map_id}/cloud.ply",
    ]:  # fmt: skip
        assert p in paths, p
