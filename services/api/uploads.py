"""Resumable photo-set uploads, and what a contributor's photos did to the map.

A phone on a shaky connection cannot send a few hundred photos in one request: a session
takes them one at a time, acknowledges each only once it is checked and stored, lists what
it has (so that a client that lost its connection, or was reloaded, sends only the rest),
and its commit turns them into one accepted photo set and queues the job exactly as
`POST /v1/maps/{map}/photosets` does (`mapstore.accept_upload` calls `accept_photoset`).

    POST /v1/maps/{map}/uploads                     -> 201 {upload_id, part_bytes, ...}
    PUT  /v1/maps/{map}/uploads/{id}/photos/{name}  one photo (or a part: Content-Range)
    GET  /v1/maps/{map}/uploads/{id}                what is stored, what is partly sent
    POST /v1/maps/{map}/uploads/{id}/commit         {"mode", "gcp"} -> 202 {job_id, ...}
    GET  /v1/maps/{map}/uploads/{id}/feedback       once the job is done: joined or not and
                                                    why, coverage, what to photograph next

All need the upload token (contributor). A PUT body is at most INDOORNAV_MAX_BODY_BYTES
(services/security.py's Guard holds every body it has no other limit for to that): a larger
photo goes in parts, `Content-Range: bytes A-B/TOTAL`, in order, each acknowledged with
the bytes received so far; the photo is checked once whole. Each photo is checked as
upload_photoset checks the photos of a set (the same functions), and a refused one is
answered with its 4xx and reason, and reported by the job as a set's refused photos are.
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
import time
import uuid
from io import BytesIO
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
from fastapi import APIRouter, HTTPException, Request, UploadFile
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import Headers

from contracts import mapstore
from contracts.queue import QueueUnavailable
from contracts.schemas import (
    FeedbackPhoto,
    PhotoRefused,
    UploadCommitCreate,
    UploadCommitted,
    UploadCreated,
    UploadFeedback,
    UploadPartial,
    UploadPhotoPublic,
    UploadPublic,
)
from contracts.storage import StorageError
from services.common import (
    MapIdDep,
    MapVersions,
    QueueDep,
    RecordsDep,
    SettingsDep,
    StoreDep,
    VersionsDep,
    mapbundle_module,
)
from services.security import Contributor

log = logging.getLogger("indoornav.api.uploads")

router = APIRouter(prefix="/v1", tags=["uploads"])

# A claim on a commit that neither finished nor queued its job within this long is taken
# over by the next commit (its committer died part-way); until then a second commit waits.
_CLAIM_S = 300.0
_RANGE_RE = re.compile(r"^bytes (\d+)-(\d+)/(\d+)$")
_ERRORS = {400: {}, 401: {}, 403: {}, 404: {}, 409: {}, 413: {}, 415: {}, 503: {}}


def _ps():
    """services.api.app, whose photo and GCP checks the session uses as they are (imported
    when first needed: app.py includes this router as it is imported)."""
    from services.api import app

    return app


def _url(map_id: str, upload_id: str) -> str:
    return f"/v1/maps/{map_id}/uploads/{upload_id}"


def _session(store, map_id: str, upload_id: str) -> dict[str, Any]:
    session = mapstore.upload_session(store, map_id, upload_id)
    if session is None:
        raise HTTPException(status_code=404, detail=f"map {map_id!r} has no upload {upload_id!r}")
    return session


def _committed(store, map_id: str, upload_id: str) -> dict[str, Any] | None:
    got = mapstore.upload_commit(store, map_id, upload_id)
    return got[0] if got is not None else None


@router.post(
    "/maps/{map_id}/uploads",
    status_code=201,
    response_model=UploadCreated,
    dependencies=[Contributor],
    responses={401: {}, 403: {}, 503: {}},
)
def create_upload(map_id: MapIdDep, store: StoreDep, settings: SettingsDep) -> JSONResponse:
    """Open a resumable upload session: PUT its photos, then commit it."""
    upload_id = mapstore.create_upload(store, map_id)
    body = UploadCreated(
        upload_id=upload_id,
        map_id=map_id,
        upload_url=_url(map_id, upload_id),
        part_bytes=settings.max_body_bytes,
        max_photo_bytes=settings.max_photo_bytes,
    )
    return JSONResponse(status_code=201, content=body.model_dump(mode="json"))


@router.get(
    "/maps/{map_id}/uploads/{upload_id}",
    response_model=UploadPublic,
    dependencies=[Contributor],
    responses={401: {}, 403: {}, 404: {}, 503: {}},
)
def get_upload(
    map_id: MapIdDep, upload_id: str, store: StoreDep, settings: SettingsDep
) -> UploadPublic:
    """What the session has stored (photo names), what it holds only parts of (with the
    bytes received: the next part starts there), what it refused, and its job once
    committed. A resumed client sends only what is not listed as stored."""
    session = _session(store, map_id, upload_id)
    rec = _committed(store, map_id, upload_id)
    state = "open" if rec is None else rec["state"]
    if state == "committed":
        photos, partial = list(rec.get("names", [])), {}
    else:
        photos = mapstore.staged_photos(store, map_id, upload_id)
        partial = mapstore.partial_photos(store, map_id, upload_id)
    job_id = rec.get("job_id") if state == "committed" else None
    return UploadPublic(
        upload_id=upload_id,
        map_id=map_id,
        state=state,
        created_at=session.get("created_at", 0.0),
        photos=photos,
        partial=[UploadPartial(name=n, received=r) for n, r in partial.items() if n not in photos],
        refused=[PhotoRefused(**r) for r in mapstore.refusals(store, map_id, upload_id)],
        part_bytes=settings.max_body_bytes,
        max_photo_bytes=settings.max_photo_bytes,
        job_id=job_id,
        job_url=f"/v1/jobs/{job_id}" if job_id else None,
    )


# --- one photo -------------------------------------------------------------------------


def _answer(status: int, **kw: Any) -> JSONResponse:
    return JSONResponse(status_code=status, content=UploadPhotoPublic(**kw).model_dump(mode="json"))


def _refuse(store, map_id: str, upload_id: str, raw: str, status: int, reason: str) -> NoReturn:
    """Record the refusal (the job reports it) and answer it."""
    shown = raw[: _ps()._MAX_NAME].encode("unicode_escape").decode("ascii")
    refusal = PhotoRefused(name=shown, status=status, reason=reason)
    mapstore.record_refusal(store, map_id, upload_id, raw, refusal.model_dump())
    raise HTTPException(status_code=status, detail=f"{shown}: {reason}")


def _content_range(header: str | None, n: int, max_bytes: int) -> tuple[int, int, int] | None:
    """(start, stop, total) of a part, stop exclusive; None for a whole photo."""
    if header is None:
        return None
    m = _RANGE_RE.match(header.strip())
    if m is None:
        raise HTTPException(
            status_code=400, detail="Content-Range must be 'bytes START-END/TOTAL' (END inclusive)"
        )
    start, end, total = (int(g) for g in m.groups())
    if end < start or end >= total or end - start + 1 != n:
        raise HTTPException(
            status_code=400,
            detail=f"Content-Range {header!r} does not match the {n} bytes sent",
        )
    return start, end + 1, total


def _put_photo(
    store, settings, map_id: str, upload_id: str, raw: str, data: bytes, headers: Headers
) -> JSONResponse:
    _session(store, map_id, upload_id)
    rec = _committed(store, map_id, upload_id)
    if rec is not None:
        raise HTTPException(
            status_code=409,
            detail=f"upload {upload_id} was committed (job {rec.get('job_id')}): "
            "open a new upload for more photos",
        )
    try:
        name = _ps()._photo_name(raw)
    except _ps()._Refused as r:
        _refuse(store, map_id, upload_id, raw, r.status, r.reason)
    ctype = headers.get("content-type", "")
    rng = _content_range(headers.get("content-range"), len(data), settings.max_photo_bytes)
    total = rng[2] if rng else len(data)
    if total > settings.max_photo_bytes:
        _refuse(store, map_id, upload_id, raw, 413,
                f"over the limit of {settings.max_photo_bytes} bytes per photo")  # fmt: skip

    existing = mapstore.staged_photo(store, map_id, upload_id, name)
    if existing is not None:
        same = existing.get("bytes") == total and (
            rng is not None or existing.get("sha256") == hashlib.sha256(data).hexdigest()
        )
        if not same:
            raise HTTPException(
                status_code=409,
                detail=f"{name}: another photo of this name is already stored in this upload",
            )
        return _answer(200, name=name, stored=True, received=total, total=total, already=True)

    if rng is not None and not (rng[0] == 0 and rng[1] == total):
        start, stop, _ = rng
        got = mapstore.parts_received(mapstore.staged_parts(store, map_id, upload_id, name))
        if start > got:
            return JSONResponse(
                status_code=409,
                content={"detail": f"{name}: bytes from {got} on are missing: send from there",
                         "received": got},
            )  # fmt: skip
        if stop <= got:  # a part sent again
            return _answer(202, name=name, stored=False, received=got, total=total)
        mapstore.stage_part(store, map_id, upload_id, name, got, data[got - start :])
        if stop < total:
            return _answer(202, name=name, stored=False, received=stop, total=total)
        data = mapstore.read_parts(store, map_id, upload_id, name, total)

    # The whole photo: upload_photoset's checks of one photo of a set.
    up = UploadFile(BytesIO(data), filename=name, headers=Headers({"content-type": ctype}))
    try:
        warnings = _ps()._check_photo(name, up, settings.max_photo_bytes, settings.max_image_pixels)
    except _ps()._Refused as r:
        mapstore.drop_parts(store, map_id, upload_id, name)
        _refuse(store, map_id, upload_id, raw, r.status, r.reason)
    sent = {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}
    up.file.seek(0)  # the check may have put a scaled copy in its place: that is stored
    mapstore.stage_photo(store, map_id, upload_id, name, up.file.read(), sent)
    # A commit claimed meanwhile may have listed the photos before this one was stored:
    # then it is not acknowledged (the client learns the upload is committed).
    if _committed(store, map_id, upload_id) is not None:
        raise HTTPException(
            status_code=409, detail=f"upload {upload_id} was committed while {name} was sent"
        )
    return _answer(201, name=name, stored=True, received=len(data), total=len(data),
                   warnings=warnings)  # fmt: skip


@router.put(
    "/maps/{map_id}/uploads/{upload_id}/photos/{name}",
    response_model=UploadPhotoPublic,
    status_code=201,
    dependencies=[Contributor],
    responses={200: {}, 202: {}, **_ERRORS},
)
async def put_photo(
    map_id: MapIdDep,
    upload_id: str,
    name: str,
    request: Request,
    store: StoreDep,
    settings: SettingsDep,
) -> JSONResponse:
    """Store one photo of the session (the body is the photo, sent as image/jpeg or
    image/png), or one part of it (`Content-Range: bytes A-B/TOTAL`, parts in order).

    201 once the whole photo is checked and stored; 200 if it already was (the same photo
    again is a no-op); 202 for a part, with the bytes received so far; a 4xx with the
    reason for a photo that cannot be used (as in a photo-set upload)."""
    data = await request.body()
    return await run_in_threadpool(
        _put_photo, store, settings, map_id, upload_id, name, data, request.headers
    )


# --- commit ----------------------------------------------------------------------------


def _answer_of_job(map_id: str, upload_id: str, msg: dict[str, Any], names: list[str]) -> dict:
    body = UploadCommitted(
        upload_id=upload_id,
        job_id=msg["job_id"],
        map_id=map_id,
        photoset_id=msg["photoset_id"],
        mode=msg["mode"],
        photos=len(msg["photo_keys"]),
        job_url=f"/v1/jobs/{msg['job_id']}",
        refused=[PhotoRefused(**r) for r in msg.get("refused", [])],
    )
    return body.model_dump(mode="json")


def _finish(store, map_id, upload_id, job_id, answer: dict, names: list[str], mode: str) -> None:
    """Record the commit as done (over our own claim), then drop the staged copies."""
    record = {"state": "committed", "job_id": job_id, "at": time.time(), "mode": mode,
              "names": names, "answer": answer}  # fmt: skip
    got = mapstore.upload_commit(store, map_id, upload_id)
    if got is not None and got[0].get("job_id") == job_id:
        mapstore.put_upload_commit(store, map_id, upload_id, record, got[1])
    try:
        mapstore.forget_upload_staging(store, map_id, upload_id)
    except StorageError as exc:  # the photo set holds them now; the copies can wait
        log.warning("upload %s: staged photos not removed: %s", upload_id, exc)


@router.post(
    "/maps/{map_id}/uploads/{upload_id}/commit",
    status_code=202,
    response_model=UploadCommitted,
    dependencies=[Contributor],
    responses=_ERRORS,
)
def commit_upload(
    map_id: MapIdDep,
    upload_id: str,
    store: StoreDep,
    queue: QueueDep,
    records: RecordsDep,
    settings: SettingsDep,
    body: UploadCommitCreate | None = None,
) -> JSONResponse:
    """Queue the build or grow job of the photos the session has stored, as a photo-set
    upload does (the same checks of the set, the same acceptance, the same job). A commit
    sent again answers the same job: one session queues one job."""
    body = body or UploadCommitCreate()
    _session(store, map_id, upload_id)
    got = mapstore.upload_commit(store, map_id, upload_id)
    tag, job_id = None, uuid.uuid4().hex
    if got is not None:
        rec, tag = got
        if rec["state"] == "committed":
            return JSONResponse(status_code=202, content=rec["answer"])
        # Claimed by a commit that is still at work, or died part-way.
        job_id = rec["job_id"]
        msg = records.message(job_id)
        if msg is not None:  # it queued the job, then died before recording it
            names = [Path(k).name for k in msg["photo_keys"]]
            answer = _answer_of_job(map_id, upload_id, msg, names)
            _finish(store, map_id, upload_id, job_id, answer, names, msg["mode"])
            return JSONResponse(status_code=202, content=answer)
        if time.time() - float(rec.get("at", 0)) < _CLAIM_S:
            raise HTTPException(
                status_code=409,
                detail=f"upload {upload_id} is being committed: ask again in a moment",
                headers={"Retry-After": "5"},
            )
    if body.mode in ("grow", "refresh") and mapstore.current(store, map_id) is None:
        raise HTTPException(
            status_code=409,
            detail=f"map {map_id!r} has no published version to {body.mode}: "
            "commit with mode=build",
        )
    gcp = body.gcp.encode() if body.gcp is not None else None
    if gcp is not None:
        _ps()._check_gcp(gcp)

    claim = {"state": "committing", "job_id": job_id, "at": time.time(), "mode": body.mode}
    if not mapstore.put_upload_commit(store, map_id, upload_id, claim, tag):
        raise HTTPException(
            status_code=409,
            detail=f"upload {upload_id} is being committed: ask again in a moment",
            headers={"Retry-After": "5"},
        )
    # Listed after the claim: a photo stored before it is in the set, one stored after it
    # is not acknowledged (_put_photo looks for the claim after storing).
    msg = None
    try:
        names = mapstore.staged_photos(store, map_id, upload_id)
        refused = mapstore.refusals(store, map_id, upload_id)
        if not names:
            shown = "; ".join(f"{r['name']}: {r['reason']}" for r in refused[:10])
            raise HTTPException(
                status_code=400,
                detail="no photo is stored in this upload, nothing was queued"
                + (f" (refused: {shown})" if shown else ""),
            )
        if len(names) > _ps()._MAX_PHOTOS:
            raise HTTPException(
                status_code=400, detail=f"at most {_ps()._MAX_PHOTOS} photos per set"
            )
        partial = [n for n in mapstore.partial_photos(store, map_id, upload_id) if n not in names]
        msg = mapstore.accept_upload(
            store, map_id, upload_id, body.mode, names, gcp=gcp, refused=refused, job_id=job_id
        )
        queue.submit(body.mode, map_id, msg, job_id=job_id)
    except (StorageError, QueueUnavailable) as exc:
        what = "object store" if isinstance(exc, StorageError) else "job queue"
        log.warning("commit of upload %s refused: %s unavailable: %s", upload_id, what, exc)
        if msg is not None:
            mapstore.forget_photoset(store, msg)
        mapstore.drop_upload_commit(store, map_id, upload_id)
        raise HTTPException(
            status_code=503,
            detail=f"the {what} is unavailable, nothing was queued (commit again later): {exc}",
            headers={"Retry-After": "10"},
        ) from None
    except BaseException:
        mapstore.drop_upload_commit(store, map_id, upload_id)
        raise
    answer = UploadCommitted(
        upload_id=upload_id,
        job_id=job_id,
        map_id=map_id,
        photoset_id=msg.photoset_id,
        mode=body.mode,
        photos=len(names),
        job_url=f"/v1/jobs/{job_id}",
        refused=[PhotoRefused(**r) for r in refused],
        warnings=[f"{n}: only part of it arrived, it was left out" for n in partial],
    ).model_dump(mode="json")
    _finish(store, map_id, upload_id, job_id, answer, names, body.mode)
    return JSONResponse(status_code=202, content=answer)


# --- feedback --------------------------------------------------------------------------

_THIN = 0.5  # a cell seen from fewer than half of the 8 directions has "few views"
_MARKERS = 4  # numbered spots on the picture, each with what to do there
_SPREAD_M = 2.0  # between two spots


def _rings(geom: dict[str, Any]) -> list[list[list[list[float]]]]:
    if geom.get("type") == "Polygon":
        polys = [geom["coordinates"]]
    elif geom.get("type") == "MultiPolygon":
        polys = geom["coordinates"]
    else:
        polys = []
    return [p for p in polys if p and p[0]]


def _load_coverage(bundle: Path, version: str) -> dict[str, Any]:
    """What the feedback draws and reasons about, from one version's bundle: registered
    cameras (centre and heading), photo states and reasons, the floor plan's areas."""
    import pycolmap
    from shapely.geometry import shape

    from pipeline.qa import headings_deg

    mb = mapbundle_module()
    rec = pycolmap.Reconstruction(bundle / mb.MODEL_DIR)
    names, centres, dirs = [], [], []
    for img in rec.images.values():
        if img.has_pose:
            names.append(img.name)
            centres.append(img.projection_center())
            dirs.append(img.cam_from_world().rotation.matrix()[2, :])
    centres_a = np.array(centres, dtype=float).reshape(-1, 3)
    heads = headings_deg(np.array(dirs, dtype=float).reshape(-1, 3))

    def read(name: str, default: Any) -> Any:
        p = bundle / name
        return json.loads(p.read_text()) if p.exists() else default

    states = {p["name"]: p.get("state", "") for p in read(mb.PHOTOS, [])}
    reasons = {f["name"]: f.get("reason", "") for f in read(mb.FAILURES, [])}
    plan: dict[str, list] = {"boundary": [], "walkable": [], "obstacle": [], "unknown": []}
    walkable = None
    fp = read("nav/floorplan.geojson", None)
    for f in (fp or {}).get("features", []):
        kind = (f.get("properties") or {}).get("kind")
        if kind in plan:
            plan[kind] += _rings(f.get("geometry") or {})
            if kind == "walkable" and plan[kind]:
                g = shape(f["geometry"])
                walkable = g if walkable is None else walkable.union(g)
    unknown_m2 = 0.0
    for f in (fp or {}).get("features", []):
        if (f.get("properties") or {}).get("kind") == "unknown" and _rings(f["geometry"]):
            unknown_m2 += float(shape(f["geometry"]).area)
    return {"version": version, "names": names, "centres": centres_a, "headings": heads,
            "states": states, "reasons": reasons, "plan": plan, "walkable": walkable,
            "unknown_m2": unknown_m2}  # fmt: skip


def _coverage(versions: MapVersions, map_id: str, version: str) -> dict[str, Any]:
    return versions.loaded_at(map_id, version, "contribute-coverage", _load_coverage)


def _thin_areas(cov: dict[str, Any]) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The coverage grid over the floor (`values`: share of the 8 heading sectors photos
    near a cell look in; -1 off the floor) with `median_directions` over the floor, and
    the spots that most need photos: floor cells seen from fewer than half of the
    directions, the least seen first (then the farthest from any camera), at least
    `_SPREAD_M` apart, each with the size of the thin area around it."""
    from scipy import ndimage
    from shapely import contains_xy
    from shapely.geometry import MultiPoint

    from pipeline.qa import CoverageOptions, coverage_grid, plan_extent

    opts = CoverageOptions()
    cams = cov["centres"][:, [0, 2]]
    rings = [p[0] for p in cov["plan"]["boundary"]]
    if rings:
        pts = np.array([xy for r in rings for xy in r], dtype=float)
        extent = tuple(float(v) for v in (*pts.min(axis=0), *pts.max(axis=0)))
    else:
        extent = plan_extent(np.zeros((0, 2)), cams, opts.margin_m)
    grid = coverage_grid(cams, cov["headings"], extent, opts)
    nz, nx = grid.shape
    gx, gz = np.meshgrid(
        extent[0] + (np.arange(nx) + 0.5) * opts.cell_m,
        extent[1] + (np.arange(nz) + 0.5) * opts.cell_m,
    )
    floor = cov["walkable"]
    if floor is None and len(cams) >= 3:
        floor = MultiPoint([tuple(c) for c in cams]).convex_hull.buffer(opts.radius_m)
    inside = contains_xy(floor, gx, gz) if floor is not None else np.ones(grid.shape, bool)
    thin = inside & (grid < _THIN)
    labels, _ = ndimage.label(thin)
    far = np.full(grid.shape, np.inf)
    if len(cams):
        d2 = (gx[..., None] - cams[:, 0]) ** 2 + (gz[..., None] - cams[:, 1]) ** 2
        far = np.sqrt(d2.min(axis=-1))
    order = sorted(zip(*np.nonzero(thin), strict=True), key=lambda ij: (grid[ij], -far[ij]))
    spots: list[dict[str, Any]] = []
    for i, j in order:
        x, z = float(gx[i, j]), float(gz[i, j])
        if any(np.hypot(x - sp["x"], z - sp["z"]) < _SPREAD_M for sp in spots):
            continue
        spots.append({
            "kind": "few_views",
            "x": round(x, 2),
            "z": round(z, 2),
            "directions": int(round(grid[i, j] * 8)),
            "never": bool(grid[i, j] == 0),
            "area_m2": round(float((labels == labels[i, j]).sum() * opts.cell_m**2), 2),
        })  # fmt: skip
        if len(spots) == _MARKERS:
            break
    on_floor = grid[inside]
    picture = {
        "cell_m": opts.cell_m,
        "origin": [extent[0], extent[1]],
        "values": np.round(np.where(inside, grid, -1), 3).tolist(),
        "sectors": 8,
        "extent": list(extent),
        "median_directions": float(np.median(on_floor) * 8) if on_floor.size else 0.0,
        "thin_share": round(float(thin.sum() / max(1, inside.sum())), 3),
    }
    return picture, spots


def _not_joined_runs(names: list[str], joined: set[str], cams: dict[str, tuple]) -> list[dict]:
    """Runs of consecutive photos of the upload (capture order) that did not join, each
    placed between the photos of the upload that did join just before and after it."""
    runs, i = [], 0
    while i < len(names):
        if names[i] in joined:
            i += 1
            continue
        j = i
        while j < len(names) and names[j] not in joined:
            j += 1
        near = [cams[n] for n in (names[i - 1] if i else None, names[j] if j < len(names) else None)
                if n in cams]  # fmt: skip
        run = {"kind": "not_joined", "first": names[i], "last": names[j - 1], "count": j - i}
        if near:
            run["x"] = round(float(np.mean([c[0] for c in near])), 2)
            run["z"] = round(float(np.mean([c[1] for c in near])), 2)
            run["after"] = names[i - 1] if i and names[i - 1] in cams else None
        runs.append(run)
        i = j
    return runs


def _advice(thin: list[dict], runs: list[dict], picture: dict | None, unknown_m2: float,
            joined: int) -> list[str]:  # fmt: skip
    """What to photograph next, in words that match the numbered markers."""
    out = []
    for a in thin:
        m = f"Marker {a['marker']}"
        if a["kind"] == "not_joined":
            what = (f"photo {a['first']}" if a["count"] == 1
                    else f"{a['count']} photos, {a['first']} to {a['last']},")  # fmt: skip
            out.append(
                f"{m}: {what} did not join the map. Take that stretch again with smaller "
                "steps (0.6 m) and slower turns (15° a photo), each photo overlapping the "
                "one before."
            )
        elif a["never"]:
            out.append(
                f"{m}: no photo was taken near here. Walk through it, a photo every step, "
                "and turn slowly where you turn."
            )
        else:
            out.append(
                f"{m}: seen from only {a['directions']} of 8 directions. Stand here and "
                "turn slowly on the spot, a photo every 15°."
            )
    if picture is not None and picture["thin_share"] > 0.5 and picture["median_directions"] <= 2:
        out.append(
            "Most of the floor is seen from one or two directions only: walk the loop the "
            "other way too, and up and down the aisles (steps 2 and 3)."
        )
    floating = [r for r in runs if "x" not in r]
    if floating and joined == 0:
        out.append(
            "None of your photos joined the map. Start where the map already has photos, "
            "and keep each photo overlapping the one before."
        )
    elif floating:
        n = sum(r["count"] for r in floating)
        out.append(f"{n} photos did not join and could not be placed: photograph their "
                   "area again, with more overlap.")  # fmt: skip
    if unknown_m2 >= 0.5:
        out.append(
            f"The hatched area (about {unknown_m2:.0f} m²) was never seen by a camera: "
            "photograph it from its edges, facing into it."
        )
    if not out:
        out.append("The map is well covered around your photos: nothing more is needed here.")
    return out


@router.get(
    "/maps/{map_id}/uploads/{upload_id}/feedback",
    response_model=UploadFeedback,
    dependencies=[Contributor],
    responses={401: {}, 403: {}, 404: {}, 409: {}, 503: {}},
)
def upload_feedback(
    map_id: MapIdDep,
    upload_id: str,
    store: StoreDep,
    records: RecordsDep,
    versions: VersionsDep,
) -> UploadFeedback:
    """Once the session's job has finished: how many of its photos joined the map, which
    did not and why (refused at upload, unreadable, too plain, not placed), the map seen
    from above (every camera with its view direction, the session's own marked, the
    coverage of viewing directions over the floor plan), the areas with few views, and
    what to photograph next. 409 while the job is queued or running."""
    _session(store, map_id, upload_id)
    rec = _committed(store, map_id, upload_id)
    if rec is None or rec["state"] != "committed":
        raise HTTPException(status_code=409, detail=f"upload {upload_id} is not committed yet")
    job_id = rec["job_id"]
    job = records.get(job_id)
    result = job.result if job is not None else mapstore.published_job(store, map_id, job_id)
    state = job.state if job is not None else ("succeeded" if result else None)
    if state is None:
        raise HTTPException(status_code=404, detail=f"the record of job {job_id} is gone")
    if state in ("queued", "running"):
        raise HTTPException(
            status_code=409,
            detail=f"job {job_id} is {state} ({job.stage}, {job.progress:.0%}): "
            "ask again when it has finished",
        )
    names: list[str] = list(rec.get("names", []))
    refused = rec.get("answer", {}).get("refused", [])
    skipped = {s.get("name"): s.get("reason", "") for s in (result or {}).get("photos_skipped", [])}
    version = (result or {}).get("version") if state == "succeeded" else None
    shown = version or mapstore.current(store, map_id)
    cov = _coverage(versions, map_id, shown) if shown else None

    joined = [
        n for n in names if cov is not None and version and cov["states"].get(n) == "registered"
    ]
    joined_set = set(joined)
    not_joined = [FeedbackPhoto(name=r["name"], reason=f"refused at upload: {r['reason']}")
                  for r in refused]  # fmt: skip
    for n in names:
        if n in joined_set:
            continue
        if state == "failed":
            why = f"the job failed: {job.error if job else 'unknown error'}"
        else:
            why = (cov["reasons"].get(n) if cov else None) or skipped.get(n) or "not in the map"
        not_joined.append(FeedbackPhoto(name=n, reason=why))

    coverage, thin, runs = None, [], []
    if cov is not None:
        picture, areas = _thin_areas(cov)
        cams = {
            n: (float(c[0]), float(c[2])) for n, c in zip(cov["names"], cov["centres"], strict=True)
        }
        runs = _not_joined_runs(names, joined_set, cams) if version else []
        placed = [r for r in runs if "x" in r]
        thin = (placed + areas)[:_MARKERS]
        for i, a in enumerate(thin, start=1):
            a["marker"] = i
        mine = set(names)
        coverage = {
            **picture,
            "map_version": shown,
            "cameras": [
                {
                    "name": n,
                    "x": round(c[0], 3),
                    "z": round(c[1], 3),
                    "heading_deg": round(float(h), 1),
                    "mine": n in mine,
                }
                for (n, c), h in zip(cams.items(), cov["headings"], strict=True)
            ],  # fmt: skip
            "floorplan": cov["plan"],
            "unknown_m2": round(cov["unknown_m2"], 2),
        }
    advice = []
    if cov is not None:
        advice = _advice(thin, runs, picture, cov["unknown_m2"], len(joined))
    if state == "failed":
        advice.insert(0, "The map could not take this set: see the reason above, then "
                      "photograph again from a place the map already knows.")  # fmt: skip
    return UploadFeedback(
        upload_id=upload_id,
        map_id=map_id,
        job_id=job_id,
        state=state,
        error=job.error if job is not None else None,
        version=version,
        photos_sent=len(names) + len(refused),
        photos_joined=len(joined),
        joined=joined,
        not_joined=not_joined,
        coverage=coverage,
        thin=thin,
        next=advice,
    )
