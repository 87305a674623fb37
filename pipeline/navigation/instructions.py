"""Turn-by-turn instructions from a route, and the photo shown with each.

Turning points are the path's vertices. The action at a vertex compares the walking
direction before and after it; the first instruction compares the first leg with the
user's heading when it is known. Angles are signed positive to the right: seen from above
(+Y up), plan coordinates (x, z) put +z to the walker's right when facing +x.

Photo choice, two rules (compared in bench/bench_navigation.py):
- `study`: the map point nearest the turning point, the photos that observe it, the 5 with
  centres nearest the turning point, the 3 of those facing the walking direction best, then
  the one where the point projects nearest the image centre.
- `coverage`: among photos near the turning point, the one that shows most of what the user
  must see: the turning point and the next few metres of the path, in the frame, in front
  of the camera and not hidden behind an obstacle; ties go to the best-facing photo.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely
from scipy.spatial import cKDTree

from pipeline.navigation.views import Views

SLIGHT_DEG = 20.0
TURN_DEG = 50.0
AROUND_DEG = 135.0
LOOK_AHEAD_M = 8.0
MERGE_M = 0.8


@dataclass
class Instruction:
    action: str
    text: str
    distance_m: float
    position: list[float]
    turn_deg: float
    direction_deg: float  # walking direction after this point, as a heading
    vertex: int = 0  # index of the turning point in the route's path
    level: int = 0  # the floor `position` is on (0 = the lowest)

    def to_json(self) -> dict:
        return {
            "action": self.action,
            "text": self.text,
            "distance_m": round(self.distance_m, 2),
            "position": [round(v, 3) for v in self.position],
            "turn_deg": round(self.turn_deg, 1),
            "level": self.level,
        }


def signed_turn_deg(d_in, d_out) -> float:
    """Angle from d_in to d_out in the plan, positive to the walker's right."""
    cross = d_in[0] * d_out[1] - d_in[1] * d_out[0]
    dot = d_in[0] * d_out[0] + d_in[1] * d_out[1]
    return math.degrees(math.atan2(cross, dot))


def action_of(turn: float) -> str:
    a = abs(turn)
    if a < SLIGHT_DEG:
        return "straight"
    if a >= AROUND_DEG:
        return "around"
    side = "right" if turn > 0 else "left"
    return f"slight_{side}" if a < TURN_DEG else side


_PHRASE = {
    "straight": "Continue straight",
    "slight_left": "Bear slightly left",
    "slight_right": "Bear slightly right",
    "left": "Turn left",
    "right": "Turn right",
    "around": "Turn around",
}


def turning_points(plan_path: np.ndarray, merge_m: float = MERGE_M) -> list[tuple[int, float]]:
    """(path vertex, turn in degrees) of every turning point.

    A path around a rounded corner has a run of vertices a few centimetres apart; a run with
    legs shorter than `merge_m` is one turn (the sum of its bends), placed at its middle
    vertex. Bends below the slight-turn threshold are not turning points."""
    pts = np.asarray(plan_path, float)
    legs = np.diff(pts, axis=0)
    lens = np.linalg.norm(legs, axis=1)
    out: list[tuple[int, float]] = []
    k = 1
    while k < len(pts) - 1:
        group, total = [k], signed_turn_deg(legs[k - 1], legs[k])
        while group[-1] + 1 < len(pts) - 1 and lens[group[-1]] < merge_m:
            j = group[-1] + 1
            total += signed_turn_deg(legs[j - 1], legs[j])
            group.append(j)
        if abs(total) >= SLIGHT_DEG:
            out.append((group[len(group) // 2], total))
        k = group[-1] + 1
    return out


def make_instructions(
    plan_path: np.ndarray,
    heading_deg: float | None = None,
    destination: str | None = None,
    partial: bool = False,
) -> list[Instruction]:
    """Start, one instruction per turning point, arrival."""
    pts = np.asarray(plan_path, float).reshape(-1, 2)
    if len(pts) > 1:
        keep = np.r_[True, np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-6]
        pts = pts[keep]
    to_where = f" at {destination}" if destination else ""
    if len(pts) < 2:
        xyz = [float(pts[0][0]), 0.0, float(pts[0][1])]
        return [
            Instruction(
                "arrive",
                f"You are already{to_where or ' there'}.",
                0.0,
                xyz,
                0.0,
                heading_deg or 0.0,
                0,
            )
        ]
    along = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
    turns = turning_points(pts)
    stops = [0] + [k for k, _ in turns] + [len(pts) - 1]

    def direction_after(k: int) -> tuple[np.ndarray, float]:
        d = pts[min(k + 1, len(pts) - 1)] - pts[k]
        d = d / (np.linalg.norm(d) + 1e-12)
        return d, math.degrees(math.atan2(d[1], d[0]))

    def xyz(k: int) -> list[float]:
        return [float(pts[k][0]), 0.0, float(pts[k][1])]

    out: list[Instruction] = []
    dist0 = float(along[stops[1]] - along[0])
    d0, h0 = direction_after(0)
    if heading_deg is None:
        action, turn = "start", 0.0
        text = f"Walk {dist0:.1f} m along the arrow."
    else:
        h = math.radians(heading_deg)
        turn = signed_turn_deg((math.cos(h), math.sin(h)), d0)
        action = action_of(turn)
        if action == "straight":
            text = f"Walk straight ahead for {dist0:.1f} m."
        else:
            text = f"{_PHRASE[action]} and walk {dist0:.1f} m."
    out.append(Instruction(action, text, dist0, xyz(0), turn, h0, 0))
    for n, (k, turn) in enumerate(turns):
        dist = float(along[stops[n + 2]] - along[k])
        _, h = direction_after(k)
        action = action_of(turn)
        # Turning points are bends of at least SLIGHT_DEG, so never "straight" here.
        text = f"{_PHRASE[action]} and walk {dist:.1f} m."
        out.append(Instruction(action, text, dist, xyz(k), turn, h, k))
    last = len(pts) - 1
    if partial:
        text = "The destination cannot be reached from here: this is the nearest point."
    else:
        text = f"You have arrived{to_where}."
    out.append(Instruction("arrive", text, 0.0, xyz(last), 0.0, out[-1].direction_deg, last))
    return out


def leg_samples(
    plan_path: np.ndarray, k: int, ahead_m: float = LOOK_AHEAD_M, step_m: float = 0.25
) -> np.ndarray:
    """World points (y = 0) along the path from vertex k for `ahead_m` metres."""
    pts = np.asarray(plan_path, float)
    out = [pts[k]]
    left = ahead_m
    for a, b in zip(pts[k:-1], pts[k + 1 :], strict=True):
        L = float(np.linalg.norm(b - a))
        if L <= 0:
            continue
        n = max(1, int(min(L, left) / step_m))
        for s in np.linspace(0, min(L, left) / L, n + 1)[1:]:
            out.append(a + s * (b - a))
        left -= L
        if left <= 0:
            break
    xz = np.array(out)
    return np.stack([xz[:, 0], np.zeros(len(xz)), xz[:, 1]], axis=1)


def _leg_to_next(plan_path: np.ndarray, k: int) -> np.ndarray:
    """Samples from vertex k to the next turning point (or LOOK_AHEAD_M, if shorter)."""
    pts = np.asarray(plan_path, float)
    ahead = LOOK_AHEAD_M
    if k + 1 < len(pts):
        turns = [j for j, _ in turning_points(pts) if j > k]
        nxt = turns[0] if turns else len(pts) - 1
        ahead = min(ahead, float(np.linalg.norm(np.diff(pts[k : nxt + 1], axis=0), axis=1).sum()))
    return leg_samples(pts, k, max(ahead, 0.25))


class PhotoChooser:
    """Chooses and scores instruction photos from the map's views."""

    def __init__(self, views: Views, obstacles: list[tuple[shapely.Geometry, float]] | None = None):
        self.views = views
        self.centers = views.centers
        self.forward = views.forward
        self._point_tree = cKDTree(views.points) if len(views.points) else None
        self._center_tree = cKDTree(self.centers[:, [0, 2]]) if len(self.centers) else None
        self.obstacles = [(g, h) for g, h in (obstacles or []) if h > 0]
        for g, _ in self.obstacles:
            shapely.prepare(g)

    # ---- the share of what matters that a photo shows -------------------------------------
    def hidden_mask(self, i: int, world: np.ndarray) -> np.ndarray:
        """Which world points an obstacle hides from photo i's camera centre."""
        hidden = np.zeros(len(world), bool)
        if not self.obstacles or len(world) == 0:
            return hidden
        c = self.centers[i]
        s = np.linspace(0.05, 0.95, 12)[:, None, None]
        # Sight lines from the camera to each point, sampled; a sample inside an obstacle's
        # footprint and below its top is hidden by it.
        ray = c[None, None, :] + s * (world[None, :, :] - c[None, None, :])
        flat = ray.reshape(-1, 3)
        inside = np.zeros(len(flat), bool)
        for g, h in self.obstacles:
            low = flat[:, 1] < h
            if low.any():
                inside[low] |= shapely.contains_xy(g, flat[low, 0], flat[low, 2])
        return inside.reshape(len(s), len(world)).any(axis=0)

    def visible_mask(self, i: int, world: np.ndarray) -> np.ndarray:
        """Which world points photo i shows: in the frame, in front, not behind an obstacle."""
        cam = self.views.camera(i)
        pc = world @ self.views.R[i].T + self.views.t[i]
        uv, ok = cam.img_from_cam(pc)
        ok &= (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
        if not ok.any():
            return ok
        return ok & ~self.hidden_mask(i, world)

    def shown(self, i: int, plan_path: np.ndarray, k: int) -> float:
        """What photo i shows of instruction k's way: the share of the path from the turning
        point to the next one (at most LOOK_AHEAD_M metres) that is in the frame, in front
        and not hidden, with the turning point itself counting 0.3 (not at the start, where
        the user stands on it)."""
        world = _leg_to_next(plan_path, k)
        vis = self.visible_mask(i, world)
        if len(vis) == 1:  # arrival: the destination, the nearer the image centre the better
            return float(vis[0]) * (0.5 + 0.5 * self._centred(i, world[0]))
        leg = float(vis[1:].mean())
        return leg if k == 0 else 0.3 * float(vis[0]) + 0.7 * leg

    def _centred(self, i: int, X: np.ndarray) -> float:
        """1 at the image centre, 0 at a corner."""
        cam = self.views.camera(i)
        uv, ok = cam.img_from_cam((self.views.R[i] @ X + self.views.t[i])[None])
        c = np.array([cam.width / 2, cam.height / 2])
        return float(max(0.0, 1 - np.linalg.norm(uv[0] - c) / np.linalg.norm(c))) if ok[0] else 0.0

    # ---- rules -----------------------------------------------------------------------------
    def _facing(self, idx: np.ndarray, direction_deg: float) -> np.ndarray:
        h = math.radians(direction_deg)
        d = np.array([math.cos(h), 0.0, math.sin(h)])
        f = self.forward[idx].copy()
        f[:, 1] = 0
        f /= np.linalg.norm(f, axis=1, keepdims=True) + 1e-12
        return f @ d

    def choose_study(self, plan_path: np.ndarray, k: int, direction_deg: float) -> int | None:
        if self._point_tree is None:
            return None
        tp = np.array([plan_path[k][0], 0.0, plan_path[k][1]])
        _, pid = self._point_tree.query(tp)
        obs = self.views.observers(int(pid))
        if len(obs) == 0:
            return None
        d = np.linalg.norm(self.centers[obs][:, [0, 2]] - tp[[0, 2]], axis=1)
        near = obs[np.argsort(d)[:5]]
        face = self._facing(near, direction_deg)
        best3 = near[np.argsort(-face)[:3]]
        # The one in which the map point sits nearest the image centre.
        off = []
        X = self.views.points[int(pid)]
        for i in best3:
            cam = self.views.camera(int(i))
            uv, ok = cam.img_from_cam((self.views.R[i] @ X + self.views.t[i])[None])
            centre = np.array([cam.width / 2, cam.height / 2])
            off.append(np.linalg.norm(uv[0] - centre) if ok[0] else np.inf)
        return int(best3[int(np.argmin(off))])

    def choose_coverage(
        self, plan_path: np.ndarray, k: int, direction_deg: float, max_candidates: int = 60
    ) -> int | None:
        if self._center_tree is None:
            return None
        tp = np.asarray(plan_path[k], float)
        n = min(len(self.centers), max_candidates * 2)
        dist, idx = self._center_tree.query(tp, k=n)
        dist, idx = np.atleast_1d(dist), np.atleast_1d(idx)
        face = self._facing(idx, direction_deg)
        dist, idx, face = dist[:max_candidates], idx[:max_candidates], face[:max_candidates]
        best, best_value = None, -np.inf
        for d, i, f in zip(dist, idx, face, strict=True):
            shown = self.shown(int(i), plan_path, k)
            # What the photo shows comes first; then a view along the walking direction, as
            # the user will see it, and a photo taken near the turning point.
            value = shown + 0.25 * float(f) - 0.02 * float(d)
            if value > best_value:
                best, best_value = int(i), value
        return best

    def choose(
        self, plan_path: np.ndarray, k: int, direction_deg: float, rule: str = "coverage"
    ) -> int | None:
        if rule == "study":
            return self.choose_study(plan_path, k, direction_deg)
        if rule == "coverage":
            return self.choose_coverage(plan_path, k, direction_deg)
        raise ValueError(f"unknown photo rule {rule!r} (study or coverage)")
