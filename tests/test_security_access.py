"""Access (issue 9): who may call what, secrets from the environment and defaults refused
outside development, the per-client rate limit on /localize, CORS for the web client, and
what happens to a query photo (kept in memory, never written, never logged)."""

from __future__ import annotations

import io
import os
import subprocess
import sys
from pathlib import Path

import badphotos as bp
import httpx
import pytest
from starlette.datastructures import UploadFile

from contracts.settings import (
    DEV_OPERATOR_TOKEN,
    DEV_UPLOAD_TOKEN,
    InsecureSettings,
    Settings,
    insecure_settings,
    require_safe_settings,
)

ROOT = Path(__file__).resolve().parents[1]
UPLOAD = "contributor-token-1234567890"
OPERATOR = "operator-token-0987654321abc"
KEY = "public-api-key-5555aaaa"


def bearer(t: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {t}"}


NONE: dict[str, str] = {}
WRONG = bearer("not-a-token-at-all-123")
UP, OP = bearer(UPLOAD), bearer(OPERATOR)

# (method, path, body kind) -> status for: no credentials, wrong, upload token, operator
# token. "ok" is whatever the endpoint answers once let through (a 404 of an unknown map
# or job, a 409, ...): anything but 401/403.
TABLE = [
    ("POST", "/v1/maps/m/photosets", "photos", (401, 401, "ok", "ok")),
    ("GET", "/v1/jobs/{job}", None, (401, 401, "ok", "ok")),
    ("GET", "/v1/maps/m", None, (401, 401, "ok", "ok")),
    ("GET", "/v1/jobs", None, (401, 401, 403, "ok")),
    ("POST", "/v1/jobs/{job}/cancel", None, (401, 401, 403, "ok")),
    ("POST", "/v1/jobs/{job}/retry", None, (401, 401, 403, "ok")),
    ("POST", "/v1/maps/m/navigation", None, (401, 401, 403, "ok")),
    ("POST", "/v1/maps/m/merge", "merge", (401, 401, 403, "ok")),
    ("POST", "/v1/maps/m/pois", "poi", (401, 401, 403, "ok")),
    ("DELETE", "/v1/maps/m", None, (401, 401, 403, "ok")),
    ("GET", "/v1/maps/m/qa/topview", None, (401, 401, 403, "ok")),
    # Public: open without an API key.
    ("GET", "/v1/maps", None, ("ok", "ok", "ok", "ok")),
    ("GET", "/v1/maps/m/pois", None, ("ok", "ok", "ok", "ok")),
    ("POST", "/v1/maps/m/localize", "image", ("ok", "ok", "ok", "ok")),
    ("POST", "/v1/maps/m/route", "route", ("ok", "ok", "ok", "ok")),
    ("GET", "/v1/maps/m/floorplan.geojson", None, ("ok", "ok", "ok", "ok")),
]


def _call(c, method, path, body, headers, job):
    path = path.replace("{job}", job)
    kw = {}
    if body == "photos":
        kw["files"] = [("photos", ("a.jpg", bp.jpeg(), "image/jpeg"))]
    elif body == "image":
        kw["files"] = {"image": ("q.jpg", bp.jpeg(), "image/jpeg")}
    elif body == "merge":
        kw["json"] = {"maps": ["a", "b"]}
    elif body == "poi":
        kw["json"] = {"id": "p", "name": "P", "position": [0, 0, 0]}
    elif body == "route":
        kw["json"] = {"from": {"position": [0, 0, 0]}, "to": {"position": [1, 0, 1]}}
    return c.request(method, path, headers=headers, **kw)


def _check(c, table, creds, job):
    for method, path, body, want in table:
        for headers, expect in zip(creds, want, strict=True):
            r = _call(c, method, path, body, headers, job)
            label = f"{method} {path} {headers}"
            if expect == "ok":
                assert r.status_code not in (401, 403), (label, r.status_code, r.text)
            else:
                assert r.status_code == expect, (label, r.status_code, r.text)
                assert "this needs" in r.json()["detail"], label
                if expect == 401:
                    assert r.headers["www-authenticate"] == "Bearer", label


def test_who_may_call_what(inproc_app):
    with inproc_app(UPLOAD_TOKEN=UPLOAD, OPERATOR_TOKEN=OPERATOR) as c:
        r = c.post("/v1/maps/m/photosets", headers=UP,
                   files=[("photos", ("a.jpg", bp.jpeg(), "image/jpeg"))])  # fmt: skip
        job = r.json()["job_id"]
        _check(c, TABLE, (NONE, WRONG, UP, OP), job)
        # The embedded development tokens are not these tokens.
        assert c.get("/v1/jobs", headers=bearer(DEV_OPERATOR_TOKEN)).status_code == 401
        # A wrong scheme is no credential.
        assert c.get("/v1/jobs", headers={"Authorization": f"Basic {OPERATOR}"}).status_code == 401


def test_development_defaults_work_out_of_the_box(inproc_app):
    """`indoornav serve`, `make demo` and the tests run on the embedded tokens."""
    with inproc_app() as c:
        r = c.post("/v1/maps/m/photosets", headers=bearer(DEV_UPLOAD_TOKEN),
                   files=[("photos", ("a.jpg", bp.jpeg(), "image/jpeg"))])  # fmt: skip
        assert r.status_code == 202, r.text
        assert c.get("/v1/jobs", headers=bearer(DEV_OPERATOR_TOKEN)).status_code == 200
        assert c.get("/v1/jobs", headers=bearer(DEV_UPLOAD_TOKEN)).status_code == 403


def test_an_api_key_closes_the_public_endpoints(inproc_app):
    with inproc_app(UPLOAD_TOKEN=UPLOAD, OPERATOR_TOKEN=OPERATOR, API_KEY=KEY) as c:
        public = [row for row in TABLE if row[3][0] == "ok"]
        closed = [(m, p, b, (401, 401, "ok", "ok", "ok")) for m, p, b, _ in public]
        key = {"X-API-Key": KEY}
        _check(c, closed, (NONE, {"X-API-Key": "wrong-key-0000000000"}, key, UP, OP), "x")
        r = c.post("/v1/maps/m/localize", files={"image": ("q.jpg", bp.jpeg(), "image/jpeg")})
        assert "X-API-Key" in r.json()["detail"]
        # The key opens the public endpoints only.
        assert c.get("/v1/maps/m", headers=key).status_code == 403
        # Instruction photos and minimaps are fetched by <img>, which sends no header: their
        # ids are random per route, from an answer the key was needed for.
        assert c.get("/v1/maps/m/minimaps/0123456789abcdef").status_code == 404


def test_production_refuses_default_and_placeholder_secrets():
    dev = Settings(env="production")
    problems = insecure_settings(dev)
    assert any("INDOORNAV_UPLOAD_TOKEN is unset or the development default" in p for p in problems)
    assert any("INDOORNAV_OPERATOR_TOKEN is unset" in p for p in problems)
    with pytest.raises(InsecureSettings, match="refusing to start with INDOORNAV_ENV=production"):
        require_safe_settings(dev)
    good = dict(upload_token=UPLOAD, operator_token=OPERATOR)
    require_safe_settings(Settings(env="production", **good))  # no error
    require_safe_settings(Settings(env="production", api_key=KEY, **good))
    require_safe_settings(Settings())  # development: the defaults are fine
    for bad, words in [
        (dict(upload_token="short"), "shorter than 16"),
        (dict(operator_token=UPLOAD), "are the same"),
        (dict(api_key=UPLOAD), "must differ"),
        (dict(api_key="tiny"), "INDOORNAV_API_KEY is shorter"),
        (dict(upload_token="change-me-upload-token"), "placeholder"),
        (dict(store="s3"), "MinIO's default"),  # minioadmin
        (dict(store="s3", s3_secret_key="change-me-please", s3_access_key="u"), "placeholder"),
        (dict(cors_origins="*"), "INDOORNAV_CORS_ORIGINS is '*'"),
    ]:
        s = Settings(env="production", **{**good, **bad})
        assert any(words in p for p in insecure_settings(s)), (bad, insecure_settings(s))
    # Workers take no requests: only the store's secrets matter to them.
    assert insecure_settings(Settings(env="production"), role="worker") == []
    assert insecure_settings(Settings(env="production", store="s3"), role="worker")
    # compose passes an unset API key as "": no key.
    assert Settings(api_key="").api_key is None


def test_env_example_as_is_is_refused_in_production():
    """docker-compose.yml runs with INDOORNAV_ENV=production: a .env copied from
    .env.example without changing its passwords does not start."""
    env = {}
    for line in (ROOT / ".env.example").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            k, _, v = line.partition("=")
            env[k.strip()] = v.strip()
    s = Settings(env="production", store="s3", upload_token=env["INDOORNAV_UPLOAD_TOKEN"],
                 operator_token=env["INDOORNAV_OPERATOR_TOKEN"],
                 s3_access_key=env["MINIO_ROOT_USER"], s3_secret_key=env["MINIO_ROOT_PASSWORD"],
                 api_key=env["INDOORNAV_API_KEY"])  # fmt: skip
    problems = insecure_settings(s)
    assert len([p for p in problems if "placeholder" in p]) == 3, problems
    assert s.api_key is None


def _run(args: list[str], env: dict[str, str], timeout: float = 60) -> subprocess.CompletedProcess:
    clean = {k: v for k, v in os.environ.items() if not k.startswith("INDOORNAV_")}
    return subprocess.run(args, cwd=ROOT, env={**clean, **env}, capture_output=True,
                          text=True, timeout=timeout)  # fmt: skip


def test_processes_refuse_to_start_in_production_with_defaults(tmp_path):
    prod = {"INDOORNAV_ENV": "production", "INDOORNAV_HOME": str(tmp_path)}
    # A service under uvicorn: startup fails with the reason, nothing listens.
    r = _run([sys.executable, "-m", "uvicorn", "services.route.app:app", "--port", "1"], prod)
    assert r.returncode != 0
    assert "refusing to start with INDOORNAV_ENV=production" in r.stderr
    assert "INDOORNAV_OPERATOR_TOKEN is unset or the development default" in r.stderr
    # `indoornav serve` says so before it starts anything.
    r = _run([sys.executable, "-m", "indoornav", "serve", "--port", "1"], prod)
    assert r.returncode != 0 and "INDOORNAV_UPLOAD_TOKEN" in r.stderr
    assert "launched redis" not in r.stderr
    # A worker on the store's default secrets.
    r = _run([sys.executable, "-c", "import workers.celery_app"],
             {**prod, "INDOORNAV_STORE": "s3"})  # fmt: skip
    assert r.returncode != 0 and "INDOORNAV_S3_SECRET_KEY" in r.stderr


def test_rate_limit_per_client_on_localize(inproc_app):
    env = dict(LOCALIZE_RATE_PER_MIN="6", LOCALIZE_BURST="3")
    files = {"image": ("q.jpg", bp.jpeg(), "image/jpeg")}
    with inproc_app(client=("10.0.0.1", 1000), **env) as a:
        codes = [a.post("/v1/maps/m/localize", files=files).status_code for _ in range(5)]
        assert codes == [404, 404, 404, 429, 429]  # burst of 3, then refused (map unknown)
        r = a.post("/v1/maps/m/localize", files=files)
        assert r.status_code == 429 and "at most 6 a minute" in r.json()["detail"]
        assert 1 <= int(r.headers["retry-after"]) <= 10
        # Routes are not limited.
        route = {"from": {"position": [0, 0, 0]}, "to": {"position": [1, 0, 1]}}
        assert a.post("/v1/maps/m/route", json=route).status_code == 404
        # Another client has its own bucket (same process, same limiter).
        b = type(a)(a.app, client=("10.0.0.2", 1000))
        assert b.post("/v1/maps/m/localize", files=files).status_code == 404


def test_cors_for_the_web_client(inproc_app):
    web = "https://nav.example.org"
    with inproc_app(CORS_ORIGINS=f"{web}, https://other.example.org/") as c:
        pre = c.options("/v1/maps/m/localize", headers={
            "Origin": web, "Access-Control-Request-Method": "POST",
            "Access-Control-Request-Headers": "x-api-key"})  # fmt: skip
        assert pre.status_code == 200
        assert pre.headers["access-control-allow-origin"] == web
        assert "x-api-key" in pre.headers["access-control-allow-headers"].lower()
        r = c.get("/v1/maps", headers={"Origin": web})
        assert r.headers["access-control-allow-origin"] == web
        # Errors carry the header too, so the page can show them.
        r = c.post("/v1/maps/m/route", content=b"{", headers={
            "Origin": web, "Content-Type": "application/json"})  # fmt: skip
        assert r.status_code == 422 and r.headers["access-control-allow-origin"] == web
        evil = c.options("/v1/maps/m/localize", headers={
            "Origin": "https://evil.example.com", "Access-Control-Request-Method": "POST"})  # fmt: skip
        assert evil.status_code == 400 and "access-control-allow-origin" not in evil.headers
        assert "access-control-allow-origin" not in c.get(
            "/v1/maps", headers={"Origin": "https://evil.example.com"}).headers  # fmt: skip
    with inproc_app() as c:  # no origins configured: same-origin only (/app/ is served here)
        assert (
            "access-control-allow-origin" not in c.get("/v1/maps", headers={"Origin": web}).headers
        )


async def _parse(request_cls, body: bytes, ctype: str) -> UploadFile:
    sent = False

    async def receive():
        nonlocal sent
        if sent:
            return {"type": "http.disconnect"}
        sent = True
        return {"type": "http.request", "body": body, "more_body": False}

    scope = {"type": "http", "method": "POST", "path": "/", "headers": [
        (b"content-type", ctype.encode()), (b"content-length", str(len(body)).encode())]}  # fmt: skip
    form = await request_cls(scope, receive).form()
    return form["image"]


def test_a_query_photo_is_parsed_in_memory():
    """Starlette spools a file part over 1 MB to a temporary file; the localisation
    route's parser keeps the photo in memory: it never touches the disk."""
    import anyio
    from starlette.requests import Request

    from services.localize.app import _QueryRequest

    photo = bp.jpeg(1600, 1200, quality=98)
    assert len(photo) > 1024 * 1024
    req = httpx.Request("POST", "http://x/", files={"image": ("q.jpg", photo, "image/jpeg")})
    body, ctype = req.read(), req.headers["content-type"]
    plain = anyio.run(_parse, Request, body, ctype)
    ours = anyio.run(_parse, _QueryRequest, body, ctype)
    assert plain.file._rolled  # the default: on disk (an unnamed temporary file)
    assert not ours.file._rolled and isinstance(ours.file._file, io.BytesIO)
    assert ours.file.read() == photo
