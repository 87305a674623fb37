"""Refresh over real HTTP, Redis, S3 and a worker (`mode=refresh`, docs/services.md): the
small map refreshed with the 48 photos of its changed area (`scene generate --changed 2`);
the job says what it retired, the new version names what it added and retired, and a photo
of the new state is placed from it."""

from __future__ import annotations

import json
import time

import httpx
import pytest

from pipeline.scene.generate import generate_changed

pytestmark = pytest.mark.slow


def test_a_refresh_upload_retires_what_changed(svc_stack, svc_versioned_map, small_scene):
    changed = small_scene / "changed-2"
    generate_changed(changed, seed=1, size="small", changed=2)  # reused when rendered
    map_id, (_, v2) = svc_versioned_map("small-refresh")
    photos = [(p.name, p.read_bytes()) for p in sorted((changed / "images").iterdir())]
    r = svc_stack.upload(map_id, photos, mode="refresh")
    assert r.status_code == 202 and r.json()["mode"] == "refresh", r.text
    job = svc_stack.wait_job(r.json()["job_id"], timeout=900)
    assert job["state"] == "succeeded", f"{job['error']}\n{svc_stack.tail('worker')}"
    assert job["kind"] == "refresh"
    s = job["result"]["summary"]
    assert s["grown_from"] == v2 and s["registered_new"] >= 45
    ch = s["change"]
    assert ch["points_retired"] > 100 and "retired_xyz" not in ch  # that stays in the bundle
    assert any("refresh:" in line and "points" in line for line in job["log"])
    v3 = job["result"]["version"]
    op = svc_stack.operator_headers
    with httpx.Client(base_url=svc_stack.base_url, timeout=120) as c:
        m = c.get(f"/v1/maps/{map_id}", headers=op).json()
        assert m["current_version"] == v3
        (v,) = [v for v in m["versions"] if v["version"] == v3]
        # What the version changed against v2: the new photos, and the photos it retired.
        assert v["parent"] == v2 and v["changes"]["photos_added"] == s["registered_new"]
        assert v["changes"]["photos_retired"] == len(ch["photos_retired"])
        qs = json.loads((changed / "ground_truth" / "queries.json").read_text())
        q = next(q for q in qs if q["variant"] == "changed_area")
        files = {"image": (q["name"], (changed / "queries" / q["name"]).read_bytes(), "image/jpeg")}
        deadline = time.monotonic() + 10  # the servers poll CURRENT every 0.2 s here
        while (a := c.post(f"/v1/maps/{map_id}/localize", files=files).json())[
            "map_version"
        ] != v3 and time.monotonic() < deadline:
            time.sleep(0.2)
        assert a["found"] and a["map_version"] == v3, a
