"""End to end over real HTTP with Redis, a Celery worker and the S3 server running:
upload the small rendered scene -> the job succeeds -> localise a query photo -> route to
a POI -> fetch the instruction image and the minimap; then a new version is picked up
without a restart, and a redelivered job message is not redone."""

from __future__ import annotations

import json
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from shapely.geometry import shape

from contracts.queue import TASK_BUILD, make_celery
from contracts.settings import Settings

pytestmark = pytest.mark.slow

ARTIFACTS = Path(__file__).parent / "artifacts"

MAP = "small"


@pytest.fixture(scope="module")
def api(svc_stack):
    """An operator's client (map statistics, POIs, navigation rebuilds need the token)."""
    with httpx.Client(
        base_url=svc_stack.base_url, timeout=120, headers=svc_stack.operator_headers
    ) as c:
        yield c


def _queries(scene, variant: str) -> list[dict]:
    qs = json.loads((scene / "ground_truth" / "queries.json").read_text())
    return [q for q in qs if q["variant"] == variant]


def _localize(api, scene, q: dict) -> dict:
    data = (scene / "queries" / q["name"]).read_bytes()
    r = api.post(f"/v1/maps/{MAP}/localize", files={"image": (q["name"], data, "image/jpeg")})
    assert r.status_code == 200, r.text
    return r.json()


def test_build_localize_route(api, svc_built_map, svc_build_job, small_scene):
    result = svc_built_map["result"]
    version = result["version"]
    # The corrupt photo was refused at upload and reported by the job, not fatal.
    assert any(s["name"] == "zz_corrupt.jpg" for s in result["photos_skipped"])
    assert any("skipped zz_corrupt.jpg" in line for line in svc_built_map["log"])

    m = api.get(f"/v1/maps/{MAP}").json()
    assert m["current_version"] == version
    assert m["photos_uploaded"] == svc_build_job["photos_sent"] - 1  # all but the refused one
    assert m["stats"]["photos_registered"] >= 40 and m["stats"]["metric"] is True

    # A photo of a room that was never mapped: not found, with a reason.
    neg = _localize(api, small_scene, _queries(small_scene, "outside")[0])
    assert neg["found"] is False and neg["reason"]

    # The goal: an operator's POI on free floor of the map's own floor plan.
    fp = api.get(f"/v1/maps/{MAP}/floorplan.geojson").json()
    walkable = [shape(f["geometry"]) for f in fp["features"]
                if f["properties"]["kind"] == "walkable"][0]  # fmt: skip
    free = walkable.buffer(-0.4)
    parts = getattr(free, "geoms", [free])
    goal = max(parts, key=lambda g: g.area).representative_point()
    poi = {"id": "goal", "name": "Reading table", "position": [goal.x, 0.0, goal.y]}
    assert api.post(f"/v1/maps/{MAP}/pois", json=poi).status_code == 201

    # Localise photos taken close to mapping views, then route from where each was taken;
    # one standing where the floor plan has no floor gets a clear 400, not a made-up path.
    routed = None
    for q in _queries(small_scene, "mapping") + _queries(small_scene, "lighting"):
        loc = _localize(api, small_scene, q)
        assert loc["found"] is True, loc
        assert loc["map_version"] == version
        err = float(np.linalg.norm(np.subtract(loc["position"], q["position"])))
        assert err < 0.5, f"{q['name']} localised {err:.2f} m from the truth"
        assert set(loc["cam_from_world"]) == {"rotation", "translation"}
        assert loc["level"] == 0  # a map of one storey
        body = {"from": {"position": loc["position"]}, "to": {"poi": "goal"},
                "heading_deg": loc["heading_deg"]}  # fmt: skip
        r = api.post(f"/v1/maps/{MAP}/route", json=body)
        if r.status_code == 200:
            routed = r.json()
            break
        assert r.status_code == 400 and "walkable" in r.json()["detail"], r.text
    assert routed is not None, "no localised photo could be routed from"
    route = routed
    assert route["length_m"] > 0 and len(route["path"]) >= 2
    assert np.allclose(route["path"][-1][::2], poi["position"][::2], atol=0.05)
    acts = [i["action"] for i in route["instructions"]]
    # With the user's heading the first step may be a turn; the last one always arrives.
    assert acts[-1] == "arrive" and len(acts) >= 2, route["instructions"]
    assert all(i["level"] == 0 for i in route["instructions"])
    # An accessible route: one floor has no stairs, so the same path (docs/navigation.md).
    accessible = api.post(f"/v1/maps/{MAP}/route", json={**body, "avoid": ["stairs"]})
    assert accessible.status_code == 200 and accessible.json()["path"] == route["path"]
    refused = api.post(f"/v1/maps/{MAP}/route", json={**body, "avoid": ["lifts"]})
    assert refused.status_code == 422, refused.text
    with_image = [i for i in route["instructions"] if i["image_url"]]
    assert with_image, route["instructions"]
    img = api.get(with_image[0]["image_url"])
    assert img.status_code == 200 and img.headers["content-type"] == "image/jpeg"
    assert img.content[:3] == b"\xff\xd8\xff"
    mini = api.get(route["minimap_url"])
    assert mini.status_code == 200 and mini.content[:8] == b"\x89PNG\r\n\x1a\n"
    ARTIFACTS.mkdir(exist_ok=True)
    (ARTIFACTS / "e2e_instruction.jpg").write_bytes(img.content)
    (ARTIFACTS / "e2e_minimap.png").write_bytes(mini.content)

    # Exports of the current version.
    kinds = {f["properties"]["kind"] for f in fp["features"]}
    assert {"walkable", "boundary"} <= kinds
    assert api.get(f"/v1/maps/{MAP}/navmesh.obj").text.lstrip().startswith(("v ", "#", "o "))
    assert api.get(f"/v1/maps/{MAP}/cloud.ply").content[:3] == b"ply"

    # The operator's statistics counted these queries (and kept no photo).
    stats = api.get(f"/v1/maps/{MAP}").json()["localization"]
    assert stats["found"] >= 1 and stats["not_found"] >= 1
    assert stats["latency_ms_p50"] > 0


def test_new_version_is_picked_up_without_restart(api, svc_stack, svc_built_map, small_scene):
    r = api.post(f"/v1/maps/{MAP}/navigation")
    assert r.status_code == 202, r.text
    job = svc_stack.wait_job(r.json()["job_id"], timeout=300)
    assert job["state"] == "succeeded", job["error"]
    new = job["result"]["version"]
    assert int(new) > int(svc_built_map["result"]["version"])
    loc = _localize(api, small_scene, _queries(small_scene, "mapping")[0])
    assert loc["map_version"] == new
    assert api.get(f"/v1/maps/{MAP}/navmesh.obj").headers["x-map-version"] == new


def test_redelivered_job_is_not_redone(api, svc_stack, svc_built_map):
    """Acks are late, so a message may come twice: the second delivery republishes nothing."""
    before = [v["version"] for v in api.get(f"/v1/maps/{MAP}").json()["versions"]]
    e = svc_stack.env
    store = svc_stack.store()
    photoset = svc_built_map["result"]["photoset_id"]
    manifest = json.loads(store.get_bytes(f"maps/{MAP}/photosets/{photoset}/manifest.json"))
    manifest.pop("uploaded_at")
    celery = make_celery(Settings(redis_url=e["INDOORNAV_REDIS_URL"]))
    celery.send_task(TASK_BUILD, args=[manifest], task_id=manifest["job_id"])
    deadline = time.monotonic() + 60
    while True:
        job = api.get(f"/v1/jobs/{manifest['job_id']}").json()
        if any("nothing to redo" in line for line in job["log"]) and job["state"] != "running":
            break
        assert time.monotonic() < deadline, job["log"][-5:]
        time.sleep(0.3)
    assert job["state"] == "succeeded"
    assert job["result"]["version"] == svc_built_map["result"]["version"]
    assert [v["version"] for v in api.get(f"/v1/maps/{MAP}").json()["versions"]] == before


def test_grow_adds_a_photo_set(api, svc_stack, svc_built_map, small_scene):
    """A later photo set grows the current version into a new one."""
    before = api.get(f"/v1/maps/{MAP}").json()
    qs = _queries(small_scene, "mapping")
    photos = [(q["name"], (small_scene / "queries" / q["name"]).read_bytes()) for q in qs]
    r = svc_stack.upload(MAP, photos, mode="grow")
    assert r.status_code == 202, r.text
    job = svc_stack.wait_job(r.json()["job_id"], timeout=600)
    assert job["state"] == "succeeded", f"{job['error']}\n{svc_stack.tail('worker')}"
    assert job["result"]["summary"]["grown_from"] == before["current_version"]
    after = api.get(f"/v1/maps/{MAP}").json()
    assert int(after["current_version"]) > int(before["current_version"])
    assert after["stats"]["photos_given"] == before["stats"]["photos_given"] + len(photos)
    assert after["stats"]["photos_registered"] > before["stats"]["photos_registered"]
    assert after["photos_uploaded"] == before["photos_uploaded"] + len(photos)
