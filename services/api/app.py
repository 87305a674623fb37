"""Photo-set uploads, jobs, maps, POIs and exports (DESIGN.md HTTP API)."""

from __future__ import annotations

import csv
import io
import json
import time
import uuid
from pathlib import PurePosixPath
from typing import Annotated, Literal

from fastapi import APIRouter, FastAPI, File, Form, HTTPException, UploadFile
from fastapi.responses import FileResponse, JSONResponse

from contracts.queue import QueueUnavailable
from contracts.schemas import (
    BuildJobMessage,
    JobList,
    JobPublic,
    MapList,
    MapPublic,
    MapVersionPublic,
    NavigationJobMessage,
    PhotosetAccepted,
    PoiCreate,
    PoiList,
    PoiPublic,
)
from services import maps as mapdata
from services.common import (
    LocStatsDep,
    MapIdDep,
    QueueDep,
    RecordsDep,
    StoreDep,
    VersionsDep,
    map_exists,
)

router = APIRouter(prefix="/v1")

_MAX_PHOTOS = 5000
_PHOTO_SUFFIXES = {".jpg", ".jpeg", ".png"}


def _photo_name(upload: UploadFile) -> str:
    name = PurePosixPath((upload.filename or "").replace("\\", "/")).name
    if not name or name.startswith("."):
        raise HTTPException(status_code=400, detail=f"photo without a usable file name: {name!r}")
    if PurePosixPath(name).suffix.lower() not in _PHOTO_SUFFIXES:
        raise HTTPException(
            status_code=415, detail=f"{name}: only JPEG and PNG photos are accepted"
        )
    return name


def _check_gcp(data: bytes) -> None:
    """Refuse a GCP file that does not follow DESIGN.md (`image,x,y,z`) before queueing."""
    try:
        rows = list(csv.reader(io.StringIO(data.decode("utf-8-sig"))))
    except UnicodeDecodeError:
        raise HTTPException(status_code=400, detail="gcp: not a UTF-8 CSV file") from None
    if not rows or [c.strip() for c in rows[0]] != ["image", "x", "y", "z"]:
        raise HTTPException(status_code=400, detail="gcp: the header must be image,x,y,z")
    for i, row in enumerate(rows[1:], start=2):
        if not row:
            continue
        try:
            if len(row) != 4:
                raise ValueError
            [float(v) for v in row[1:]]
        except ValueError:
            raise HTTPException(
                status_code=400, detail=f"gcp line {i}: expected image,x,y,z with numbers"
            ) from None


@router.post(
    "/maps/{map_id}/photosets",
    status_code=202,
    response_model=PhotosetAccepted,
    responses={400: {}, 409: {}, 415: {}, 503: {}},
)
def upload_photoset(
    map_id: MapIdDep,
    store: StoreDep,
    queue: QueueDep,
    photos: Annotated[list[UploadFile], File(description="the photos, in capture order")],
    gcp: Annotated[UploadFile | None, File(description="CSV image,x,y,z")] = None,
    mode: Annotated[Literal["build", "grow"], Form()] = "build",
) -> JSONResponse:
    """Store a photo set durably, then queue a build or grow job for it."""
    if not photos:
        raise HTTPException(status_code=400, detail="no photos in the upload")
    if len(photos) > _MAX_PHOTOS:
        raise HTTPException(status_code=400, detail=f"at most {_MAX_PHOTOS} photos per set")
    names = [_photo_name(p) for p in photos]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise HTTPException(status_code=400, detail=f"duplicate photo names: {dupes[:5]}")
    if mode == "grow" and not store.exists(f"maps/{map_id}/CURRENT"):
        raise HTTPException(
            status_code=409,
            detail=f"map {map_id!r} has no published version to grow: upload with mode=build",
        )
    gcp_bytes = gcp.file.read() if gcp is not None else None
    if gcp_bytes is not None:
        _check_gcp(gcp_bytes)

    photoset_id = time.strftime("%Y%m%dT%H%M%S", time.gmtime()) + "-" + uuid.uuid4().hex[:6]
    job_id = uuid.uuid4().hex
    keys = []
    # Every photo is in the store before the 202: a worker that starts later, or again
    # after a crash, finds the whole set.
    for name, up in zip(names, photos, strict=True):
        key = f"maps/{map_id}/photos/{photoset_id}/{name}"
        store.put_bytes(key, up.file.read())
        keys.append(key)
    gcp_key = None
    if gcp_bytes is not None:
        gcp_key = f"maps/{map_id}/photosets/{photoset_id}/gcp.csv"
        store.put_bytes(gcp_key, gcp_bytes)
    msg = BuildJobMessage(
        job_id=job_id,
        map_id=map_id,
        mode=mode,
        photoset_id=photoset_id,
        photo_keys=keys,
        gcp_key=gcp_key,
    )
    store.put_bytes(
        f"maps/{map_id}/photosets/{photoset_id}/manifest.json",
        json.dumps({**msg.model_dump(mode="json"), "uploaded_at": time.time()}).encode(),
    )
    try:
        queue.submit(mode, map_id, msg, job_id=job_id)
    except QueueUnavailable as exc:
        raise HTTPException(status_code=503, detail=str(exc)) from None
    body = PhotosetAccepted(
        job_id=job_id,
        map_id=map_id,
        photoset_id=photoset_id,
        mode=mode,
        photos=len(keys),
        job_url=f"/v1/jobs/{job_id}",
    )
    return JSONResponse(status_code=202, content=body.model_dump(mode="json"))


@router.post("/maps/{map_id}/navigation", status_code=202, responses={404: {}, 503: {}})
def rebuild_navigation(map_id: MapIdDep, store: StoreDep, queue: QueueDep) -> JSONResponse:
    """Rebuild the navigation artefacts of the current version as a new map version."""
    if not store.exists(f"maps/{map_id}/CURRENT"):
        raise HTTPException(status_code=404, detail=f"map {map_id!r} has no published version")
    job_id = uuid.uuid4().hex
    msg = NavigationJobMessage(job_id=job_id, map_id=map_id)
    try:
        queue.submit("navigation", map_id, msg, job_id=job_id)
    except QueueUnavailable as exc:
        raise HTTPException(status_code=503, detail=str(exc)) from None
    return JSONResponse(
        status_code=202, content={"job_id": job_id, "job_url": f"/v1/jobs/{job_id}"}
    )


@router.get("/jobs", response_model=JobList)
def list_jobs(records: RecordsDep, map: str | None = None, limit: int = 50) -> JobList:
    """The most recent jobs first (optionally of one map)."""
    return JobList(jobs=records.list(limit=min(max(limit, 1), 500), map_id=map))


@router.get("/jobs/{job_id}", response_model=JobPublic, responses={404: {}})
def get_job(job_id: str, records: RecordsDep) -> JobPublic:
    """State, stage, progress (0..1), log lines and the result or the reason of a failure."""
    job = records.get(job_id)
    if job is None:
        raise HTTPException(status_code=404, detail=f"no job {job_id!r}")
    return job


@router.get("/maps", response_model=MapList)
def list_maps(store: StoreDep) -> MapList:
    """Every map that has photos or versions."""
    return MapList(maps=mapdata.map_ids(store))


@router.get("/maps/{map_id}", response_model=MapPublic, responses={404: {}})
def get_map(
    map_id: MapIdDep, store: StoreDep, versions: VersionsDep, loc: LocStatsDep
) -> MapPublic:
    """Versions and statistics: photos registered / uploaded, points, fragments, metric."""
    if not map_exists(store, map_id):
        raise HTTPException(status_code=404, detail=f"no map {map_id!r}")
    current = mapdata.current_version(store, map_id)
    out = []
    for v in mapdata.version_ids(store, map_id):
        out.append(
            MapVersionPublic(
                version=v, current=v == current, summary=mapdata.summary(store, map_id, v)
            )
        )
    photos = mapdata.photo_keys(store, map_id)
    stats = next((v.summary for v in out if v.current), {})
    return MapPublic(
        map_id=map_id,
        current_version=current,
        versions=out,
        stats=stats,
        photos_uploaded=len(photos),
        photosets=sorted({k.split("/")[3] for k in photos}),
        localization=loc.get(map_id),
    )


@router.get("/maps/{map_id}/pois", response_model=PoiList)
def get_pois(map_id: MapIdDep, store: StoreDep, versions: VersionsDep) -> PoiList:
    """Named destinations: those the map derives and those operators added."""
    return PoiList(pois=mapdata.pois(store, versions, map_id))


@router.post("/maps/{map_id}/pois", status_code=201, response_model=PoiPublic)
def add_poi(map_id: MapIdDep, poi: PoiCreate, store: StoreDep) -> PoiPublic:
    """Add or replace an operator's named destination."""
    if not map_exists(store, map_id):
        raise HTTPException(status_code=404, detail=f"no map {map_id!r}")
    return mapdata.put_operator_poi(store, map_id, poi)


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
        responses={404: {}, 503: {}},
    )


for _name, _media in _EXPORTS.items():
    _export_route(_name, _media)


def create_app() -> FastAPI:
    app = FastAPI(title="indoornav api", version="1")
    app.include_router(router)
    return app


app = create_app()
