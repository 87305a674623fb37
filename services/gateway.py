"""Every service behind one address: what `indoornav serve` runs.

The services stay separate apps (each runs alone with uvicorn); the gateway includes
their routers, so one OpenAPI document at /docs describes the whole API.
"""

from __future__ import annotations

from pathlib import Path

# pycolmap's logging installs C signal handlers that abort the process on SIGTERM; imported
# here, before uvicorn installs its own, a SIGTERM still shuts the service down gracefully
# (and the localiser's matcher processes with it).
import pycolmap  # noqa: F401
from fastapi import FastAPI
from fastapi.responses import HTMLResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles

from services.api.app import router as api_router
from services.api.uploads import router as uploads_router
from services.common import get_records, get_store
from services.dashboard.app import router as dashboard_router
from services.localize.app import LOCALIZERS
from services.localize.app import router as localize_router
from services.route.app import router as route_router
from services.security import checked_lifespan, install

# The mobile client (web/), built by scripts/setup.sh (npm ci && npm run build in web/).
WEB_DIST = Path(__file__).resolve().parents[1] / "web" / "dist"


class _Revalidated(StaticFiles):
    """The client's files, revalidated on every load (cheap with ETags), so a phone picks
    up a new build at once."""

    def file_response(self, *args, **kwargs):
        r = super().file_response(*args, **kwargs)
        r.headers["Cache-Control"] = "no-cache"
        return r


def _mount_mobile(app: FastAPI) -> None:
    if (WEB_DIST / "index.html").exists():
        app.mount("/app", _Revalidated(directory=WEB_DIST, html=True), name="mobile")
        return

    @app.get("/app/", include_in_schema=False)
    def mobile_not_built() -> HTMLResponse:
        return HTMLResponse(
            "<!doctype html><title>indoornav</title><p>The mobile client is not built: run "
            "<code>scripts/setup.sh</code> (or <code>npm ci && npm run build</code> in "
            "<code>web/</code>) and restart the service.</p>",
            status_code=503,
        )


def create_app() -> FastAPI:
    app = FastAPI(
        title="indoornav",
        version="1",
        description="Indoor navigation from smartphone photos: uploads, jobs, maps, "
        "localisation, routes, and the operator dashboard (/dashboard/).",
        # Refuses to start on default secrets outside development; stops the matchers.
        lifespan=checked_lifespan(on_shutdown=LOCALIZERS.close),
    )
    # The mobile client at /app/ (and /app redirected there by the mount).
    _mount_mobile(app)
    # Grouped by service, as they would run apart.
    app.include_router(localize_router)
    app.include_router(route_router)
    app.include_router(api_router)
    app.include_router(uploads_router)
    app.include_router(dashboard_router)

    @app.get("/", include_in_schema=False)
    def root() -> RedirectResponse:
        return RedirectResponse("/dashboard/")

    @app.get("/healthz")
    def healthz() -> dict[str, str]:
        """The store and Redis answer."""
        next(iter(get_store().list("maps/")), None)
        get_records().r.ping()
        return {"status": "ok"}

    return install(app)


app = create_app()
