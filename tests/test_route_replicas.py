"""Any replica answers any URL: a route answered by one route-service process has its
instruction photos and minimap answered by another on the same store (the ids are the
route, signed, not a reference into one process's memory), also once a newer version is
published; the /localize rate limit is one bucket per client across processes (Redis);
X-Forwarded-For names the client only when the direct peer is a trusted proxy."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import uuid
from pathlib import Path

import badphotos as bp
import httpx
import pytest
from conftest import ROOT, SVC_OPERATOR_TOKEN, free_port, stop_proc, wait_port
from shapely.geometry import Point, shape

from contracts.schemas import RoutePublic
from contracts.settings import Settings

MAP = "replicas"


def _uvicorn(app: str, env: dict[str, str], log: Path) -> tuple[subprocess.Popen, str]:
    """A service alone under uvicorn, as in production; --no-proxy-headers: the services
    decide whom to believe about X-Forwarded-For (uvicorn believes 127.0.0.1 by default)."""
    port = free_port()
    with open(log, "wb") as f:
        proc = subprocess.Popen(
            [sys.executable, "-m", "uvicorn", app, "--host", "127.0.0.1", "--port", str(port),
             "--no-proxy-headers"],
            cwd=ROOT, env=env, stdout=f, stderr=subprocess.STDOUT,
        )  # fmt: skip
    try:
        wait_port(port, proc, app, timeout=90)
    except RuntimeError:
        stop_proc(proc)
        raise RuntimeError(log.read_text(errors="replace")[-3000:]) from None
    return proc, f"http://127.0.0.1:{port}"


@pytest.fixture(scope="module")
def replicas(svc_stack, svc_built_map, tmp_path_factory):
    """The small map copied to map "replicas" (its current version and the photos the
    instruction images come from) and two route-service processes on the shared S3 store,
    each with its own scratch (so each fetches and loads the map itself)."""
    from contracts import mapstore

    store = svc_stack.store()
    d = tmp_path_factory.mktemp("replicas")
    bundle = d / "bundle"
    mapstore.fetch(store, svc_built_map["map_id"], None, bundle)
    src = f"maps/{svc_built_map['map_id']}/photos/"
    for key in store.list(src):
        store.put_bytes(f"maps/{MAP}/photos/" + key[len(src) :], store.get_bytes(key))
    version = mapstore.publish(store, MAP, bundle)
    procs, bases = [], []
    try:
        for name in ("a", "b"):
            env = {**svc_stack.env, "INDOORNAV_WORK_DIR": str(d / f"work-{name}")}
            proc, base = _uvicorn("services.route.app:app", env, d / f"route-{name}.log")
            procs.append(proc)
            bases.append(base)
        yield {"a": bases[0], "b": bases[1], "bundle": bundle, "version": version,
               "publish": lambda: mapstore.publish(store, MAP, bundle)}  # fmt: skip
    finally:
        for p in procs:
            stop_proc(p, timeout=20)


def _ends(bundle: Path) -> tuple[list[float], list[float]]:
    """Two points on free floor of the map's floor plan, far apart (as tests/test_mobile)."""
    from pipeline.navigation.meshfile import FLOORPLAN

    fp = json.loads((bundle / FLOORPLAN).read_text())
    walkable = [shape(f["geometry"]) for f in fp["features"]
                if f["properties"]["kind"] == "walkable"][0]  # fmt: skip
    free = walkable.buffer(-0.4)
    part = max(getattr(free, "geoms", [free]), key=lambda g: g.area)
    a = part.representative_point()
    inner = part.buffer(-0.1)
    inner = max(getattr(inner, "geoms", [inner]), key=lambda g: g.area)
    b = max((Point(c) for c in inner.exterior.coords), key=lambda c: c.distance(a))
    return [a.x, 0.0, a.y], [b.x, 0.0, b.y]


def _route(base: str, bundle: Path, heading: float | None = 30.0) -> dict:
    start, goal = _ends(bundle)
    body = {"from": {"position": start}, "to": {"position": goal}}
    if heading is not None:
        body["heading_deg"] = heading
    r = httpx.post(f"{base}/v1/maps/{MAP}/route", json=body, timeout=60)
    assert r.status_code == 200, r.text
    return r.json()


def _get(base: str, url: str) -> httpx.Response:
    return httpx.get(base + url, timeout=60)


def test_another_process_answers_the_images_and_minimap_of_a_route(replicas):
    a, b = replicas["a"], replicas["b"]
    t0 = time.perf_counter()
    answer = _route(a, replicas["bundle"])
    RoutePublic.model_validate(answer)  # the schema is the one it was
    images = [i["image_url"] for i in answer["instructions"] if i["image_url"]]
    assert images, answer["instructions"]
    version = answer["map_version"]
    # B first: it never saw this route, and computes it again from the id.
    from_b = {url: _get(b, url) for url in [*images, answer["minimap_url"]]}
    shown = [url for url in images if from_b[url].status_code == 200]
    assert shown, {u: r.text for u, r in from_b.items()}
    for url in shown:
        r = from_b[url]
        assert r.headers["content-type"] == "image/jpeg" and r.content[:3] == b"\xff\xd8\xff"
        assert r.headers["x-map-version"] == version
    mini = from_b[answer["minimap_url"]]
    assert mini.status_code == 200, mini.text
    assert mini.headers["content-type"] == "image/png"
    assert mini.content[:8] == b"\x89PNG\r\n\x1a\n"
    assert mini.headers["x-map-version"] == version
    # A answers from the route it kept: the same pictures (and the same 404 for a step
    # no map photo shows), so B's route is the same route.
    for url, r in from_b.items():
        theirs = _get(a, url)
        assert (theirs.status_code, theirs.content) == (r.status_code, r.content), url
    # Without a heading too (the id then carries none).
    plain = _route(a, replicas["bundle"], heading=None)
    assert _get(b, plain["minimap_url"]).status_code == 200
    print(f"route on A, {len(images)} images and the minimap on B: "
          f"{time.perf_counter() - t0:.2f} s")  # fmt: skip


def test_ids_are_signed_and_of_one_map(replicas):
    b = replicas["b"]
    answer = _route(replicas["a"], replicas["bundle"])
    mini = answer["minimap_url"]
    rid = mini.rsplit("/", 1)[1]
    flipped = rid[:-2] + ("A" if rid[-2] != "A" else "B") + rid[-1]
    for url in [
        mini.replace(rid, flipped),  # tampered with
        mini.replace(rid, rid[: len(rid) // 2]),  # cut
        mini.replace(f"/maps/{MAP}/", "/maps/small/"),  # another map's
        f"/v1/maps/{MAP}/minimaps/0123456789abcdef",
        f"/v1/maps/{MAP}/images/{flipped}-0",
    ]:
        r = _get(b, url)
        assert r.status_code == 404, (url, r.text)
        assert r.json()["detail"]
    # An image index past the route's instructions.
    n = len(answer["instructions"])
    assert _get(b, f"/v1/maps/{MAP}/images/{rid}-{n}").status_code == 404


def test_an_older_versions_urls_still_answer(replicas):
    from services.route.app import RouteId

    a, b = replicas["a"], replicas["b"]
    old = _route(a, replicas["bundle"])
    newer = replicas["publish"]()
    assert newer != old["map_version"]
    deadline = time.monotonic() + 30
    while (now := _route(a, replicas["bundle"]))["map_version"] != newer:
        assert time.monotonic() < deadline, "the new version was not picked up"
        time.sleep(0.3)
    assert now["minimap_url"] != old["minimap_url"]
    # The older answer's pictures, from the process that never routed on that version.
    mini = _get(b, old["minimap_url"])
    assert mini.status_code == 200 and mini.headers["x-map-version"] == old["map_version"]
    codes = {}
    for url in [i["image_url"] for i in old["instructions"] if i["image_url"]]:
        img = _get(b, url)
        codes[url] = img.status_code
        if img.status_code == 200:
            assert img.headers["x-map-version"] == old["map_version"]
    assert 200 in codes.values(), codes
    assert _get(b, now["minimap_url"]).headers["x-map-version"] == newer
    # A version the map never had (an id signed with the deployment's key): a clear 404.
    settings = Settings(operator_token=SVC_OPERATOR_TOKEN)
    start, goal = _ends(replicas["bundle"])
    ghost = RouteId("9999", tuple(start), tuple(goal), None).encode(MAP, settings)
    r = _get(b, f"/v1/maps/{MAP}/minimaps/{ghost}")
    assert r.status_code == 404 and "no version 9999" in r.json()["detail"], r.text


# --- the rate limit across processes ---------------------------------------------------


def _localize(base: str, xff: str | None = None) -> httpx.Response:
    headers = {"X-Forwarded-For": xff} if xff else {}
    files = {"image": ("q.jpg", bp.jpeg(), "image/jpeg")}
    return httpx.post(f"{base}/v1/maps/m/localize", files=files, headers=headers, timeout=30)


@pytest.fixture(scope="module")
def localize_pair(redis_url, tmp_path_factory):
    """Two localisation-service processes on one Redis, behind a "proxy" at 127.0.0.1
    (the test), limiting to 6 a minute in bursts of 3 (map "m" is unknown: 404 when
    let through, 429 when not)."""
    d = tmp_path_factory.mktemp("limit")
    env = {k: v for k, v in os.environ.items() if not k.startswith("INDOORNAV_")}
    env.update({
        "RAY_AUTH_MODE": "disabled",
        "INDOORNAV_HOME": str(d / "home"),
        "INDOORNAV_REDIS_URL": redis_url,
        "INDOORNAV_QUEUE_NAME": f"limit-{uuid.uuid4().hex[:8]}",
        "INDOORNAV_LOCALIZE_RATE_PER_MIN": "6",
        "INDOORNAV_LOCALIZE_BURST": "3",
        "INDOORNAV_TRUSTED_PROXIES": "127.0.0.1",
    })  # fmt: skip
    procs, bases = [], []
    try:
        for name in ("a", "b"):
            proc, base = _uvicorn("services.localize.app:app", env, d / f"loc-{name}.log")
            procs.append(proc)
            bases.append(base)
        yield bases
    finally:
        for p in procs:
            stop_proc(p, timeout=20)


def test_the_rate_limit_is_shared_by_replicas(localize_pair):
    a, b = localize_pair
    client = "198.51.100.7"
    codes = [_localize(base, client).status_code for base in (a, b, a, b, a)]
    # Per process each would have let 3 through (5 of 6); shared: 3 in all, then 429.
    assert codes == [404, 404, 404, 429, 429], codes
    r = _localize(b, client)
    assert r.status_code == 429 and f"from {client}" in r.json()["detail"]
    assert 1 <= int(r.headers["retry-after"]) <= 10
    # The trusted proxy's other clients have buckets of their own, on either replica.
    assert _localize(b, "198.51.100.8").status_code == 404
    assert _localize(a, "2001:db8::1").status_code == 404
    # The proxy itself (no X-Forwarded-For) is a client like any other.
    assert _localize(a).status_code == 404


# --- whose address: X-Forwarded-For ---------------------------------------------------


def _request(peer: str, *xff: str):
    from starlette.requests import Request

    headers = [(b"x-forwarded-for", v.encode()) for v in xff]
    return Request({"type": "http", "method": "GET", "path": "/", "headers": headers,
                    "client": (peer, 5000), "query_string": b""})  # fmt: skip


def test_forwarded_for_is_believed_from_trusted_proxies_only():
    from services.security import client_address

    s = Settings(trusted_proxies="10.0.0.0/24, fd00::1")
    none = Settings()
    assert client_address(_request("10.0.0.7", "203.0.113.9"), none) == "10.0.0.7"
    assert client_address(_request("192.0.2.1", "203.0.113.9"), s) == "192.0.2.1"
    assert client_address(_request("10.0.0.7", "203.0.113.9"), s) == "203.0.113.9"
    assert client_address(_request("fd00::1", "2001:db8::5"), s) == "2001:db8::5"
    # What the client wrote itself (left of what trusted proxies appended) is not believed.
    chain = "6.6.6.6, 203.0.113.9, 10.0.0.8"
    assert client_address(_request("10.0.0.7", chain), s) == "203.0.113.9"
    two_headers = _request("10.0.0.7", "6.6.6.6", "203.0.113.9:4711")
    assert client_address(two_headers, s) == "203.0.113.9"
    # Only proxies: the farthest one; garbage: the last address a trusted proxy vouched for.
    assert client_address(_request("10.0.0.7", "10.0.0.9, 10.0.0.8"), s) == "10.0.0.9"
    assert client_address(_request("10.0.0.7", "not-an-ip"), s) == "10.0.0.7"
    assert client_address(_request("10.0.0.7"), s) == "10.0.0.7"
    with pytest.raises(ValueError, match="not an address or network"):
        Settings(trusted_proxies="10.0.0.0/24, proxy.local")


def test_forwarded_for_from_an_untrusted_peer_does_not_escape_the_limit(inproc_app):
    env = dict(LOCALIZE_RATE_PER_MIN="6", LOCALIZE_BURST="3", TRUSTED_PROXIES="10.0.0.0/24")
    files = {"image": ("q.jpg", bp.jpeg(), "image/jpeg")}
    with inproc_app(client=("192.0.2.50", 1000), **env) as c:
        # A new X-Forwarded-For each time: still one client, the peer.
        codes = [
            c.post("/v1/maps/m/localize", files=files,
                   headers={"X-Forwarded-For": f"203.0.113.{i}"}).status_code
            for i in range(5)
        ]  # fmt: skip
        assert codes == [404, 404, 404, 429, 429], codes
        r = c.post("/v1/maps/m/localize", files=files, headers={"X-Forwarded-For": "1.1.1.1"})
        assert "from 192.0.2.50" in r.json()["detail"]
        # Through a trusted proxy the same addresses are clients of their own.
        proxy = type(c)(c.app, client=("10.0.0.3", 1000))
        for i in range(3):
            r = proxy.post("/v1/maps/m/localize", files=files,
                           headers={"X-Forwarded-For": f"203.0.113.{i}"})  # fmt: skip
            assert r.status_code == 404, r.text


def test_without_redis_each_process_limits_alone(redis_url):
    from services.security import RateLimiter, SharedRateLimiter, limiter_for

    assert isinstance(limiter_for(Settings(redis_url=None)), RateLimiter)
    assert isinstance(limiter_for(Settings(redis_url=redis_url)), SharedRateLimiter)
    # Redis configured but not answering: this process's bucket stands in, quickly.
    dead = SharedRateLimiter(f"redis://127.0.0.1:{free_port()}/0", 6, 3, "test")
    t0 = time.monotonic()
    waits = [dead.take("c") for _ in range(4)]
    assert waits[:3] == [0.0, 0.0, 0.0] and 9 < waits[3] <= 10, waits
    assert time.monotonic() - t0 < 2.0
