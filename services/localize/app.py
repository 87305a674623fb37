"""POST /v1/maps/{map}/localize: where a photo was taken, against the current map version.

One `pipeline.localization.Localizer` per map, loaded once; when a new version is
published the next query swaps it in (`Localizer.swap`), queries in flight finish on the
old one. Only counters and latencies are recorded (services.common.LocStatsDep), never
the photo.
"""

from __future__ import annotations

import threading
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, FastAPI, File, HTTPException, UploadFile

from contracts.schemas import LocalizePublic
from services.common import LocStatsDep, MapIdDep, MapVersions, NotAvailable, VersionsDep

router = APIRouter(prefix="/v1")

_MAX_BYTES = 25 * 1024 * 1024
_MAGIC = (b"\xff\xd8\xff", b"\x89PNG\r\n\x1a\n")


class Localizers:
    """One Localizer per map, swapped to the current version on the next query."""

    def __init__(self) -> None:
        self._by_map: dict[str, Any] = {}
        self._lock = threading.Lock()
        self._map_locks: dict[str, threading.Lock] = {}

    def get(self, versions: MapVersions, map_id: str):
        try:
            from pipeline.localization.localizer import Localizer
        except ImportError as exc:
            raise NotAvailable("localisation", str(exc)) from None
        version = versions.require_current(map_id)
        loc = self._by_map.get(map_id)
        if loc is not None and loc.map_version == version:
            return loc
        with self._lock:
            lock = self._map_locks.setdefault(map_id, threading.Lock())
        with lock:  # one load per map at a time; others keep answering from the old one
            loc = self._by_map.get(map_id)
            if loc is not None and loc.map_version == version:
                return loc
            bundle: Path = versions.bundle_dir(map_id, version)
            if loc is None:
                loc = Localizer(bundle, map_version=version)
                self._by_map[map_id] = loc
            else:
                loc.swap(bundle, map_version=version)
            return loc

    def close(self) -> None:
        for loc in self._by_map.values():
            state = getattr(loc, "_state", None)
            loc.close()
            # close() retires the matcher pool on a daemon thread; at shutdown wait for it,
            # or the matcher processes outlive the service.
            if state is not None:
                state.pool.shutdown()
        self._by_map.clear()


LOCALIZERS = Localizers()


@router.post(
    "/maps/{map_id}/localize",
    response_model=LocalizePublic,
    response_model_exclude_none=True,
    responses={400: {}, 404: {}, 413: {}, 415: {}, 503: {}},
)
def localize(
    map_id: MapIdDep,
    versions: VersionsDep,
    stats: LocStatsDep,
    image: Annotated[UploadFile, File(description="a JPEG or PNG photo")],
) -> dict[str, Any]:
    """Position and heading of the camera that took the photo, or found=false and why."""
    t0 = time.perf_counter()
    data = image.file.read(_MAX_BYTES + 1)
    try:
        if not data:
            raise HTTPException(status_code=400, detail="empty image")
        if len(data) > _MAX_BYTES:
            raise HTTPException(status_code=413, detail=f"image larger than {_MAX_BYTES} bytes")
        if not data.startswith(_MAGIC):
            raise HTTPException(status_code=415, detail="the image must be a JPEG or PNG")
        loc = LOCALIZERS.get(versions, map_id)
        try:
            answer = loc.localize(data, name=image.filename)
        except ValueError as exc:  # BadImage: bytes with a photo's header but no photo
            raise HTTPException(status_code=400, detail=f"unreadable image: {exc}") from None
    except HTTPException as exc:
        if exc.status_code < 500 and exc.status_code != 404:
            stats.record(map_id, found=None, latency_ms=(time.perf_counter() - t0) * 1e3)
        raise
    stats.record(
        map_id,
        found=bool(answer.get("found")),
        latency_ms=(time.perf_counter() - t0) * 1e3,
        inliers=answer.get("inliers"),
        reason=answer.get("reason"),
        map_version=answer.get("map_version"),
    )
    return answer


@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    yield
    LOCALIZERS.close()  # stops the matcher processes


def create_app() -> FastAPI:
    app = FastAPI(title="indoornav localize", version="1", lifespan=lifespan)
    app.include_router(router)
    return app


app = create_app()
