"""Rollback over real HTTP (`POST /v1/maps/{map}/current`, docs/services.md): an operator
makes an earlier version current again; phones are answered from it, the map lists the
choice, a job's lease refuses it, and bad requests get a clear 4xx."""

from __future__ import annotations

import json
import time

import httpx
import pytest
from shapely.geometry import shape

from contracts import mapstore

pytestmark = pytest.mark.slow


def _query(scene) -> tuple[str, bytes]:
    qs = json.loads((scene / "ground_truth" / "queries.json").read_text())
    q = next(q for q in qs if q["positive"] and q["variant"] == "mapping")
    return q["name"], (scene / "queries" / q["name"]).read_bytes()


def test_rollback_serves_the_earlier_version(svc_stack, svc_versioned_map, small_scene):
    map_id, (v1, v2) = svc_versioned_map("small-rollback")
    name, photo = _query(small_scene)
    with httpx.Client(base_url=svc_stack.base_url, timeout=120) as c:
        op = svc_stack.operator_headers

        def localize() -> dict:
            r = c.post(f"/v1/maps/{map_id}/localize", files={"image": (name, photo, "image/jpeg")})
            assert r.status_code == 200, r.text
            return r.json()

        assert localize()["map_version"] == v2
        # Each version says what it added and retired against the one it came from.
        added = svc_versioned_map.added
        m = c.get(f"/v1/maps/{map_id}", headers=svc_stack.upload_headers).json()
        by_v = {v["version"]: v for v in m["versions"]}
        assert by_v[v2]["parent"] == v1 and by_v[v1]["parent"] is None
        counts = by_v[v2]["changes"]
        assert counts["obstacle_m2_added"] == pytest.approx(added["obstacle_m2"], abs=0.05)
        assert counts == {
            "photos_added": 3, "photos_retired": 0, "obstacles_added": 1,
            "obstacles_removed": 0, "obstacle_m2_added": counts["obstacle_m2_added"],
            "obstacle_m2_removed": 0,
        }  # fmt: skip
        # The first adds all it has (v1's photos.json has 3 fewer registered than stats say).
        assert by_v[v1]["changes"]["photos_added"] == by_v[v2]["summary"]["photos_registered"] - 3
        ch = c.get(f"/v1/maps/{map_id}/versions/{v2}/changes", headers=op).json()
        assert ch["photos_added"] == added["photos"] and ch["photos_retired"] == []
        (geom,) = ch["obstacles_added_geometry"]
        assert shape(geom).area == pytest.approx(added["obstacle_m2"], abs=0.05)
        assert ch == c.get(f"/v1/maps/{map_id}/versions/{int(v2)}/changes", headers=op).json()
        for bad in ("0099", "x"):
            r = c.get(f"/v1/maps/{map_id}/versions/{bad}/changes", headers=op)
            assert r.status_code == 404 and bad in r.json()["detail"]
        r = c.get(f"/v1/maps/{map_id}/versions/{v2}/changes")
        assert r.status_code == 401
        url = f"/v1/maps/{map_id}/current"
        # Contributors cannot roll a map back; bad requests are a 4xx with the reason.
        assert (
            c.post(url, json={"version": v1}, headers=svc_stack.upload_headers).status_code == 403
        )
        assert c.post(url, json={"version": v1}).status_code == 401
        r = c.post(url, json={"version": "0099"}, headers=op)
        assert r.status_code == 404 and "0099" in r.json()["detail"]
        r = c.post(url, json={"version": "one"}, headers=op)
        assert r.status_code == 422 and "not a version number" in r.json()["detail"]
        r = c.post("/v1/maps/no-such-map/current", json={"version": v1}, headers=op)
        assert r.status_code == 404
        # A job holding the map's lease would publish over the choice: refused meanwhile.
        lock = mapstore.MapLock(svc_stack.store(), map_id, "test-job", what="build job x")
        with lock:
            r = c.post(url, json={"version": v1}, headers=op)
            assert r.status_code == 409 and "build job x" in r.json()["detail"], r.text
        assert c.get(f"/v1/maps/{map_id}", headers=op).json()["current_version"] == v2

        r = c.post(url, json={"version": int(v1)}, headers=op)  # 1 means "0001"
        assert r.status_code == 200, r.text
        m = r.json()
        assert m["current_version"] == v1
        assert [v["version"] for v in m["versions"] if v["current"]] == [v1]
        assert [(h["version"], h["previous"]) for h in m["history"]] == [(v1, v2)]
        # The servers poll CURRENT (INDOORNAV_VERSION_POLL_S = 0.2 here): the next
        # queries are answered from v1, and routes still work.
        deadline = time.monotonic() + 10
        while (got := localize())["map_version"] != v1 and time.monotonic() < deadline:
            time.sleep(0.2)
        assert got["found"] and got["map_version"] == v1, got
        fp = c.get(f"/v1/maps/{map_id}/floorplan.geojson").json()
        walk = next(shape(f["geometry"]) for f in fp["features"]
                    if f["properties"]["kind"] == "walkable")  # fmt: skip
        free = walk.buffer(-0.4)
        free = max(getattr(free, "geoms", [free]), key=lambda g: g.area)
        a, b = free.representative_point(), free.exterior.interpolate(0.5, normalized=True)
        body = {"from": {"position": [a.x, 0.0, a.y]}, "to": {"position": [b.x, 0.0, b.y]}}
        r = c.post(f"/v1/maps/{map_id}/route", json=body)
        assert r.status_code == 200 and r.json()["length_m"] > 0, r.text
