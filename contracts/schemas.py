"""Pydantic schemas of the HTTP API (DESIGN.md) and of the job messages on the queue.

Names follow `XCreate` (what a client sends) / `XPublic` (what the API answers); job
messages end in `Message` and are what a worker validates before it does anything.
"""

from __future__ import annotations

import re
from typing import Annotated, Any, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

Vec3 = tuple[float, float, float]
# What a client sends: finite (JSON parsers take NaN and Infinity) and within 1000 km of
# the origin (a map is a building; anything farther is a mistake, not a destination).
Coord = Annotated[float, Field(allow_inf_nan=False, ge=-1e6, le=1e6)]
InVec3 = tuple[Coord, Coord, Coord]

# Map ids end up in object keys and URLs: keep them to one safe path segment.
MAP_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def check_map_id(map_id: str) -> str:
    if not MAP_ID_RE.match(map_id) or ".." in map_id:
        raise ValueError(
            f"invalid map id {map_id!r}: 1-64 characters of letters, digits, '_', '-', '.'"
        )
    return map_id


# --- jobs ------------------------------------------------------------------------------

JobState = Literal["queued", "running", "succeeded", "failed"]
JobKind = Literal["build", "grow", "refresh", "navigation", "merge"]


class JobPublic(BaseModel):
    """GET /v1/jobs/{job_id}."""

    job_id: str
    kind: JobKind
    map_id: str
    state: JobState
    stage: str = "queued"
    progress: float = Field(0.0, ge=0.0, le=1.0)
    log: list[str] = []
    result: dict[str, Any] | None = None
    error: str | None = None
    attempts: int = 0
    created_at: float
    updated_at: float
    started_at: float | None = None
    finished_at: float | None = None


class JobList(BaseModel):
    jobs: list[JobPublic]


class PhotoRefused(BaseModel):
    """A photo of an upload that was not taken, and why (`status`: its 4xx)."""

    name: str
    status: int
    reason: str


class PhotosetAccepted(BaseModel):
    """202 answer of POST /v1/maps/{map}/photosets."""

    job_id: str
    map_id: str
    photoset_id: str
    mode: Literal["build", "grow", "refresh"]
    photos: int
    job_url: str
    # Photos not taken (the rest of the set was), and what is odd about the photos
    # taken but no reason to refuse them (e.g. unreadable EXIF).
    refused: list[PhotoRefused] = []
    warnings: list[str] = []


class BuildJobMessage(BaseModel):
    """A build, grow or refresh job: the photos are already in the store under
    `photo_keys`."""

    model_config = ConfigDict(extra="forbid")

    job_id: str
    map_id: str
    mode: Literal["build", "grow", "refresh"]
    photoset_id: str
    photo_keys: list[str] = Field(min_length=1)
    gcp_key: str | None = None
    # Photos of the upload the API refused (name, status, reason): reported by the job.
    refused: list[dict[str, Any]] = []

    @field_validator("map_id")
    @classmethod
    def _map_id(cls, v: str) -> str:
        return check_map_id(v)


class NavigationJobMessage(BaseModel):
    """Rebuild the navigation artefacts of a published version, publishing a new one."""

    model_config = ConfigDict(extra="forbid")

    job_id: str
    map_id: str
    version: str | None = None  # None: the current version

    @field_validator("map_id")
    @classmethod
    def _map_id(cls, v: str) -> str:
        return check_map_id(v)


class MergeCreate(BaseModel):
    """POST /v1/maps/{map}/merge: the two maps to merge into the new map {map}."""

    model_config = ConfigDict(extra="forbid")

    maps: list[str] = Field(min_length=2, max_length=2)

    @field_validator("maps")
    @classmethod
    def _maps(cls, v: list[str]) -> list[str]:
        for m in v:
            check_map_id(m)
        if v[0] == v[1]:
            raise ValueError("a map cannot be merged with itself")
        return v


class MergeJobMessage(BaseModel):
    """Merge the current versions of two maps (`sources`: the first gives the frame) into
    map `map_id`, which has no version yet."""

    model_config = ConfigDict(extra="forbid")

    job_id: str
    map_id: str
    sources: list[str] = Field(min_length=2, max_length=2)

    @field_validator("map_id")
    @classmethod
    def _map_id(cls, v: str) -> str:
        return check_map_id(v)

    @field_validator("sources")
    @classmethod
    def _sources(cls, v: list[str]) -> list[str]:
        return [check_map_id(m) for m in v]


# --- maps ------------------------------------------------------------------------------


class MapVersionPublic(BaseModel):
    version: str
    current: bool
    summary: dict[str, Any] = {}
    # The version it came from (grown from, or replaced) and what it changed against it, in
    # numbers: photos_added, photos_retired, obstacles_added, obstacles_removed,
    # obstacle_m2_added, obstacle_m2_removed. The names and footprints:
    # GET /v1/maps/{map}/versions/{version}/changes.
    parent: str | None = None
    changes: dict[str, Any] = {}


class MakeCurrent(BaseModel):
    """POST /v1/maps/{map}/current: the version to make current (rollback), "0001" or 1."""

    version: str | int

    def version_id(self) -> str:
        v = str(self.version).strip()
        if not v.isdigit() or len(v) > 8:
            raise ValueError(f"version {self.version!r} is not a version number")
        return f"{int(v):04d}"


class LocalizationStats(BaseModel):
    """Counters of /localize answers for one map; no photo is kept."""

    queries: int = 0
    found: int = 0
    not_found: int = 0
    rejected: int = 0  # bad input (4xx)
    success_ratio: float | None = None
    latency_ms_p50: float | None = None
    latency_ms_p95: float | None = None
    recent: list[dict[str, Any]] = []


class MapPublic(BaseModel):
    """GET /v1/maps/{map}: versions and statistics."""

    map_id: str
    current_version: str | None
    versions: list[MapVersionPublic]
    stats: dict[str, Any] = {}
    photos_uploaded: int = 0
    photosets: list[str] = []
    localization: LocalizationStats = LocalizationStats()
    # Operators' choices of the current version (rollbacks), oldest first: each with
    # "version", "previous", "at" (Unix time) and "by".
    history: list[dict[str, Any]] = []


class MapList(BaseModel):
    maps: list[str]


# --- localisation ----------------------------------------------------------------------


class CamFromWorld(BaseModel):
    rotation: tuple[float, float, float, float]  # [w, x, y, z]
    translation: Vec3


class LocalizePublic(BaseModel):
    """POST /v1/maps/{map}/localize: found with a pose, or not found with a reason."""

    model_config = ConfigDict(extra="allow")  # the localiser may add a stage breakdown

    found: bool
    position: Vec3 | None = None
    cam_from_world: CamFromWorld | None = None
    heading_deg: float | None = None
    # The floor the photo was taken on (0 = the lowest; a one-floor map answers 0).
    level: int | None = None
    inliers: int | None = None
    map_version: str | None = None
    elapsed_ms: float | None = None
    reason: str | None = None


# --- routes ----------------------------------------------------------------------------


class RouteEndpoint(BaseModel):
    """Where a route starts or ends: a world position or a named POI."""

    model_config = ConfigDict(extra="forbid")

    position: InVec3 | None = None
    poi: str | None = Field(None, min_length=1, max_length=200)

    @model_validator(mode="after")
    def _one_of(self) -> RouteEndpoint:
        if (self.position is None) == (self.poi is None):
            raise ValueError('give exactly one of "position" or "poi"')
        return self


# What a route can be asked to avoid (pipeline.navigation.service.AVOIDABLE, the same).
Avoidable = Literal["stairs"]
AVOIDABLE: tuple[str, ...] = get_args(Avoidable)


class RouteCreate(BaseModel):
    model_config = ConfigDict(populate_by_name=True, extra="forbid")

    from_: RouteEndpoint = Field(alias="from")
    to: RouteEndpoint
    heading_deg: Coord | None = None
    # Connector kinds the route must not use ("stairs": an accessible route, by lift).
    avoid: list[Avoidable] = Field(default_factory=list, max_length=4)


InstructionAction = Literal[
    "start", "left", "right", "slight_left", "slight_right", "straight", "around", "arrive",
    "stairs_up", "stairs_down", "lift",
]  # fmt: skip


class Instruction(BaseModel):
    action: InstructionAction
    text: str
    distance_m: float
    position: Vec3
    level: int = 0  # the floor the instruction's position is on
    image_url: str | None = None


class RoutePublic(BaseModel):
    model_config = ConfigDict(extra="allow")  # e.g. "partial", "map_version"

    length_m: float
    path: list[Vec3]
    instructions: list[Instruction]
    minimap_url: str | None = None


# --- POIs ------------------------------------------------------------------------------


class PoiCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    id: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
    name: str = Field(min_length=1, max_length=200)
    position: InVec3


class PoiPublic(PoiCreate):
    source: Literal["map", "operator"] = "operator"


class PoiList(BaseModel):
    pois: list[PoiPublic]


# --- connectors between floors (docs/navigation.md, "Floors") --------------------------


class ConnectorCreate(BaseModel):
    """An operator's way between two floors: a lift (never found from photos), or stairs
    the photos missed. `feet`: where it is entered on each of the two levels, [x, z] or
    [x, y, z]; `length_m`: its cost in metres of walking (a lift's default: its height plus
    30 m for the wait)."""

    model_config = ConfigDict(extra="forbid")

    id: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
    kind: Literal["stairs", "lift"]
    levels: tuple[Annotated[int, Field(ge=0, le=200)], Annotated[int, Field(ge=0, le=200)]]
    feet: tuple[list[Coord], list[Coord]]
    length_m: Annotated[float, Field(ge=0, le=10_000)] | None = None

    @model_validator(mode="after")
    def _sound(self) -> ConnectorCreate:
        if self.levels[0] == self.levels[1]:
            raise ValueError("a connector joins two different levels")
        if any(len(f) not in (2, 3) for f in self.feet):
            raise ValueError("each foot is [x, z] or [x, y, z]")
        return self


class ConnectorPublic(ConnectorCreate):
    model_config = ConfigDict(extra="allow")  # e.g. a found stair's track

    id: str
    source: Literal["track", "operator"] = "operator"


class ConnectorList(BaseModel):
    connectors: list[ConnectorPublic]


class ErrorPublic(BaseModel):
    detail: str


# --- resumable uploads (services/api/uploads.py) ---------------------------------------


class UploadCreated(BaseModel):
    """201 answer of POST /v1/maps/{map}/uploads: a session to PUT photos into."""

    upload_id: str
    map_id: str
    upload_url: str
    # A PUT carries at most this many bytes: a larger photo goes in parts (Content-Range).
    part_bytes: int
    max_photo_bytes: int


class UploadPhotoPublic(BaseModel):
    """Answer of PUT .../uploads/{id}/photos/{name}: `stored` once the whole photo is
    checked and in the store (201, or 200 when it already was); a part of a photo is
    202 with the bytes received so far."""

    name: str
    stored: bool
    received: int
    total: int | None = None
    already: bool = False
    warnings: list[str] = []


class UploadPartial(BaseModel):
    name: str
    received: int  # bytes from the start: the next part starts here


class UploadPublic(BaseModel):
    """GET .../uploads/{id}: what the session has stored, so that a client resumes with
    the rest."""

    upload_id: str
    map_id: str
    state: Literal["open", "committing", "committed"]
    created_at: float
    photos: list[str]
    partial: list[UploadPartial] = []
    refused: list[PhotoRefused] = []
    part_bytes: int
    max_photo_bytes: int
    job_id: str | None = None
    job_url: str | None = None


class UploadCommitCreate(BaseModel):
    """POST .../uploads/{id}/commit: queue the job of the stored photos."""

    model_config = ConfigDict(extra="forbid")

    mode: Literal["build", "grow", "refresh"] = "build"
    gcp: str | None = Field(None, description="control points, CSV image,x,y,z")


class UploadCommitted(PhotosetAccepted):
    """202 answer of the commit (the same again when it is repeated)."""

    upload_id: str


class FeedbackPhoto(BaseModel):
    name: str
    reason: str


class UploadFeedback(BaseModel):
    """GET .../uploads/{id}/feedback: what the session's photos did to the map."""

    upload_id: str
    map_id: str
    job_id: str
    state: JobState
    error: str | None = None
    version: str | None = None
    photos_sent: int
    photos_joined: int
    joined: list[str] = []
    not_joined: list[FeedbackPhoto] = []
    # The map seen from above (plan coordinates): extent, cameras (name, x, z,
    # heading_deg, mine), the coverage grid and the floor plan's outlines.
    coverage: dict[str, Any] | None = None
    # Areas with few views (x, z, area_m2, directions, marker) and what to photograph next.
    thin: list[dict[str, Any]] = []
    next: list[str] = []
