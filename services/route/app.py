"""Routes, instruction images and minimaps, answered from cached navigation meshes.

The navigation of a map version is loaded once per process (MapVersions). The ids in a
route's image and minimap URLs are the route itself, not a reference to something one
process keeps: map version, start, goal and heading, packed and signed (`RouteId`). Any
replica answers them by computing the same route again (about a millisecond; the router is
deterministic) on that version's navigation, also once a newer version is published; a
few recent routes are kept per process so that the images of one answer do not each
recompute it.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import hmac
import struct
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, FastAPI, HTTPException, Query
from fastapi.responses import Response

from contracts import mapstore
from contracts.schemas import AVOIDABLE, RouteCreate, RouteEndpoint, RoutePublic
from contracts.settings import Settings, get_settings
from contracts.storage import ObjectStore
from services import maps as mapdata
from services.common import MapIdDep, MapVersions, NotAvailable, StoreDep, VersionsDep
from services.security import Public, checked_lifespan, install

router = APIRouter(prefix="/v1")


@dataclass(frozen=True)
class RouteId:
    """What a route's images and minimap are drawn from, as a URL path segment: the
    version, the start and goal as the router got them (float64, exact) and the heading.
    Signed (HMAC-SHA256, 96 bits, with a key derived from the operator token every replica
    shares), so that an image URL comes from an answer the route's credentials were
    needed for: nobody else can make the service compute routes through it."""

    version: str
    start: tuple[float, float, float]
    goal: tuple[float, float, float]
    heading_deg: float | None
    avoid: tuple[str, ...] = ()  # connector kinds, in AVOIDABLE's order

    # Format 2 adds a byte of avoid flags (bit k: AVOIDABLE[k]); format 1 ids (none
    # avoided) still decode.
    _FORMAT = 2
    _TAG = 12
    _MAX_CHARS = 200  # a version of up to 60 characters; ids are about 100

    @staticmethod
    def _key(settings: Settings) -> bytes:
        secret = settings.operator_token.get_secret_value().encode()
        return hmac.new(secret, b"indoornav route id", hashlib.sha256).digest()

    def encode(self, map_id: str, settings: Settings) -> str:
        v = self.version.encode()
        flags = sum(1 << k for k, kind in enumerate(AVOIDABLE) if kind in self.avoid)
        body = struct.pack("!BB", self._FORMAT, len(v)) + v + struct.pack("!B", flags)
        body += struct.pack("!6d", *self.start, *self.goal)
        if self.heading_deg is not None:
            body += struct.pack("!d", self.heading_deg)
        tag = hmac.new(self._key(settings), map_id.encode() + b"/" + body, hashlib.sha256)
        return base64.urlsafe_b64encode(body + tag.digest()[: self._TAG]).rstrip(b"=").decode()

    @classmethod
    def decode(cls, text: str, map_id: str, settings: Settings) -> RouteId:
        """The id's route, or 404: malformed, of another map or another key (the
        operator token changed since), or tampered with."""
        unknown = HTTPException(
            status_code=404,
            detail=f"no route {text[:40]!r} in map {map_id!r} (not an id this service gave)",
        )
        if len(text) > cls._MAX_CHARS:
            raise unknown
        try:
            padded = text + "=" * (-len(text) % 4)
            raw = base64.b64decode(padded, altchars=b"-_", validate=True)
        except (binascii.Error, ValueError):
            raise unknown from None
        body, tag = raw[: -cls._TAG], raw[-cls._TAG :]
        want = hmac.new(cls._key(settings), map_id.encode() + b"/" + body, hashlib.sha256)
        if len(raw) <= cls._TAG or not hmac.compare_digest(tag, want.digest()[: cls._TAG]):
            raise unknown
        fmt, n = body[0], body[1] if len(body) > 1 else 0
        rest = body[2 + n :]
        flags = 0
        if fmt == cls._FORMAT and rest:
            flags, rest = rest[0], rest[1:]
        if fmt not in (1, cls._FORMAT) or len(rest) not in (48, 56):
            raise unknown
        xs = struct.unpack(f"!{len(rest) // 8}d", rest)
        heading = xs[6] if len(xs) == 7 else None
        avoid = tuple(kind for k, kind in enumerate(AVOIDABLE) if flags >> k & 1)
        version = body[2 : 2 + n].decode()
        return cls(version, tuple(xs[0:3]), tuple(xs[3:6]), heading, avoid)


@dataclass
class _Kept:
    version: str
    nav: Any
    route: Any


class RouteCache:
    """The most recent routes by id (a bounded LRU, per process): a cache only, since
    any id can be computed again from itself."""

    def __init__(self, size: int = 4096):
        self.size = size
        self._d: OrderedDict[tuple[str, str], _Kept] = OrderedDict()
        self._lock = threading.Lock()

    def put(self, map_id: str, rid: str, kept: _Kept) -> None:
        with self._lock:
            self._d[(map_id, rid)] = kept
            self._d.move_to_end((map_id, rid))
            while len(self._d) > self.size:
                self._d.popitem(last=False)

    def get(self, map_id: str, rid: str) -> _Kept | None:
        with self._lock:
            kept = self._d.get((map_id, rid))
            if kept is not None:
                self._d.move_to_end((map_id, rid))
        return kept


ROUTES = RouteCache()


def navigation_at(versions: MapVersions, map_id: str, version: str):
    """The navigation of a given version of a map (current or older), loaded once; the
    current one is the same object services.maps.navigation_of answers with."""
    try:
        from pipeline.navigation.service import Navigation, NavigationMissing
    except ImportError as exc:
        raise NotAvailable("navigation", str(exc)) from None

    def load(bundle: Path, v: str):
        try:
            return mapdata._OneAtATime(Navigation.load(bundle, version=v))
        except NavigationMissing as exc:
            raise NotAvailable(f"navigation of map {map_id!r} version {v}", str(exc)) from None

    return versions.loaded_at(map_id, version, "navigation", load)


def _compute(nav: Any, rid: RouteId, store: ObjectStore, map_id: str):
    """The route of an id, with the operators' connectors between floors as they are now
    (a map of one floor has no use for them)."""
    extra = []
    if len(nav.levels) > 1:
        extra = [
            c.model_dump(mode="json", exclude_none=True)
            for c in mapdata.operator_connectors(store, map_id)
        ]
    try:
        return nav.route(list(rid.start), list(rid.goal), heading_deg=rid.heading_deg,
                         avoid=rid.avoid, connectors=extra)  # fmt: skip
    except ValueError as exc:  # RouteError: outside the walkable area, unreachable, ...
        raise HTTPException(status_code=400, detail=str(exc)) from None


def _kept(versions: MapVersions, map_id: str, text: str, store: ObjectStore) -> _Kept:
    """The route an id names: from this process's cache, or computed again."""
    kept = ROUTES.get(map_id, text)
    if kept is not None:
        return kept
    rid = RouteId.decode(text, map_id, get_settings())
    nav = navigation_at(versions, map_id, rid.version)
    try:
        kept = _Kept(rid.version, nav, _compute(nav, rid, store, map_id))
    except HTTPException:  # the route of a signed id was answered once: cannot happen
        raise HTTPException(status_code=404, detail=f"no route {text[:40]!r}") from None
    ROUTES.put(map_id, text, kept)
    return kept


class PhotoSource:
    """Bytes of a map photo by its name as uploaded, from the store (latest set wins)."""

    def __init__(self, store: ObjectStore, map_id: str):
        self.store = store
        self.map_id = map_id
        self._keys: dict[str, str] | None = None

    def _index(self) -> dict[str, str]:
        if self._keys is None:
            self._keys = mapstore.photo_index(self.store, self.map_id)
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
    start = tuple(float(v) for v in _position(body.from_, store, versions, map_id))
    goal = tuple(float(v) for v in _position(body.to, store, versions, map_id))
    version = versions.require_current(map_id)
    nav = navigation_at(versions, map_id, version)
    avoid = tuple(k for k in AVOIDABLE if k in body.avoid)
    rid = RouteId(version, start, goal, body.heading_deg, avoid)  # type: ignore[arg-type]
    t0 = time.perf_counter()
    r = _compute(nav, rid, store, map_id)
    answer = nav.route_answer(r)
    # The query itself, without HTTP and JSON: what the navigation's latency goal is about.
    answer["elapsed_ms"] = round((time.perf_counter() - t0) * 1e3, 3)
    text = rid.encode(map_id, get_settings())
    ROUTES.put(map_id, text, _Kept(version, nav, r))
    base = f"/v1/maps/{map_id}"
    for i, ins in enumerate(answer["instructions"]):
        ins["image_url"] = f"{base}/images/{text}-{i}" if nav.has_image(r, i) else None
    answer["minimap_url"] = f"{base}/minimaps/{text}"
    if len(nav.levels) > 1:  # one top view per floor the route walks, in its order
        walked = list(dict.fromkeys(i["level"] for i in answer["instructions"]))
        answer["minimap_urls"] = [
            {"level": lv, "url": f"{base}/minimaps/{text}?level={lv}"} for lv in walked
        ]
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
        raise HTTPException(status_code=404, detail=f"no image {image_id[:40]!r}")
    kept = _kept(versions, map_id, rid, store)
    photos = versions.loaded(map_id, "photos", lambda _b, _v: PhotoSource(store, map_id))[1]
    try:
        jpeg = kept.nav.instruction_image(kept.route, int(idx), photos)
    except (IndexError, KeyError) as exc:
        raise HTTPException(status_code=404, detail=f"no image {image_id[:40]!r}: {exc}") from None
    return Response(jpeg, media_type="image/jpeg", headers={"X-Map-Version": kept.version})


@router.get(
    "/maps/{map_id}/minimaps/{minimap_id}",
    response_class=Response,
    responses={200: {"content": {"image/png": {}}}, 404: {}},
)
def minimap(
    map_id: MapIdDep,
    minimap_id: str,
    store: StoreDep,
    versions: VersionsDep,
    level: Annotated[int | None, Query(ge=0, le=200)] = None,
) -> Response:
    """The top view with the route drawn on it (PNG); `level`: of that floor (default:
    where the route starts)."""
    kept = _kept(versions, map_id, minimap_id, store)
    try:
        png = kept.nav.minimap(kept.route, level=level)
    except KeyError as exc:
        raise HTTPException(status_code=404, detail=str(exc).strip("'\"")) from None
    return Response(png, media_type="image/png", headers={"X-Map-Version": kept.version})


def create_app() -> FastAPI:
    app = FastAPI(title="indoornav route", version="1", lifespan=checked_lifespan())
    app.include_router(router)
    from services.health import add_healthz

    add_healthz(app)  # 200 only when the store and Redis answer (compose healthchecks)
    return install(app)


app = create_app()
