"""Routes, instruction images and minimaps, answered from cached navigation meshes.

The navigation of a map version is loaded once (services.maps.navigation_of) and the
answer of a route is kept for a while, so that its instruction images and minimap, which
the client fetches next, are drawn from the same route and version.
"""

from __future__ import annotations

import threading
import time
import uuid
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

from fastapi import APIRouter, FastAPI, HTTPException
from fastapi.responses import Response

from contracts.schemas import RouteCreate, RouteEndpoint, RoutePublic
from contracts.storage import ObjectStore
from services import maps as mapdata
from services.common import MapIdDep, MapVersions, StoreDep, VersionsDep
from services.security import Public, checked_lifespan, install

router = APIRouter(prefix="/v1")


@dataclass
class _Kept:
    map_id: str
    version: str
    nav: Any
    route: Any


class RouteCache:
    """The most recent routes, for their images (a bounded LRU, per process)."""

    def __init__(self, size: int = 4096):
        self.size = size
        self._d: OrderedDict[str, _Kept] = OrderedDict()
        self._lock = threading.Lock()

    def put(self, kept: _Kept) -> str:
        rid = uuid.uuid4().hex[:16]
        with self._lock:
            self._d[rid] = kept
            while len(self._d) > self.size:
                self._d.popitem(last=False)
        return rid

    def get(self, map_id: str, rid: str) -> _Kept:
        with self._lock:
            kept = self._d.get(rid)
            if kept is not None:
                self._d.move_to_end(rid)
        if kept is None or kept.map_id != map_id:
            raise HTTPException(
                status_code=404, detail=f"no route {rid!r} (routes are kept for a while only)"
            )
        return kept


ROUTES = RouteCache()


class PhotoSource:
    """Bytes of a map photo by its name as uploaded, from the store (latest set wins)."""

    def __init__(self, store: ObjectStore, map_id: str):
        self.store = store
        self.map_id = map_id
        self._keys: dict[str, str] | None = None

    def _index(self) -> dict[str, str]:
        if self._keys is None:
            keys = {}
            for key in self.store.list(f"maps/{self.map_id}/photos/"):
                keys[key.rsplit("/", 1)[-1]] = key  # sorted keys: later photo sets win
            self._keys = keys
        return self._keys

    def __call__(self, name: str) -> bytes:
        key = self._index().get(name)
        if key is None:
            raise KeyError(name)
        return self.store.get_bytes(key)


def _position(
    end: RouteEndpoint, store: ObjectStore, versions: MapVersions, map_id: str
) -> tuple[float, float, float]:
    if end.position is not None:
        return end.position
    assert end.poi is not None
    return mapdata.find_poi(store, versions, map_id, end.poi).position


@router.post(
    "/maps/{map_id}/route",
    response_model=RoutePublic,
    dependencies=[Public],
    responses={400: {}, 401: {}, 404: {}, 415: {}, 422: {}, 503: {}},
)
def route(
    map_id: MapIdDep, body: RouteCreate, store: StoreDep, versions: VersionsDep
) -> dict[str, Any]:
    """The shortest walkable path with turn-by-turn instructions, images and a minimap."""
    start = _position(body.from_, store, versions, map_id)
    goal = _position(body.to, store, versions, map_id)
    version = versions.require_current(map_id)
    nav = mapdata.navigation_of(versions, map_id)
    t0 = time.perf_counter()
    try:
        r = nav.route(start, goal, heading_deg=body.heading_deg)
    except ValueError as exc:  # RouteError: outside the walkable area, unreachable, ...
        raise HTTPException(status_code=400, detail=str(exc)) from None
    answer = nav.route_answer(r)
    # The query itself, without HTTP and JSON: what the navigation's latency goal is about.
    answer["elapsed_ms"] = round((time.perf_counter() - t0) * 1e3, 3)
    rid = ROUTES.put(_Kept(map_id, version, nav, r))
    base = f"/v1/maps/{map_id}"
    for i, ins in enumerate(answer["instructions"]):
        ins["image_url"] = f"{base}/images/{rid}-{i}" if nav.has_image(r, i) else None
    answer["minimap_url"] = f"{base}/minimaps/{rid}"
    answer["map_version"] = version
    return answer


@router.get(
    "/maps/{map_id}/images/{image_id}",
    response_class=Response,
    responses={200: {"content": {"image/jpeg": {}}}, 404: {}},
)
def instruction_image(
    map_id: MapIdDep, image_id: str, store: StoreDep, versions: VersionsDep
) -> Response:
    """The photo of an instruction's turning point with the path drawn on it (JPEG)."""
    rid, _, idx = image_id.rpartition("-")
    if not rid or not idx.isdigit():
        raise HTTPException(status_code=404, detail=f"no image {image_id!r}")
    kept = ROUTES.get(map_id, rid)
    photos = versions.loaded(map_id, "photos", lambda _b, _v: PhotoSource(store, map_id))[1]
    try:
        jpeg = kept.nav.instruction_image(kept.route, int(idx), photos)
    except (IndexError, KeyError) as exc:
        raise HTTPException(status_code=404, detail=f"no image {image_id!r}: {exc}") from None
    return Response(jpeg, media_type="image/jpeg", headers={"X-Map-Version": kept.version})


@router.get(
    "/maps/{map_id}/minimaps/{minimap_id}",
    response_class=Response,
    responses={200: {"content": {"image/png": {}}}, 404: {}},
)
def minimap(map_id: MapIdDep, minimap_id: str) -> Response:
    """The top view with the route drawn on it (PNG)."""
    kept = ROUTES.get(map_id, minimap_id)
    png = kept.nav.minimap(kept.route)
    return Response(png, media_type="image/png", headers={"X-Map-Version": kept.version})


def create_app() -> FastAPI:
    app = FastAPI(title="indoornav route", version="1", lifespan=checked_lifespan())
    app.include_router(router)
    from services.health import add_healthz

    add_healthz(app)  # 200 only when the store and Redis answer (compose healthchecks)
    return install(app)


app = create_app()
