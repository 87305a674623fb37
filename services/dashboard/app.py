"""The operator dashboard: jobs, one job live, one map's quality.

The pages are static HTML + JavaScript that read the JSON API; this service adds only
what the pages need beyond it: the top view of a map version. (The mobile client is
web/, served at /app/ by the gateway.)
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fastapi import APIRouter, FastAPI
from fastapi.responses import FileResponse, RedirectResponse

from services import maps as mapdata
from services.common import MapIdDep, VersionsDep
from services.security import Operator, checked_lifespan, install

STATIC = Path(__file__).parent / "static"

router = APIRouter()


@router.get(
    "/v1/maps/{map_id}/qa/topview", dependencies=[Operator], responses={401: {}, 403: {}, 404: {}}
)
def topview(map_id: MapIdDep, versions: VersionsDep) -> dict[str, Any]:
    """Top view of the current version: points, cameras and headings, obstacles, and the
    coverage heat map of viewing angles, in plan coordinates (x, z)."""
    return mapdata.top_view(versions, map_id)


def _page(name: str):
    def page() -> FileResponse:
        return FileResponse(
            STATIC / name, media_type="text/html", headers={"Cache-Control": "no-cache"}
        )

    return page


router.add_api_route("/dashboard/", _page("dashboard.html"), include_in_schema=False)
router.add_api_route("/dashboard/jobs/{job_id}", _page("dashboard.html"), include_in_schema=False)
router.add_api_route("/dashboard/maps/{map_id}", _page("dashboard.html"), include_in_schema=False)


@router.get("/dashboard", include_in_schema=False)
def dashboard_slash() -> RedirectResponse:
    return RedirectResponse("/dashboard/")


def create_app() -> FastAPI:
    """The dashboard alone still needs the API it reads: mount it next to services.api."""
    from services.api.app import router as api_router

    app = FastAPI(title="indoornav dashboard", version="1", lifespan=checked_lifespan())
    app.include_router(router)
    app.include_router(api_router)
    from services.health import add_healthz

    add_healthz(app)  # 200 only when the store and Redis answer (compose healthchecks)
    return install(app)


app = create_app()
