"""Query photos are not kept (issue 9; the study's stateless privacy): localising writes
nothing to the store, the service's scratch or its temporary directory, and neither the
logs nor Redis hold any of the photo, nor its file name."""

from __future__ import annotations

import base64
import json
from pathlib import Path

import badphotos as bp
import httpx
import pytest
import redis

pytestmark = pytest.mark.slow

NAME = "IMG_home-address-private.jpg"


def _files(root) -> dict[str, int]:
    return {
        p.relative_to(root).as_posix(): p.stat().st_size for p in root.rglob("*") if p.is_file()
    }


def test_query_photos_leave_nothing_behind(svc_stack, svc_built_map, small_scene):
    base, m = svc_stack.base_url, svc_built_map["map_id"]
    store = svc_stack.store()
    home = Path(svc_stack.env["INDOORNAV_HOME"])
    cache = home / "work" / "service-cache"
    qs = json.loads((small_scene / "ground_truth" / "queries.json").read_text())
    photos = [(small_scene / "queries" / q["name"]).read_bytes() for q in qs[:4]]
    # A photo no other test sends, over 1 MB (Starlette would spool it to a file).
    unique = bp.jpeg(1800, 1400, seed=4242, quality=97)
    assert len(unique) > 1024 * 1024
    photos.append(unique)

    def post(data: bytes) -> httpx.Response:
        return httpx.post(f"{base}/v1/maps/{m}/localize", timeout=180,
                          files={"image": (NAME, data, "image/jpeg")})  # fmt: skip

    assert post(photos[0]).status_code == 200  # warm: the version is fetched and loaded
    r = redis.Redis.from_url(svc_stack.env["INDOORNAV_REDIS_URL"])
    before = (sorted(store.list(f"maps/{m}/")), _files(cache), _files(svc_stack.gateway_tmp))
    log_start = svc_stack.logs["gateway"].stat().st_size
    answers = [post(p) for p in photos]
    assert all(a.status_code == 200 for a in answers), [a.text for a in answers]
    assert any(a.json()["found"] for a in answers)
    after = (sorted(store.list(f"maps/{m}/")), _files(cache), _files(svc_stack.gateway_tmp))
    assert after == before  # nothing written: store, service cache, temporary files

    # No trace of the photos or their name: in answers, the gateway's log, Redis.
    traces = [NAME.encode()]
    for p in photos:
        chunk = p[len(p) // 2 : len(p) // 2 + 48]
        traces += [chunk, chunk.hex().encode(), base64.b64encode(chunk)]
    assert not any(t in a.content for a in answers for t in traces)
    with open(svc_stack.logs["gateway"], "rb") as f:
        f.seek(log_start)
        log = f.read()
    assert not any(t in log for t in traces)
    assert b"\xff\xd8\xff" not in log and max(map(len, log.splitlines() or [b""])) < 2000
    for key in r.scan_iter("indoornav:loc:*"):
        kind = r.type(key)
        values = (r.lrange(key, 0, -1) if kind == b"list"
                  else list(r.hgetall(key).values()) if kind == b"hash" else [])  # fmt: skip
        for v in values:
            assert len(v) < 4096 and not any(t in v for t in traces), key
