"""Photo-set uploads, jobs, maps, POIs and exports (DESIGN.md HTTP API), plus what
operators need beyond it: cancelling and retrying jobs, deleting a map.

Who may call what is services/security.py's: uploads need the upload token, job control,
POIs and deletion the operator token, the public reads are open or need the API key.
"""

from __future__ import annotations

import csv
import io
import logging
import math
import unicodedata
import uuid
from typing import Annotated, Literal

from fastapi import APIRouter, FastAPI, File, Form, HTTPException, UploadFile
from fastapi.responses import FileResponse, JSONResponse, Response

from contracts import mapstore
from contracts.queue import QueueUnavailable
from contracts.schemas import (
    ConnectorCreate,
    ConnectorList,
    ConnectorPublic,
    JobList,
    JobPublic,
    MakeCurrent,
    MapList,
    MapPublic,
    MapVersionPublic,
    MergeCreate,
    MergeJobMessage,
    NavigationJobMessage,
    PhotoRefused,
    PhotosetAccepted,
    PoiCreate,
    PoiList,
    PoiPublic,
)
from contracts.settings import get_settings
from contracts.storage import NotFound, StorageError
from pipeline.changes import counts as change_counts
from pipeline.exif import shrink_photo
from pipeline.imagecheck import PhotoRejected, inspect_photo
from services import maps as mapdata
from services.common import (
    LocStatsDep,
    MapIdDep,
    QueueDep,
    RecordsDep,
    SettingsDep,
    StoreDep,
    VersionsDep,
    map_exists,
)
from services.security import Contributor, Operator, Public, checked_lifespan, install

log = logging.getLogger("indoornav.api")

router = APIRouter(prefix="/v1")

_MAX_PHOTOS = 5000
_MAX_NAME = 200
_PHOTO_SUFFIXES = {".jpg": "JPEG", ".jpeg": "JPEG", ".png": "PNG", ".heic": "HEIF",
                   ".heif": "HEIF"}  # fmt: skip
# Part types a phone or a browser may declare for a photo; anything else is refused.
_PHOTO_TYPES = {"", "image/jpeg", "image/jpg", "image/pjpeg", "image/png", "image/heic",
                "image/heif", "application/octet-stream"}  # fmt: skip
# HTTP status of each reason pipeline.imagecheck gives for refusing a photo.
_STATUS = {"empty": 400, "not_image": 415, "wrong_type": 415, "too_many_pixels": 413,
           "too_small": 400, "corrupt": 400}  # fmt: skip


class _Refused(Exception):
    def __init__(self, status: int, reason: str):
        self.status, self.reason = status, reason


def _photo_name(raw: str) -> str:
    """The photo's file name as uploaded, which must be a plain name: it becomes part of
    an object key and is what a GCP file refers to."""
    if not raw:
        raise _Refused(400, "no file name")
    if "/" in raw or "\\" in raw or raw in (".", "..") or raw.startswith("."):
        raise _Refused(
            400, "a plain file name is needed, without directories ('/', '\\', '..') "
            "or a leading '.'"
        )  # fmt: skip
    if len(raw) > _MAX_NAME or any(unicodedata.category(c).startswith("C") for c in raw):
        raise _Refused(400, f"a file name has at most {_MAX_NAME} printable characters")
    suffix = "." + raw.rsplit(".", 1)[-1].lower() if "." in raw else ""
    if suffix not in _PHOTO_SUFFIXES:
        raise _Refused(
            415, "only JPEG and PNG photos, and HEIC, are accepted "
            "(.jpg, .jpeg, .png, .heic, .heif)"
        )  # fmt: skip
    return raw


def _check_photo(
    name: str, up: UploadFile, max_bytes: int, max_pixels: int, max_long_side: int | None = None
) -> list[str]:
    """The photo's warnings; raises _Refused with the reason it cannot be used. A photo
    over the long-side limit (INDOORNAV_MAX_PHOTO_LONG_SIDE unless given), or HEIC, is
    replaced in `up` by its scaled JPEG/PNG (`_scale_photo`)."""
    declared = (up.content_type or "").split(";")[0].strip().lower()
    if declared not in _PHOTO_TYPES:
        raise _Refused(
            415, f"sent as {declared!r}: photos go as image/jpeg, image/png or image/heic"
        )
    up.file.seek(0)
    data = up.file.read(max_bytes + 1)
    if len(data) > max_bytes:
        raise _Refused(413, f"over the limit of {max_bytes} bytes per photo")
    expect = _PHOTO_SUFFIXES["." + name.rsplit(".", 1)[-1].lower()]
    try:
        info = inspect_photo(data, max_pixels=max_pixels, expect=expect)  # type: ignore[arg-type]
    except PhotoRejected as exc:
        raise _Refused(_STATUS[exc.problem], exc.message) from None
    if max_long_side is None:
        max_long_side = get_settings().max_photo_long_side
    notes = _scale_photo(up, data, info, max_long_side)
    return [f"{name}: {w}" for w in info.warnings + notes]


def _scale_photo(up: UploadFile, data: bytes, info, max_long_side: int) -> list[str]:
    """Store a large original once at `max_long_side` (0: as uploaded), and HEIC as JPEG:
    decoded upright, scaled, encoded again, its EXIF kept true to the new pixels
    (Orientation 1, focal plane resolution scaled; the 35 mm equivalent does not change).
    The photo keeps its name (a GCP file refers to it); `up` then holds the new bytes,
    which is what the store gets. A photo within the limit is stored byte for byte, with
    its Orientation tag, which mapping honours."""
    try:
        scaled = shrink_photo(data, max_long_side)
    except Exception as exc:  # it passed inspect_photo: a decoder's hiccup, refused alike
        raise _Refused(400, f"cannot be scaled ({type(exc).__name__}: {exc})") from None
    if scaled is None:
        return []
    out, fmt = scaled
    up.file.seek(0)
    up.file.truncate()
    up.file.write(out)
    up.file.seek(0)
    up.size = len(out)
    w, h = info.width, info.height
    note = "converted from HEIC to JPEG" if info.format == "HEIF" else f"stored as {fmt}"
    if max(w, h) > max_long_side > 0:
        note += f", {w}x{h} scaled to a long side of {max_long_side} px"
    return [note]


def _check_gcp(data: bytes) -> None:
    """Refuse a GCP file that does not follow DESIGN.md (`image,x,y,z`) before queueing."""
    try:
        rows = list(csv.reader(io.StringIO(data.decode("utf-8-sig"))))
    except (UnicodeDecodeError, csv.Error):
        raise HTTPException(status_code=400, detail="gcp: not a UTF-8 CSV file") from None
    if not rows or [c.strip() for c in rows[0]] != ["image", "x", "y", "z"]:
        raise HTTPException(status_code=400, detail="gcp: the header must be image,x,y,z")
    for i, row in enumerate(rows[1:], start=2):
        if not row:
            continue
        try:
            if len(row) != 4 or not all(math.isfinite(float(v)) for v in row[1:]):
                raise ValueError
        except ValueError:
            raise HTTPException(
                status_code=400, detail=f"gcp line {i}: expected image,x,y,z with numbers"
            ) from None


def _read_gcp(gcp: UploadFile, limit: int) -> bytes:
    data = gcp.file.read(limit + 1)
    if len(data) > limit:
        raise HTTPException(status_code=413, detail=f"gcp: over the limit of {limit} bytes")
    _check_gcp(data)
    return data


def _check_set(photos: list[UploadFile]) -> None:
    """An empty set, one over the limit or with repeated names is refused whole (400)."""
    if not photos:
        raise HTTPException(status_code=400, detail="no photos in the upload")
    if len(photos) > _MAX_PHOTOS:
        raise HTTPException(status_code=400, detail=f"at most {_MAX_PHOTOS} photos per set")
    raw_names = [p.filename or "" for p in photos]
    dupes = sorted({n for n in raw_names if n and raw_names.count(n) > 1})
    if dupes:
        raise HTTPException(status_code=400, detail=f"duplicate photo names: {dupes[:5]}")


def _checked_photos(
    photos: list[UploadFile], settings
) -> tuple[list[tuple[str, UploadFile]], list[PhotoRefused], list[str]]:
    """(name, photo) of each photo the set may keep, those refused with their reason and
    status, and warnings. A set with no usable photo is refused whole (its first photo's
    4xx), before anything is stored."""
    raw_names = [p.filename or "" for p in photos]
    good: list[tuple[str, UploadFile]] = []
    refused: list[PhotoRefused] = []
    notes: list[str] = []
    for raw, up in zip(raw_names, photos, strict=True):
        try:
            name = _photo_name(raw)
            notes += _check_photo(name, up, settings.max_photo_bytes, settings.max_image_pixels)
            good.append((name, up))
        except _Refused as r:
            # The name as sent, cut and printable: it is shown, never used as a path.
            shown = raw[:_MAX_NAME].encode("unicode_escape").decode("ascii")
            refused.append(PhotoRefused(name=shown, status=r.status, reason=r.reason))
    if not good:
        shown = "; ".join(f"{r.name}: {r.reason}" for r in refused[:10])
        more = f"; and {len(refused) - 10} more" if len(refused) > 10 else ""
        raise HTTPException(
            status_code=refused[0].status,
            detail=f"no usable photo in the upload, nothing was stored: {shown}{more}",
        )
    return good, refused, notes


def _reader(up: UploadFile):
    def read() -> bytes:
        up.file.seek(0)
        return up.file.read()

    return read


@router.post(
    "/maps/{map_id}/photosets",
    status_code=202,
    response_model=PhotosetAccepted,
    dependencies=[Contributor],
    responses={400: {}, 401: {}, 403: {}, 409: {}, 413: {}, 415: {}, 503: {}},
)
def upload_photoset(
    map_id: MapIdDep,
    store: StoreDep,
    queue: QueueDep,
    settings: SettingsDep,
    photos: Annotated[list[UploadFile], File(description="the photos, in capture order")],
    gcp: Annotated[UploadFile | None, File(description="CSV image,x,y,z")] = None,
    mode: Annotated[Literal["build", "grow", "refresh"], Form()] = "build",
) -> JSONResponse:
    """Store a photo set durably, then queue a build or grow job for it.

    Each photo is checked first (a plain file name, JPEG or PNG by its content, within
    the size and pixel limits, decodable to the end). A photo that fails is refused,
    with its reason and status in `refused`, and the rest of the set is taken; when no
    photo is left the answer is that 4xx, and nothing is stored."""
    _check_set(photos)
    if mode in ("grow", "refresh") and mapstore.current(store, map_id) is None:
        raise HTTPException(
            status_code=409,
            detail=f"map {map_id!r} has no published version to {mode}: upload with mode=build",
        )
    gcp_bytes = _read_gcp(gcp, settings.max_body_bytes) if gcp is not None else None
    good, refused, notes = _checked_photos(photos, settings)

    # Every photo is in the store before the 202: a worker that starts later, or again
    # after a crash, finds the whole set. If the store or the queue fails part-way, the
    # answer is a 503 and no job id: nothing is acknowledged that is not stored.
    msg = None
    try:
        msg = mapstore.accept_photoset(
            store, map_id, mode, [mapstore.Photo(name, _reader(up)) for name, up in good],
            gcp=gcp_bytes, refused=[r.model_dump() for r in refused],
        )  # fmt: skip
        queue.submit(mode, map_id, msg, job_id=msg.job_id)
    except (StorageError, QueueUnavailable) as exc:
        what = "object store" if isinstance(exc, StorageError) else "job queue"
        log.warning("upload to map %s refused: %s unavailable: %s", map_id, what, exc)
        if msg is not None:  # stored, but no job: take the set back
            mapstore.forget_photoset(store, msg)
        raise HTTPException(
            status_code=503,
            detail=f"the {what} is unavailable, the photo set was not accepted "
            f"(send it again later): {exc}",
            headers={"Retry-After": "10"},
        ) from None
    body = PhotosetAccepted(
        job_id=msg.job_id,
        map_id=map_id,
        photoset_id=msg.photoset_id,
        mode=mode,
        photos=len(msg.photo_keys),
        job_url=f"/v1/jobs/{msg.job_id}",
        refused=refused,
        warnings=notes,
    )
    return JSONResponse(status_code=202, content=body.model_dump(mode="json"))


@router.post(
    "/maps/{map_id}/navigation",
    status_code=202,
    dependencies=[Operator],
    responses={401: {}, 403: {}, 404: {}, 503: {}},
)
def rebuild_navigation(map_id: MapIdDep, store: StoreDep, queue: QueueDep) -> JSONResponse:
    """Rebuild the navigation artefacts of the current version as a new map version."""
    if mapstore.current(store, map_id) is None:
        raise HTTPException(status_code=404, detail=f"map {map_id!r} has no published version")
    job_id = uuid.uuid4().hex
    return _queued(queue, "navigation", NavigationJobMessage(job_id=job_id, map_id=map_id))


def _queued(queue, kind: str, msg) -> JSONResponse:
    """Queue a job message; 202 with where to watch the job, 503 when the queue is down."""
    try:
        queue.submit(kind, msg.map_id, msg, job_id=msg.job_id)
    except QueueUnavailable as exc:
        raise HTTPException(status_code=503, detail=str(exc)) from None
    return JSONResponse(
        status_code=202, content={"job_id": msg.job_id, "job_url": f"/v1/jobs/{msg.job_id}"}
    )


@router.post(
    "/maps/{map_id}/merge",
    status_code=202,
    dependencies=[Operator],
    responses={401: {}, 403: {}, 404: {}, 409: {}, 422: {}, 503: {}},
)
def merge_maps(
    map_id: MapIdDep, body: MergeCreate, store: StoreDep, queue: QueueDep
) -> JSONResponse:
    """Merge two maps built apart into the new map {map_id}: the second map's photos join
    the first map's model and frame, both maps' GCPs are kept, navigation is rebuilt. The
    job fails with the reason when the maps share no overlap (or too little of it)."""
    if map_id in body.maps:
        raise HTTPException(status_code=422, detail="merge into a new map id, not one of the two")
    for m in body.maps:
        if mapstore.current(store, m) is None:
            raise HTTPException(status_code=404, detail=f"map {m!r} has no published version")
    # A map with a version or photos is someone's map; a refused merge leaves neither.
    if mapstore.current(store, map_id) is not None or mapstore.photo_keys(store, map_id):
        raise HTTPException(
            status_code=409, detail=f"map {map_id!r} exists already: merge into a new map id"
        )
    msg = MergeJobMessage(job_id=uuid.uuid4().hex, map_id=map_id, sources=body.maps)
    return _queued(queue, "merge", msg)


@router.get("/jobs", response_model=JobList, dependencies=[Operator])
def list_jobs(records: RecordsDep, map: str | None = None, limit: int = 50) -> JobList:
    """The most recent jobs first (optionally of one map)."""
    return JobList(jobs=records.list(limit=min(max(limit, 1), 500), map_id=map))


@router.get(
    "/jobs/{job_id}",
    response_model=JobPublic,
    dependencies=[Contributor],
    responses={401: {}, 403: {}, 404: {}},
)
def get_job(job_id: str, records: RecordsDep) -> JobPublic:
    """State, stage, progress (0..1), log lines and the result or the reason of a failure."""
    job = records.get(job_id)
    if job is None:
        raise HTTPException(status_code=404, detail=f"no job {job_id!r}")
    return job


@router.get("/maps", response_model=MapList, dependencies=[Public])
def list_maps(store: StoreDep) -> MapList:
    """Every map that has photos or versions."""
    return MapList(maps=mapdata.map_ids(store))


@router.get(
    "/maps/{map_id}",
    response_model=MapPublic,
    dependencies=[Contributor],
    responses={401: {}, 403: {}, 404: {}},
)
def get_map(
    map_id: MapIdDep, store: StoreDep, versions: VersionsDep, loc: LocStatsDep
) -> MapPublic:
    """Versions and statistics: photos registered / uploaded, points, fragments, metric."""
    if not map_exists(store, map_id):
        raise HTTPException(status_code=404, detail=f"no map {map_id!r}")
    current = mapdata.current_version(store, map_id)
    out = []
    for v in mapdata.version_ids(store, map_id):
        try:
            ch = mapdata.version_changes(store, map_id, v)
        except NotFound:  # deleted meanwhile
            continue
        out.append(
            MapVersionPublic(
                version=v, current=v == current, summary=mapdata.summary(store, map_id, v),
                parent=ch["parent"], changes=change_counts(ch),
            )
        )  # fmt: skip
    photos = mapdata.photo_keys(store, map_id)
    stats = next((v.summary for v in out if v.current), {})
    return MapPublic(
        map_id=map_id,
        current_version=current,
        versions=out,
        stats=stats,
        photos_uploaded=len(photos),
        photosets=sorted({mapstore.photoset_of(k) for k in photos}),
        localization=loc.get(map_id),
        history=mapstore.history(store, map_id),
    )


@router.get(
    "/maps/{map_id}/versions/{version}/changes",
    dependencies=[Contributor],
    responses={401: {}, 403: {}, 404: {}},
)
def get_version_changes(map_id: MapIdDep, version: str, store: StoreDep) -> JSONResponse:
    """What a version added and retired against the version it came from: photo names,
    obstacle counts and areas, and the added and removed footprints as GeoJSON geometries
    (x, z in metres)."""
    try:
        v = MakeCurrent(version=version).version_id()
        return JSONResponse(mapdata.version_changes(store, map_id, v))
    except (ValueError, NotFound):
        detail = f"map {map_id!r} has no version {version!r}"
        raise HTTPException(status_code=404, detail=detail) from None


@router.post(
    "/maps/{map_id}/current",
    response_model=MapPublic,
    dependencies=[Operator],
    responses={401: {}, 403: {}, 404: {}, 409: {}, 422: {}},
)
def make_current(
    map_id: MapIdDep, body: MakeCurrent, store: StoreDep, versions: VersionsDep, loc: LocStatsDep
) -> MapPublic:
    """Make an earlier (or a later) complete version current again: a rollback. Refused
    with 409 while a job holds the map (it would publish over the choice); the servers
    answer from the chosen version within their poll interval, and a later grow starts
    from it."""
    try:
        version = body.version_id()
    except ValueError as exc:
        raise HTTPException(status_code=422, detail=str(exc)) from None
    if not map_exists(store, map_id):
        raise HTTPException(status_code=404, detail=f"no map {map_id!r}")
    lock = mapstore.MapLock(store, map_id, f"rollback-{uuid.uuid4().hex[:8]}", what="rollback",
                            lease_s=30.0)  # fmt: skip
    try:
        lock.acquire()
    except mapstore.MapBusy as busy:
        raise HTTPException(status_code=409, detail=str(busy)) from None
    try:
        event = mapstore.make_current(store, map_id, version, by="operator")
    except NotFound as exc:
        raise HTTPException(status_code=404, detail=str(exc)) from None
    finally:
        lock.release()
    log.info("map %s: version %s made current (was %s)", map_id, version, event["previous"])
    return get_map(map_id, store, versions, loc)


@router.get("/maps/{map_id}/pois", response_model=PoiList, dependencies=[Public])
def get_pois(map_id: MapIdDep, store: StoreDep, versions: VersionsDep) -> PoiList:
    """Named destinations: those the map derives and those operators added."""
    return PoiList(pois=mapdata.pois(store, versions, map_id))


@router.post(
    "/maps/{map_id}/pois",
    status_code=201,
    response_model=PoiPublic,
    dependencies=[Operator],
    responses={401: {}, 403: {}, 404: {}},
)
def add_poi(map_id: MapIdDep, poi: PoiCreate, store: StoreDep) -> PoiPublic:
    """Add or replace an operator's named destination."""
    if not map_exists(store, map_id):
        raise HTTPException(status_code=404, detail=f"no map {map_id!r}")
    return mapdata.put_operator_poi(store, map_id, poi)


@router.get("/maps/{map_id}/connectors", response_model=ConnectorList, dependencies=[Public])
def get_connectors(map_id: MapIdDep, store: StoreDep, versions: VersionsDep) -> ConnectorList:
    """The ways between floors: stairs found from the photos, and the operators' (lifts)."""
    return ConnectorList(connectors=mapdata.connectors(store, versions, map_id))


@router.post(
    "/maps/{map_id}/connectors",
    status_code=201,
    response_model=ConnectorPublic,
    dependencies=[Operator],
    responses={401: {}, 403: {}, 404: {}},
)
def add_connector(map_id: MapIdDep, c: ConnectorCreate, store: StoreDep) -> ConnectorPublic:
    """Add or replace an operator's connector between two floors (a lift; stairs the
    photos missed); routes use it from the next request on."""
    if not map_exists(store, map_id):
        raise HTTPException(status_code=404, detail=f"no map {map_id!r}")
    return mapdata.put_operator_connector(store, map_id, c)


@router.delete(
    "/maps/{map_id}/connectors/{connector_id}",
    status_code=204,
    dependencies=[Operator],
    responses={401: {}, 403: {}, 404: {}},
)
def delete_connector(map_id: MapIdDep, connector_id: str, store: StoreDep) -> Response:
    """Remove an operator's connector (found stairs come back with the next build)."""
    if not mapdata.delete_operator_connector(store, map_id, connector_id):
        raise HTTPException(
            status_code=404, detail=f"map {map_id!r} has no operator connector {connector_id!r}"
        )
    return Response(status_code=204)


# --- operators: job control and deleting maps ------------------------------------------


def _job_or_404(records, job_id: str) -> JobPublic:
    job = records.get(job_id)
    if job is None:
        raise HTTPException(status_code=404, detail=f"no job {job_id!r}")
    return job


@router.post(
    "/jobs/{job_id}/cancel",
    response_model=JobPublic,
    dependencies=[Operator],
    responses={401: {}, 403: {}, 404: {}, 409: {}},
)
def cancel_job(job_id: str, records: RecordsDep) -> JobPublic:
    """Cancel a queued or running job: it is dropped, or stops at its next step, and
    publishes nothing."""
    job = _job_or_404(records, job_id)
    if job.state in ("succeeded", "failed"):
        raise HTTPException(status_code=409, detail=f"job {job_id} already {job.state}")
    records.cancel(job_id)
    return _job_or_404(records, job_id)


@router.post(
    "/jobs/{job_id}/retry",
    status_code=202,
    response_model=JobPublic,
    dependencies=[Operator],
    responses={401: {}, 403: {}, 404: {}, 409: {}, 503: {}},
)
def retry_job(job_id: str, records: RecordsDep, queue: QueueDep) -> JobPublic:
    """Queue a failed (or cancelled) job again; steps it had finished are not redone."""
    job = _job_or_404(records, job_id)
    if job.state != "failed":
        raise HTTPException(
            status_code=409, detail=f"job {job_id} is {job.state}: only a failed job is retried"
        )
    try:
        queue.retry(job)
    except ValueError as exc:
        raise HTTPException(status_code=409, detail=str(exc)) from None
    return _job_or_404(records, job_id)


@router.delete(
    "/maps/{map_id}",
    dependencies=[Operator],
    responses={401: {}, 403: {}, 404: {}, 409: {}, 503: {}},
)
def delete_map(map_id: MapIdDep, store: StoreDep, records: RecordsDep) -> dict:
    """Delete a map: its versions, photos, photo sets and POIs. Refused while one of its
    jobs is queued or running (cancel it first)."""
    if not map_exists(store, map_id):
        raise HTTPException(status_code=404, detail=f"no map {map_id!r}")
    busy = [j.job_id for j in records.list(limit=500, map_id=map_id)
            if j.state in ("queued", "running")]  # fmt: skip
    if busy:
        raise HTTPException(
            status_code=409,
            detail=f"map {map_id!r} has {len(busy)} job(s) queued or running "
            f"({', '.join(busy[:3])}): cancel them first",
        )
    n = mapstore.delete_map(store, map_id)
    log.info("map %s deleted (%d objects)", map_id, n)
    return {"map_id": map_id, "deleted_objects": n}


_EXPORTS = {
    "floorplan.geojson": "application/geo+json",
    "navmesh.obj": "model/obj",
    "cloud.ply": "application/octet-stream",
}


def _export_route(export_name: str, media_type: str):
    def get_export(map_id: MapIdDep, versions: VersionsDep) -> FileResponse:
        version, path = mapdata.export_file(versions, map_id, export_name)
        return FileResponse(
            path,
            media_type=media_type,
            filename=f"{map_id}-{version}-{export_name}",
            headers={"X-Map-Version": version},
        )

    get_export.__name__ = "get_" + export_name.replace(".", "_")
    get_export.__doc__ = f"The current map version's {export_name}."
    router.add_api_route(
        f"/maps/{{map_id}}/{export_name}",
        get_export,
        methods=["GET"],
        response_class=FileResponse,
        dependencies=[Public],
        responses={404: {}, 503: {}},
    )


for _name, _media in _EXPORTS.items():
    _export_route(_name, _media)


def create_app() -> FastAPI:
    app = FastAPI(title="indoornav api", version="1", lifespan=checked_lifespan())
    app.include_router(router)
    from services.api.uploads import router as uploads_router  # resumable uploads

    app.include_router(uploads_router)
    from services.health import add_healthz

    add_healthz(app)  # 200 only when the store and Redis answer (compose healthchecks)
    return install(app)


app = create_app()
