"""POST /v1/maps/{map}/localize: where a photo was taken, against the current map version.

One `pipeline.localization.Localizer` per map, loaded once; when a new version is
published the next query swaps it in (`Localizer.swap`), queries in flight finish on the
old one. Only counters and latencies are recorded (services.common.LocStatsDep), never
the photo: it is parsed in memory (never spooled to a temporary file), checked from its
header (format, pixel limit) before the localiser decodes it, and dropped with the
answer. Its file name is not passed on either.
"""

from __future__ import annotations

import logging
import threading
import time
from contextlib import aclosing
from pathlib import Path
from typing import Annotated, Any

import redis
from fastapi import APIRouter, Depends, FastAPI, File, Form, HTTPException, Request, UploadFile
from fastapi.routing import APIRoute
from python_multipart.multipart import parse_options_header
from starlette.formparsers import MultiPartException, MultiPartParser

from contracts import mapstore
from contracts.schemas import LocalizePublic
from pipeline.imagecheck import PhotoRejected, inspect_photo
from services.common import (
    LocStatsDep,
    MapIdDep,
    MapVersions,
    NotAvailable,
    SettingsDep,
    VersionsDep,
)
from services.security import Public, checked_lifespan, install, localize_rate_limit

log = logging.getLogger("indoornav.localize")


class _InMemoryParser(MultiPartParser):
    # Starlette spools a file part over 1 MB to a temporary file; a query photo must
    # never touch the disk, and the request is bounded by INDOORNAV_MAX_QUERY_BYTES.
    spool_max_size = 1 << 62


class _QueryRequest(Request):
    async def _get_form(self, *, max_files=1000, max_fields=1000, max_part_size=1024 * 1024):
        if self._form is None:
            ctype, _ = parse_options_header(self.headers.get("Content-Type"))
            if ctype != b"multipart/form-data":
                return await super()._get_form(
                    max_files=max_files, max_fields=max_fields, max_part_size=max_part_size
                )
            try:
                async with aclosing(self.stream()) as stream:
                    parser = _InMemoryParser(
                        self.headers, stream, max_files=2, max_fields=8, max_part_size=4096
                    )
                    self._form = await parser.parse()
            except MultiPartException as exc:
                raise HTTPException(status_code=400, detail=exc.message) from None
        return self._form


class _InMemoryRoute(APIRoute):
    def get_route_handler(self):
        handler = super().get_route_handler()

        async def in_memory(request: Request):
            return await handler(_QueryRequest(request.scope, request.receive))

        return in_memory


router = APIRouter(prefix="/v1", route_class=_InMemoryRoute)

# Part types a phone or a browser may declare for a photo.
_IMAGE_TYPES = {"", "image/jpeg", "image/jpg", "image/pjpeg", "image/png", "image/heic",
                "image/heif", "application/octet-stream"}  # fmt: skip
_STATUS = {"empty": 400, "not_image": 415, "wrong_type": 415, "too_many_pixels": 413,
           "too_small": 400, "corrupt": 400}  # fmt: skip


class Localizers:
    """One Localizer per map, swapped to the current version on the next query."""

    def __init__(self) -> None:
        self._by_map: dict[str, Any] = {}
        self._lock = threading.Lock()
        self._map_locks: dict[str, threading.Lock] = {}

    def get(self, versions: MapVersions, map_id: str):
        try:
            from pipeline.localization.index import index_is_current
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
            if not index_is_current(bundle):
                # Published before this index schema: rebuilt here, from the database.
                bundle = versions.with_files(map_id, version, [mapstore.DATABASE])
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


def _record(stats, map_id: str, **kw) -> None:
    """Statistics are best effort: a query is answered even while Redis is away."""
    try:
        stats.record(map_id, **kw)
    except redis.RedisError as exc:
        log.warning("localisation statistics of map %s not recorded: %s", map_id, exc)


def _check_query(image: UploadFile, max_bytes: int, max_pixels: int) -> bytes:
    declared = (image.content_type or "").split(";")[0].strip().lower()
    if declared not in _IMAGE_TYPES:
        raise HTTPException(
            status_code=415,
            detail=f"sent as {declared!r}: the image goes as image/jpeg or image/png",
        )
    data = image.file.read(max_bytes + 1)
    if len(data) > max_bytes:
        raise HTTPException(status_code=413, detail=f"image over the limit of {max_bytes} bytes")
    try:
        # The header only: the localiser decodes the photo once, in its worker.
        inspect_photo(data, max_pixels=max_pixels, decode=False)
    except PhotoRejected as exc:
        raise HTTPException(status_code=_STATUS[exc.problem], detail=exc.message) from None
    return data


def _with_focal(data: bytes, focal_35mm: float) -> bytes:
    """The photo with the form's focal length as its EXIF FocalLengthIn35mmFilm, where the
    localiser reads every photo's (pipeline.exif): a JPEG's pixels are kept byte for byte.
    The 35 mm equivalent does not change when a photo is scaled, so the web client sends
    its original's with the copy it shrank (docs/mobile.md)."""
    from pipeline.exif import with_focal_35mm

    try:
        return with_focal_35mm(data, focal_35mm)
    except Exception as exc:  # bytes with a photo's header but no photo
        raise HTTPException(status_code=400, detail=f"unreadable image: {exc}") from None


@router.post(
    "/maps/{map_id}/localize",
    response_model=LocalizePublic,
    response_model_exclude_none=True,
    dependencies=[Public, Depends(localize_rate_limit)],
    responses={400: {}, 401: {}, 404: {}, 413: {}, 415: {}, 429: {}, 503: {}},
)
def localize(
    map_id: MapIdDep,
    versions: VersionsDep,
    stats: LocStatsDep,
    settings: SettingsDep,
    image: Annotated[UploadFile, File(description="a JPEG, PNG or HEIC photo")],
    focal_35mm: Annotated[
        float | None,
        Form(
            gt=0,
            le=65535,
            description="the 35 mm equivalent focal length (mm, EXIF FocalLengthIn35mmFilm) "
            "of the camera, for a photo that lost its EXIF when it was resized; "
            "it replaces what the photo's EXIF says",
        ),
    ] = None,
) -> dict[str, Any]:
    """Position and heading of the camera that took the photo, or found=false and why."""
    t0 = time.perf_counter()
    try:
        data = _check_query(image, settings.max_query_bytes, settings.max_image_pixels)
        if focal_35mm is not None:
            data = _with_focal(data, focal_35mm)
        loc = LOCALIZERS.get(versions, map_id)
        try:
            answer = loc.localize(data)
        except ValueError as exc:  # BadImage: bytes with a photo's header but no photo
            raise HTTPException(status_code=400, detail=f"unreadable image: {exc}") from None
    except HTTPException as exc:
        if exc.status_code < 500 and exc.status_code != 404:
            _record(stats, map_id, found=None, latency_ms=(time.perf_counter() - t0) * 1e3)
        raise
    _record(
        stats,
        map_id,
        found=bool(answer.get("found")),
        latency_ms=(time.perf_counter() - t0) * 1e3,
        inliers=answer.get("inliers"),
        reason=answer.get("reason"),
        map_version=answer.get("map_version"),
    )
    return answer


def create_app() -> FastAPI:
    app = FastAPI(
        title="indoornav localize",
        version="1",
        lifespan=checked_lifespan(on_shutdown=LOCALIZERS.close),  # stops the matchers
    )
    app.include_router(router)
    from services.health import add_healthz

    add_healthz(app)  # 200 only when the store and Redis answer (compose healthchecks)
    return install(app)


app = create_app()
