"""Poses and frames shared by every step.

World frame (DESIGN.md): metres, right-handed, +Y up, floor at y = 0, plan coordinates
(x, z). Cameras follow COLMAP: `cam_from_world` maps world points into the camera frame
(x right, y down, z forward). Quaternions are [w, x, y, z].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

UP = np.array([0.0, 1.0, 0.0])


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """Rotation matrix -> unit quaternion [w, x, y, z] with w >= 0."""
    R = np.asarray(R, dtype=float)
    tr = np.trace(R)
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def matrix_from_quat(q) -> np.ndarray:
    """Quaternion [w, x, y, z] -> rotation matrix."""
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


@dataclass(frozen=True)
class Pose:
    """cam_from_world: x_cam = R @ x_world + t."""

    R: np.ndarray
    t: np.ndarray

    @property
    def center(self) -> np.ndarray:
        return -self.R.T @ self.t

    @property
    def viewing_direction(self) -> np.ndarray:
        return self.R[2]

    @property
    def heading_deg(self) -> float:
        return heading_deg(self.viewing_direction)

    def to_json(self) -> dict:
        return {"rotation": quat_from_matrix(self.R).tolist(), "translation": self.t.tolist()}

    @classmethod
    def from_json(cls, d: dict) -> Pose:
        return cls(matrix_from_quat(d["rotation"]), np.asarray(d["translation"], dtype=float))


def heading_deg(direction) -> float:
    """Viewing direction projected on the floor, atan2(dz, dx), in [-180, 180)."""
    d = np.asarray(direction, dtype=float)
    h = math.degrees(math.atan2(d[2], d[0]))
    return (h + 180.0) % 360.0 - 180.0


def look_pose(center, heading: float, pitch: float = 0.0, roll: float = 0.0) -> Pose:
    """Camera at `center` looking along `heading` (deg, atan2(dz, dx)), tilted up by
    `pitch` degrees and rolled by `roll` degrees about the viewing axis."""
    h, p = math.radians(heading), math.radians(pitch)
    f = np.array([math.cos(p) * math.cos(h), math.sin(p), math.cos(p) * math.sin(h)])
    r = np.cross(f, UP)
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    if roll:
        c, s = math.cos(math.radians(roll)), math.sin(math.radians(roll))
        r, d = c * r + s * d, -s * r + c * d
    R = np.stack([r, d, f])  # rows: camera axes in world coordinates
    C = np.asarray(center, dtype=float)
    return Pose(R, -R @ C)


def rotation_error_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    cos = (np.trace(R_a @ R_b.T) - 1.0) / 2.0
    return math.degrees(math.acos(float(np.clip(cos, -1.0, 1.0))))


def level_of(y: float, floors: list[float]) -> int:
    """The level a position at height `y` is on: the highest floor at or below it (floors:
    heights, lowest first; a camera is held above its floor, a route point lies on it)."""
    below = [k for k, f in enumerate(floors) if f <= y]
    return below[-1] if below else 0
