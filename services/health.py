"""`/healthz` for every service: 200 only when the object store and Redis answer.

Each service's `create_app` calls `add_healthz(app)`, so the compose healthchecks (and a
load balancer) can ask any of them, alone or behind the gateway, the same question. A
store or Redis that does not answer raises StorageError or a Redis error, which
`services.security.install` turns into a 503.
"""

from __future__ import annotations

from fastapi import FastAPI

from services.common import get_records, get_store

PROBE_KEY = "healthz-probe"


def healthz() -> dict[str, str]:
    """The store and Redis answer."""
    # One HEAD request (a key nobody writes), not a listing: its cost does not grow with
    # the store, and it still needs the server, the bucket and the account to answer.
    get_store().exists(PROBE_KEY)
    get_records().r.ping()
    return {"status": "ok"}


def add_healthz(app: FastAPI) -> FastAPI:
    """Adds GET /healthz to `app` (once: an app that has one keeps it)."""
    if not any(getattr(r, "path", None) == "/healthz" for r in app.routes):
        app.add_api_route("/healthz", healthz, methods=["GET"], tags=["health"])
    return app
