"""Floors (levels) of a multi-storey map, the connectors between them, and routes across them.

Why: a building of several storeys is mapped as one model, so a plan of (x, z) points alone
cannot tell the ground floor from the first floor, and a route must know where the stairs
are. Clients see a `level` on every position (0 = the lowest floor, see DESIGN.md "Floors").

World frame: metres, +Y up, plan coordinates (x, z).

- `detect_levels`: levels are found from the camera heights, not declared. People hold the
  camera at about 1.2-1.8 m above the floor they stand on and storeys are >= 2.4 m apart, so
  the heights of the cameras of one floor form a dense band a few decimetres wide, and the
  bands of two floors are metres apart. The densest band of heights (a window of
  `2 * level_half_band_m`) with at least `min_cameras` cameras is a level; then the next
  densest band of the remaining cameras that is at least `min_level_gap_m` from every level
  found, and so on. Cameras in no band (on the stairs) get the label -1. A map where only one
  band is found is one floor: one level 0 with every camera in it.
  `refine_floor` moves a level's floor estimate (median camera height minus the eye height)
  to the densest thin horizontal layer of map points near it, i.e. the floor itself.
- `find_connectors`: the photos taken while walking the stairs are a track, in capture order,
  from the last camera on one level to the first camera on another; its 3D length (feet on
  the floor at both ends) is the stairs' cost. Walking the same stairs twice gives duplicate
  connectors that are merged. An operator can also declare connectors (`Connector.from_json`),
  e.g. a lift, whose cost is its vertical distance plus a fixed wait.
- `MultiLevelRouter`: Dijkstra over {start, each connector end, goal}, with edges = the
  per-level shortest route (`Router.route`; a partial route is not an edge) and the
  connectors' lengths. `avoid={"stairs"}` drops the stairs; when nothing is left it answers
  the best route with stairs, flagged `avoid_failed`.
"""

from __future__ import annotations

import dataclasses
import heapq
import math
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field

import numpy as np

from pipeline.navigation.route import Route, RouteError, Router


@dataclass(frozen=True)
class LevelParams:
    """Constants of level detection and connector extraction (metres unless told)."""

    # Height of the camera above the floor its holder stands on (m): hand-held at 1.2-1.8 m.
    eye_height_m: float = 1.5
    # A level's camera heights lie within +- this of the band's centre (m): the 1.2-1.8 m of
    # hand-held heights (+-0.3 m) plus ~0.1 m of reconstruction noise.
    level_half_band_m: float = 0.4
    # A band needs at least this many cameras to be a level (count); fewer is a landing or
    # a few photos on the stairs.
    min_cameras: int = 10
    # Bands closer than this to a level already found are not another level (m): storeys
    # are >= 2.4 m apart, minus the band's half width. Keeps a stair landing from being one.
    min_level_gap_m: float = 2.0
    # With a capture order, a run of unlabelled cameras that leaves a level and comes back
    # to it joins it if its heights stay within +- this of the level's band centre (m).
    returning_run_half_band_m: float = 0.6
    # `refine_floor` looks for the floor layer within +- this of the estimate (m).
    refine_window_m: float = 0.4
    # Thickness of the floor layer searched for (m): the floor's points with their noise.
    floor_layer_m: float = 0.1
    # Fewer points than this in the densest layer keeps the camera-height estimate (count).
    min_floor_points: int = 30
    # A stair track whose consecutive cameras are farther apart than this is not one walk
    # (m, 3D between camera centres): e.g. two capture sessions joined in the order.
    max_track_step_m: float = 5.0
    # Connectors between the same two levels whose feet are within this are one (m, plan).
    merge_feet_m: float = 1.5
    # The stairs' feet are found where the stair cameras' rise meets the levels' camera
    # heights; at most this far beyond the first and last camera of the walk (m).
    climb_extrapolate_m: float = 1.5


# An average lift wait plus door time of ~25 s, at a walking pace of ~1.2 m/s, costs as much
# as ~30 m of walking (m). Added to a lift's vertical distance to get its cost `length_m`.
LIFT_WAIT_EQUIV_M = 30.0
# A connector's foot may stand off the walkable plan (on the first step, in the lift's door)
# by at most this much when routing to it (m).
FOOT_SNAP_M = 2.0
CONNECTOR_KINDS = ("stairs", "lift")


# ---- levels ------------------------------------------------------------------------------
@dataclass(frozen=True)
class Level:
    index: int  # 0 = the lowest floor
    floor_y: float  # height of the floor (m, world y)
    camera_ids: tuple[int, ...]  # rows of camera_centres on this level
    camera_y_median: float  # median camera height (m)
    floor_source: str = "cameras"  # "cameras" (median - eye height) or "points" (refined)

    def to_json(self) -> dict:
        return {
            "level": self.index,
            "floor_y": round(self.floor_y, 3),
            "n_cameras": len(self.camera_ids),
            "floor_source": self.floor_source,
        }


@dataclass
class Levels:
    levels: list[Level]
    labels: np.ndarray  # (M,) int: the level of every camera, -1 between levels (stairs)

    def __len__(self) -> int:
        return len(self.levels)

    def __iter__(self) -> Iterator[Level]:
        return iter(self.levels)

    def __getitem__(self, index: int) -> Level:
        return self.levels[index]

    @property
    def floor_y(self) -> dict[int, float]:
        return {lv.index: lv.floor_y for lv in self.levels}

    def level_of(self, camera_y: float) -> int:
        """The level whose cameras' median height is nearest to a camera height (m)."""
        return min(self.levels, key=lambda lv: abs(lv.camera_y_median - camera_y)).index

    def refined(self, points: np.ndarray, params: LevelParams | None = None) -> Levels:
        """The same levels with every floor height refined from map points (N, 3)."""
        return Levels([refine_floor(lv, points, params) for lv in self.levels], self.labels)

    def anchored(self, floor0_y: float = 0.0) -> Levels:
        """The levels with the lowest floor at `floor0_y` (geo-referencing puts it at
        y = 0) and every other floor as far above it as its cameras are above the lowest
        level's: people hold the camera at the same height on every floor, so the
        difference of two levels' median camera heights is the storey, whatever that
        height is. Used where floors have too few points to be found from them (a plain
        floor has next to none; refine_floor then takes the next dense layer, a bottom
        shelf)."""
        low = min(self.levels, key=lambda lv: lv.camera_y_median)
        return Levels(
            [
                dataclasses.replace(
                    lv,
                    floor_y=floor0_y + lv.camera_y_median - low.camera_y_median,
                    floor_source="cameras",
                )
                for lv in self.levels
            ],
            self.labels,
        )

    def to_json(self) -> dict:
        return {"levels": [lv.to_json() for lv in self.levels]}


def _densest_band(ys: np.ndarray, half: float) -> tuple[float, np.ndarray]:
    """(centre, mask) of the window of width 2*half over sorted-able heights `ys` holding
    the most values; the centre is the median of the values in the best window."""
    s = np.sort(ys)
    # Window [s[i], s[i] + 2*half]: its count via searchsorted on the sorted heights.
    counts = np.searchsorted(s, s + 2 * half, side="right") - np.arange(len(s))
    i = int(np.argmax(counts))
    centre = float(np.median(s[i : i + counts[i]]))
    mask = np.abs(ys - centre) <= half
    # Re-centre once on the members (the median of a window's values may sit off its middle).
    centre = float(np.median(ys[mask]))
    return centre, np.abs(ys - centre) <= half


def detect_levels(
    camera_centres: np.ndarray,
    order: np.ndarray | None = None,
    params: LevelParams | None = None,
) -> Levels:
    """Find the floors from the camera heights and label every camera with its level.

    camera_centres: (M, 3) world camera centres. order: capture order (indices into the
    rows, e.g. by timestamp); when given, a run of unlabelled cameras that leaves a level and
    comes back to the same level in capture order (a photo held high, a few steps up the
    stairs and back) joins that level if its heights stay within
    `returning_run_half_band_m` of the level's band centre. Returns levels sorted from the lowest (index 0) and labels (M,), -1 between."""
    p = params or LevelParams()
    C = np.asarray(camera_centres, float).reshape(-1, 3)
    M = len(C)
    ys = C[:, 1]
    labels = np.full(M, -1, int)
    centres: list[float] = []
    members: list[np.ndarray] = []
    free = np.ones(M, bool)
    while free.sum() >= p.min_cameras:
        idx = np.flatnonzero(free)
        # Only heights far enough from every level found may start a new band.
        ok = np.array([all(abs(y - c) >= p.min_level_gap_m for c in centres) for y in ys[idx]])
        if not ok.any():
            break
        cand = idx[ok]
        centre, mask = _densest_band(ys[cand], p.level_half_band_m)
        if mask.sum() < p.min_cameras:
            break
        centres.append(centre)
        members.append(cand[mask])
        free[cand[mask]] = False
    if len(centres) <= 1:
        # One floor (or too few cameras to tell): one level 0 with every camera in it.
        med = float(np.median(ys)) if M else p.eye_height_m
        level = Level(0, med - p.eye_height_m, tuple(range(M)), med)
        return Levels([level], np.zeros(M, int))
    rank = np.argsort(centres)
    for new, old in enumerate(rank):
        labels[members[old]] = new
    centres = [centres[i] for i in rank]
    if order is not None:
        _join_returning_runs(ys, labels, np.asarray(order, int), centres, p)
    levels = []
    for k, _ in enumerate(centres):
        ids = np.flatnonzero(labels == k)
        med = float(np.median(ys[ids]))
        levels.append(Level(k, med - p.eye_height_m, tuple(int(i) for i in ids), med))
    return Levels(levels, labels)


def _join_returning_runs(ys, labels, order, centres, p: LevelParams) -> None:
    seq = labels[order]
    i = 0
    while i < len(seq):
        if seq[i] != -1:
            i += 1
            continue
        j = i
        while j < len(seq) and seq[j] == -1:
            j += 1
        if i > 0 and j < len(seq) and seq[i - 1] == seq[j]:
            k = int(seq[j])
            run = order[i:j]
            if np.all(np.abs(ys[run] - centres[k]) <= p.returning_run_half_band_m):
                labels[run] = k
        i = j


def refine_floor(level: Level, points: np.ndarray, params: LevelParams | None = None) -> Level:
    """The level with its floor height moved to the densest thin horizontal layer of map
    points (N, 3) within +- `refine_window_m` of the estimate (a floor plane seen from
    above). Keeps the estimate when that layer has fewer than `min_floor_points` points.

    Caveat: the ceiling of the storey below can sit within the window too (from below its
    points are as dense); restrict `points` to those seen by this level's cameras if so."""
    p = params or LevelParams()
    P = np.asarray(points, float).reshape(-1, 3)
    y0 = level.floor_y
    ys = np.sort(P[np.abs(P[:, 1] - y0) <= p.refine_window_m, 1])
    if len(ys) < p.min_floor_points:
        return level
    counts = np.searchsorted(ys, ys + p.floor_layer_m, side="right") - np.arange(len(ys))
    i = int(np.argmax(counts))
    if counts[i] < p.min_floor_points:
        return level
    y = float(np.median(ys[i : i + counts[i]]))
    return dataclasses.replace(level, floor_y=y, floor_source="points")


# ---- connectors --------------------------------------------------------------------------
@dataclass(frozen=True)
class Connector:
    """A way between two levels. Its feet are the plan points (x, z) where it is entered on
    each level; `length_m` is its cost in metres of walking (both directions)."""

    kind: str  # "stairs" or "lift"
    level_a: int
    level_b: int
    foot_a: tuple[float, float]
    foot_b: tuple[float, float]
    length_m: float
    id: str | None = None
    source: str = "track"  # "track" (from the stair photos) or "operator"
    n_tracks: int = 1  # stair walks merged into this connector
    # Stairs found from photos: the plan points (x, z) of the walk from foot_a to foot_b;
    # where people walk through the floors' height, so no floor to walk on there.
    track: tuple[tuple[float, float], ...] = ()

    def __post_init__(self):
        if self.kind not in CONNECTOR_KINDS:
            raise ValueError(f"connector kind {self.kind!r} is not one of {CONNECTOR_KINDS}")
        if self.level_a == self.level_b:
            raise ValueError(f"a connector joins two different levels, not {self.level_a} twice")
        if not (math.isfinite(self.length_m) and self.length_m >= 0):
            raise ValueError(f"connector length_m must be finite and >= 0, not {self.length_m}")

    def foot(self, level: int) -> tuple[float, float]:
        if level == self.level_a:
            return self.foot_a
        if level == self.level_b:
            return self.foot_b
        raise ValueError(f"connector {self.id or self.kind} does not reach level {level}")

    @classmethod
    def lift(
        cls,
        level_a: int,
        level_b: int,
        foot_a: tuple[float, float],
        floor_y: Mapping[int, float],
        foot_b: tuple[float, float] | None = None,
        wait_m: float = LIFT_WAIT_EQUIV_M,
        id: str | None = None,
    ) -> Connector:
        """A lift between two levels: cost = vertical distance + `wait_m` (see
        LIFT_WAIT_EQUIV_M). Its doors are at the same plan point unless foot_b is given."""
        length = abs(floor_y[level_b] - floor_y[level_a]) + wait_m
        fa = (float(foot_a[0]), float(foot_a[1]))
        fb = fa if foot_b is None else (float(foot_b[0]), float(foot_b[1]))
        return cls("lift", level_a, level_b, fa, fb, length, id=id, source="operator")

    def to_json(self) -> dict:
        out = {
            "kind": self.kind,
            "levels": [self.level_a, self.level_b],
            "feet": [[round(v, 3) for v in self.foot_a], [round(v, 3) for v in self.foot_b]],
            "length_m": round(self.length_m, 3),
            "source": self.source,
        }
        if self.id is not None:
            out["id"] = self.id
        if self.n_tracks != 1:
            out["n_tracks"] = self.n_tracks
        if self.track:
            out["track"] = [[round(v, 3) for v in q] for q in self.track]
        return out

    @classmethod
    def from_json(cls, d: Mapping, floor_y: Mapping[int, float] | None = None) -> Connector:
        """An operator's connector: {"kind": "stairs"|"lift", "levels": [a, b], "feet":
        [[x, z], [x, z]] (or [x, y, z]), "length_m": cost, "id": optional}. A lift may omit
        length_m when floor_y is given: vertical distance + LIFT_WAIT_EQUIV_M."""
        try:
            kind = d["kind"]
            a, b = (int(v) for v in d["levels"])
            feet = d["feet"]
            if len(feet) != 2:
                raise ValueError("feet must hold two points")
            fa, fb = (_plan(f) for f in feet)
        except (KeyError, TypeError) as e:
            raise ValueError(f"bad connector {dict(d)!r}: {e}") from e
        if "length_m" in d:
            length = float(d["length_m"])
        elif kind == "lift" and floor_y is not None and a in floor_y and b in floor_y:
            length = abs(floor_y[b] - floor_y[a]) + LIFT_WAIT_EQUIV_M
        elif kind == "stairs" and floor_y is not None and a in floor_y and b in floor_y:
            length = math.hypot(math.dist(fa, fb), floor_y[b] - floor_y[a])
        else:
            raise ValueError(f"connector {dict(d)!r} has no length_m and no floor heights")
        return cls(
            kind,
            a,
            b,
            fa,
            fb,
            length,
            id=d.get("id"),
            source=d.get("source", "operator"),
            n_tracks=int(d.get("n_tracks", 1)),
            track=tuple(_plan(q) for q in d.get("track", ())),
        )


def _plan(f) -> tuple[float, float]:
    v = [float(x) for x in f]
    if len(v) == 3:
        return (v[0], v[2])
    if len(v) == 2:
        return (v[0], v[1])
    raise ValueError(f"a foot is [x, z] or [x, y, z], not {f!r}")


def find_connectors(
    camera_centres: np.ndarray,
    labels: np.ndarray,
    levels: Levels | Iterable[Level],
    order: np.ndarray | None = None,
    params: LevelParams | None = None,
) -> list[Connector]:
    """Stairs from the photos taken on them: walking the cameras in capture `order` (rows
    in order when None), every maximal run of unlabelled cameras between a camera of level
    a and a camera of level b != a (or a direct step from a to b) is a stair track. Its
    connector's feet are the plan positions of the last level-a and the first level-b camera;
    its length is the 3D length of the track from foot_a at floor_y(a) through the stair
    cameras' feet (centre minus eye height) to foot_b at floor_y(b). Tracks with a step
    longer than `max_track_step_m` are not one walk and are skipped. Duplicates (same two
    levels, feet within `merge_feet_m`) are merged: the shortest track is kept."""
    p = params or LevelParams()
    C = np.asarray(camera_centres, float).reshape(-1, 3)
    labels = np.asarray(labels, int)
    levels = list(levels)
    fy = {lv.index: lv.floor_y for lv in levels}
    eye = {lv.index: lv.camera_y_median for lv in levels}
    seq = np.arange(len(C)) if order is None else np.asarray(order, int)
    tracks: list[Connector] = []
    last = -1  # position in seq of the last labelled camera
    for pos, cam in enumerate(seq):
        lab = labels[cam]
        if lab < 0:
            continue
        if last >= 0 and labels[seq[last]] != lab and labels[seq[last]] in fy and lab in fy:
            run = seq[last : pos + 1]
            steps = np.linalg.norm(np.diff(C[run], axis=0), axis=1)
            if len(steps) and steps.max() <= p.max_track_step_m:
                a, b = int(labels[seq[last]]), int(lab)
                tracks.append(_track_connector(C, run, a, b, fy, p, (eye[a], eye[b])))
        last = pos
    merged: list[Connector] = []
    for t in sorted(tracks, key=lambda c: c.length_m):
        for i, m in enumerate(merged):
            if (
                (m.level_a, m.level_b) == (t.level_a, t.level_b)
                and math.dist(m.foot_a, t.foot_a) <= p.merge_feet_m
                and math.dist(m.foot_b, t.foot_b) <= p.merge_feet_m
            ):
                merged[i] = dataclasses.replace(m, n_tracks=m.n_tracks + 1)
                break
        else:
            merged.append(t)
    return [
        dataclasses.replace(c, id=f"stairs-{c.level_a}-{c.level_b}-{k}")
        for k, c in enumerate(sorted(merged, key=lambda c: (c.level_a, c.level_b, c.foot_a)))
    ]


def _climb(C: np.ndarray, eye: tuple[float, float], p: LevelParams):
    """Where a walk between two levels leaves one floor and reaches the other: the stair
    cameras' heights, against their distance along the walk in plan, lie on a line (a
    flight rises evenly); it meets the two levels' median camera heights at the stairs'
    feet. The last camera counted on a level may already stand on the first steps (its
    height is within the level's band), so the feet are placed by that line, not by it.
    Returns (plan points from foot to foot, 3D length), or None when the line is not one
    climb."""
    plan = C[:, [0, 2]]
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(plan, axis=0), axis=1))]
    inner = slice(1, len(C) - 1)
    if len(C) < 5 or np.ptp(s[inner]) < 0.5:
        return None
    slope, icpt = np.polyfit(s[inner], C[inner, 1], 1)
    if abs(slope) < 0.2:  # flatter than any stair
        return None
    s0, s1 = sorted(((eye[0] - icpt) / slope, (eye[1] - icpt) / slope))
    reach = p.climb_extrapolate_m
    s0, s1 = max(s0, s[0] - reach), min(s1, s[-1] + reach)
    if s1 - s0 < 0.5:
        return None

    def at(x: float) -> np.ndarray:  # along the walk, beyond its ends along its end steps
        k = int(np.clip(np.searchsorted(s, x) - 1, 0, len(s) - 2))
        seg = max(s[k + 1] - s[k], 1e-9)
        return plan[k] + (x - s[k]) / seg * (plan[k + 1] - plan[k])

    inside = [plan[i] for i in range(len(s)) if s0 < s[i] < s1]
    track = [at(s0), *inside, at(s1)]
    return track, float((s1 - s0) * np.hypot(1.0, slope))


def _track_connector(C, run, a: int, b: int, fy, p: LevelParams, eye=None) -> Connector:
    climb = None if eye is None else _climb(C[run], eye, p)
    if climb is not None:
        pts, length = climb
        fa, fb = (float(pts[0][0]), float(pts[0][1])), (float(pts[-1][0]), float(pts[-1][1]))
        track = [(float(x), float(z)) for x, z in pts]
        if a > b:
            a, b, fa, fb = b, a, fb, fa
            track.reverse()
        return Connector("stairs", a, b, fa, fb, length, track=tuple(track))
    pts = C[run].copy()
    pts[1:-1, 1] -= p.eye_height_m  # the stair cameras' feet
    pts[0, 1], pts[-1, 1] = fy[a], fy[b]
    length = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
    fa = (float(pts[0, 0]), float(pts[0, 2]))
    fb = (float(pts[-1, 0]), float(pts[-1, 2]))
    track = [(float(x), float(z)) for x, z in pts[:, [0, 2]]]
    if a > b:  # store with level_a < level_b
        a, b, fa, fb = b, a, fb, fa
        track.reverse()
    return Connector("stairs", a, b, fa, fb, length, track=tuple(track))


def level_change_instruction(
    connector: Connector,
    from_level: int,
    to_level: int,
    floor_y: float | Mapping[int, float] | None = None,
) -> dict:
    """The instruction at the foot of a connector: {"action": "stairs_up"|"stairs_down"|
    "lift", "text", "level", "to_level", "position": [x, floor_y, z] of the foot on
    from_level, "distance_m": the connector's length}. floor_y: the height of from_level's
    floor, or a {level: height} map; 0.0 when not given."""
    x, z = connector.foot(from_level)
    connector.foot(to_level)  # raises if the connector does not reach to_level
    if isinstance(floor_y, Mapping):
        y = float(floor_y.get(from_level, 0.0))
    else:
        y = float(floor_y or 0.0)
    if connector.kind == "lift":
        action, text = "lift", f"Take the lift to floor {to_level}"
    else:
        way = "up" if to_level > from_level else "down"
        action, text = f"stairs_{way}", f"Take the stairs {way} to floor {to_level}"
    return {
        "action": action,
        "text": text,
        "level": from_level,
        "to_level": to_level,
        "position": [float(x), y, float(z)],
        "distance_m": round(connector.length_m, 1),
    }


# ---- routing across levels ---------------------------------------------------------------
@dataclass
class MultiLevelRoute:
    legs: list[tuple[int, Route]]  # (level, route on it; path y = the level's floor_y)
    connectors_used: list[Connector]  # in the order taken, between consecutive legs
    length_m: float  # legs + connectors
    partial: bool = False
    reason: str | None = None
    avoid_failed: bool = False  # the avoided connectors had to be used anyway
    changes: list[tuple[int, int]] = field(default_factory=list)  # (from, to) per connector

    @property
    def path(self) -> list[list[float]]:
        out: list[list[float]] = []
        for _, r in self.legs:
            out.extend(r.path)
        return out

    def level_changes(self, floor_y: Mapping[int, float]) -> list[dict]:
        return [
            level_change_instruction(c, a, b, floor_y)
            for c, (a, b) in zip(self.connectors_used, self.changes, strict=True)
        ]

    def to_json(self) -> dict:
        out = {
            "length_m": round(self.length_m, 3),
            "legs": [{"level": lv, **r.to_json()} for lv, r in self.legs],
            "connectors": [c.to_json() for c in self.connectors_used],
            "partial": self.partial,
            "avoid_failed": self.avoid_failed,
        }
        if self.reason:
            out["reason"] = self.reason
        return out


def _at_height(route: Route, y: float) -> Route:
    return dataclasses.replace(route, path=[[q[0], y, q[2]] for q in route.path])


class MultiLevelRouter:
    """Routes over several levels, each with its own `Router`, joined by connectors."""

    def __init__(
        self,
        routers: Mapping[int, Router],
        connectors: Iterable[Connector],
        floor_y: Mapping[int, float],
        foot_snap_m: float = FOOT_SNAP_M,
    ):
        self.routers = dict(routers)
        self.floor_y = dict(floor_y)
        self.connectors = [
            c for c in connectors if c.level_a in self.routers and c.level_b in self.routers
        ]
        self.foot_snap_m = foot_snap_m
        self._cache: dict[tuple, Route | None] = {}

    def _walk(self, level: int, s, g, max_snap_m: float) -> Route | None:
        """Full route on one level, or None (partial, or a foot off the floor)."""
        key = (level, s, g, max_snap_m)
        if key not in self._cache:
            try:
                r = self.routers[level].route(s, g, max_snap_m=max_snap_m)
                self._cache[key] = None if r.partial else r
            except RouteError:
                self._cache[key] = None
        return self._cache[key]

    def route(
        self,
        start_level: int,
        start,
        goal_level: int,
        goal,
        avoid: Iterable[str] = frozenset(),
        max_snap_m: float = 1.0,
    ) -> MultiLevelRoute:
        """Shortest route from `start` ([x, z] or [x, y, z]) on start_level to `goal` on
        goal_level. avoid: connector kinds not to use (e.g. {"stairs"}); if no route avoids
        them, the best route using them with avoid_failed=True. RouteError when a point is
        off its floor, a level is unknown, or nothing connects the two levels; on one level
        with no full route at all, that level's partial route."""
        avoid = frozenset(avoid)
        bad = avoid - set(CONNECTOR_KINDS)
        if bad:
            raise ValueError(f"cannot avoid {sorted(bad)}: kinds are {CONNECTOR_KINDS}")
        for what, lv in (("start", start_level), ("goal", goal_level)):
            if lv not in self.routers:
                raise RouteError(f"the {what} level {lv} is not in this map")
        s = _plan(start)
        g = _plan(goal)
        # Points off their floor are a bad query, not a missing edge.
        s = self.routers[start_level].snap(s, max_snap_m, "start")[0]
        g = self.routers[goal_level].snap(g, max_snap_m, "goal")[0]
        allowed = [c for c in self.connectors if c.kind not in avoid]
        found = self._dijkstra(start_level, s, goal_level, g, allowed, max_snap_m)
        avoid_failed = False
        if found is None and avoid:
            found = self._dijkstra(start_level, s, goal_level, g, self.connectors, max_snap_m)
            avoid_failed = found is not None
        if found is None:
            if start_level == goal_level:
                r = self.routers[start_level].route(s, g, max_snap_m=max_snap_m)
                y = self.floor_y.get(start_level, 0.0)
                return MultiLevelRoute(
                    [(start_level, _at_height(r, y))], [], r.length_m, r.partial, r.reason
                )
            raise RouteError(
                f"no route connects level {start_level} to level {goal_level}"
                + (f" (even using the {' and the '.join(sorted(avoid))})" if avoid else "")
            )
        found.avoid_failed = avoid_failed
        if avoid_failed:
            found.reason = f"no route avoids the {' and the '.join(sorted(avoid))}"
        return found

    def _dijkstra(self, sl, s, gl, g, conns: list[Connector], max_snap_m: float):
        # Nodes: 0 = start, 1 = goal, then two per connector (its end on level_a, on level_b).
        lvl = [sl, gl]
        pos = [s, g]
        for c in conns:
            lvl += [c.level_a, c.level_b]
            pos += [c.foot_a, c.foot_b]
        n = len(lvl)
        dist = [math.inf] * n
        prev: list[tuple[int, object] | None] = [None] * n
        dist[0] = 0.0
        heap = [(0.0, 0)]
        done = [False] * n
        while heap:
            d, u = heapq.heappop(heap)
            if done[u]:
                continue
            done[u] = True
            if u == 1:
                break
            edges: list[tuple[int, float, object]] = []
            for v in range(1, n):
                if v == u or done[v] or lvl[v] != lvl[u]:
                    continue
                snap = max_snap_m if (u == 0 and v == 1) else max(max_snap_m, self.foot_snap_m)
                r = self._walk(lvl[u], pos[u], pos[v], snap)
                if r is not None:
                    edges.append((v, r.length_m, ("walk", lvl[u], r)))
            if u >= 2:
                k = (u - 2) // 2
                other = u + 1 if (u - 2) % 2 == 0 else u - 1
                edges.append((other, conns[k].length_m, ("conn", conns[k])))
            for v, w, info in edges:
                if d + w < dist[v]:
                    dist[v] = d + w
                    prev[v] = (u, info)
                    heapq.heappush(heap, (d + w, v))
        if not math.isfinite(dist[1]):
            return None
        steps = []
        v = 1
        while v != 0:
            u, info = prev[v]
            steps.append((u, v, info))
            v = u
        steps.reverse()
        legs: list[tuple[int, Route]] = []
        used: list[Connector] = []
        changes: list[tuple[int, int]] = []
        for u, v, info in steps:
            if info[0] == "walk":
                level, r = info[1], info[2]
                legs.append((level, _at_height(r, self.floor_y.get(level, 0.0))))
            else:
                used.append(info[1])
                changes.append((lvl[u], lvl[v]))
        total = sum(r.length_m for _, r in legs) + sum(c.length_m for c in used)
        return MultiLevelRoute(legs, used, total, changes=changes)
